"""Reactive agents (METRICS.md "Simulation protocol", R): IDM vehicles on lane-graph paths.

Batched over B scenarios. At the first simulated step every valid vehicle is snapped to a lane
(`paths.snap_to_lane`), given a path along lowest-curvature successors and driven by IDM from
then on; pedestrians, bicycles and static objects replay their log; vehicles that appear later
in the log are never spawned; an IDM agent farther than ``radius_m`` from the ego leaves for
good. Agents live in F padded slots per scenario: slot (b, f) drives object ``obj[b, f]``.
Paths are built once at init (a Python loop over agents); `step_idm_agents` is array code.

Differences from the devkit (idm_agents.py, idm_agent_manager.py), each on purpose:
- paths are fixed at init, long enough for the whole scenario (the devkit extends them as the
  agent drives, skipping connectors whose light is not green); a red connector on the path is a
  stopped leader at its start instead;
- the corridor searched for a leader is `idm.lookahead_distance` long (the devkit: the whole
  path to go, >= 35 m);
- all agents move simultaneously from the same snapshot (the devkit updates them one by one, so
  later agents see earlier agents' new positions, and each agent's footprint is stretched ahead
  by speed * headway); a leader's speed is its velocity along the follower's path (the devkit
  takes 0 for every object that is neither the ego nor an IDM agent);
- bicycles replay their log (the devkit's default open-loop types leave them out, so they
  vanish in R); set ``replay_categories`` to drop them as the devkit does.
Kept from the devkit: vehicles not on any lane, and vehicles whose snapped box overlaps the ego
or an earlier agent, are not spawned (``drop_unroutable``, ``drop_overlapping``); the IDM step
is its forward Euler with the acceleration clipped to [-2, 1] m/s^2.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from r2lpl.sim import idm as idm_lib
from r2lpl.sim import maps as maps_lib
from r2lpl.sim import paths as paths_lib
from r2lpl.sim import types

AGENT_RADIUS_M = 100.0  # [m] IDM agents farther than this from the ego leave (devkit radius)
PATH_LENGTH_STEP_M = 50.0  # [m] path lengths are rounded up to this, so lanes share a cache entry
# [m] vehicles this much beyond the radius at the start would leave at the first step anyway
# (neither the ego's step nor the snap to the lane moves 20 m): they get no path at all
SPAWN_RADIUS_MARGIN_M = 20.0


@dataclasses.dataclass(frozen=True)
class IDMAgentsConfig:
    """Reactive-agent constants (METRICS.md; devkit idm_agents_observation.yaml)."""

    idm: idm_lib.IDMConfig = idm_lib.IDMConfig()
    radius_m: float = AGENT_RADIUS_M
    idm_categories: tuple[int, ...] = (types.ObjectCategory.VEHICLE,)
    replay_categories: tuple[int, ...] = (types.ObjectCategory.PEDESTRIAN, types.ObjectCategory.BICYCLE,
                                          *types.STATIC_CATEGORIES)
    drop_unroutable: bool = True  # a vehicle on no lane is not spawned (else it replays its log)
    drop_overlapping: bool = True  # nor one whose snapped box overlaps the ego or an earlier agent
    spacing_m: float = paths_lib.PATH_SPACING_M
    dt_s: float = 0.1  # [s] log step, only used to size the paths at init


@dataclasses.dataclass(frozen=True)
class IDMAgentState:
    """IDM agents of B scenarios in F slots; per-slot arrays (B, F), object arrays (B, N).

    obj: object index driven by the slot (-1 padding); row: its path in ``paths``; active: still
    driven (False for padding and for agents that left); progress_m [m] along the path,
    speed_mps [m/s], pose (B, F, 3) box centre x, y [m] and heading [rad] now; length_m,
    width_m [m] box size. replayed (B, N): objects that replay their log. light_lanes and
    light_index cache the connector-to-light map (`paths.stop_light_index`) for the last
    light_lanes seen.
    """

    obj: np.ndarray
    row: np.ndarray
    active: np.ndarray
    progress_m: np.ndarray
    speed_mps: np.ndarray
    pose: np.ndarray
    length_m: np.ndarray
    width_m: np.ndarray
    replayed: np.ndarray
    paths: paths_lib.BatchedPaths
    config: IDMAgentsConfig
    light_lanes: np.ndarray | None = None
    light_index: np.ndarray | None = None


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether oriented boxes (..., 5: x, y, heading, length, width) intersect (separating axes)."""
    a, b = np.broadcast_arrays(np.asarray(a, float), np.asarray(b, float))
    d = b[..., :2] - a[..., :2]
    separated = np.zeros(a.shape[:-1], dtype=bool)
    for box in (a, b):
        for axis in (box[..., 2], box[..., 2] + 0.5 * np.pi):
            u = np.stack([np.cos(axis), np.sin(axis)], -1)
            reach = sum(0.5 * o[..., 3] * np.abs(np.cos(o[..., 2] - axis))
                        + 0.5 * o[..., 4] * np.abs(np.sin(o[..., 2] - axis)) for o in (a, b))
            separated |= np.abs((d * u).sum(-1)) > reach
    return ~separated


def _spawn_order_filter(boxes: np.ndarray, ego: np.ndarray) -> np.ndarray:
    """Keep boxes (n, 5) in order unless they overlap the ego (5,) or an earlier kept box."""
    hits_ego = boxes_overlap(boxes, ego[None])
    pair = boxes_overlap(boxes[:, None], boxes[None, :])
    keep = np.zeros(len(boxes), dtype=bool)
    for k in range(len(boxes)):
        keep[k] = not hits_ego[k] and not (pair[k, :k] & keep[:k]).any()
    return keep


def init_idm_agents(log: types.Trajectory, categories: np.ndarray, maps: list[maps_lib.RoadMap],
                    start_index: int, cfg: IDMAgentsConfig = IDMAgentsConfig()) -> IDMAgentState:
    """IDM agents for logs (B, N, T) (ego = object 0) taking over at ``start_index``.

    categories (B, N) ObjectCategory; maps (B,) RoadMap of each scenario.
    """
    bsz, nsz, tsz = log.shape
    t = start_index
    horizon_s = max(tsz - 1 - t, 0) * cfg.dt_s
    valid_now = log.valid[:, :, t]
    far = np.hypot(log.x[:, :, t] - log.x[:, :1, t], log.y[:, :, t] - log.y[:, :1, t])
    candidate = np.isin(categories, cfg.idm_categories) & valid_now
    candidate &= far <= cfg.radius_m + SPAWN_RADIUS_MARGIN_M
    candidate[:, 0] = False
    replayed = np.isin(categories, cfg.replay_categories)
    replayed[:, 0] = False

    chains: list[paths_lib.LaneChain] = []
    chain_id: dict[tuple[int, int, float], int] = {}
    cand_b, cand_n, cand_chain, cand_s, cand_speed, cand_need = [], [], [], [], [], []
    for b in range(bsz):
        idx = np.flatnonzero(candidate[b])
        if len(idx) == 0:
            continue
        road = maps[b]
        xy = np.stack([log.x[b, idx, t], log.y[b, idx, t]], -1)
        lane, s_on = paths_lib.snap_to_lane(road, xy, log.heading[b, idx, t])
        speed = np.hypot(log.vx[b, idx, t], log.vy[b, idx, t])
        speed = np.where(np.isfinite(speed), speed, np.hypot(log.vx[b, 0, t], log.vy[b, 0, t]))
        if not cfg.drop_unroutable:
            replayed[b, idx[lane < 0]] = True
        # long enough for the fastest an agent can go here over the whole horizon, plus a corridor
        limits = road.speed_limit[np.isfinite(road.speed_limit)]
        v_bound = max(float(limits.max(initial=0.0)), cfg.idm.default_target_speed_mps,
                      float(speed.max(initial=0.0)))
        need = PATH_LENGTH_STEP_M * np.ceil((v_bound * horizon_s + idm_lib.LOOKAHEAD_MAX_M)
                                            / PATH_LENGTH_STEP_M)
        for k in np.flatnonzero(lane >= 0):
            key = (id(road), int(lane[k]), float(need))
            if key not in chain_id:
                chain_id[key] = len(chains)
                chains.append(paths_lib.lane_chain(road, int(lane[k]),
                                                   float(road.lane_length[lane[k]]) + need, cfg.spacing_m))
            cand_b.append(b), cand_n.append(int(idx[k])), cand_chain.append(chain_id[key])
            cand_s.append(float(s_on[k])), cand_speed.append(float(speed[k])), cand_need.append(need)
    cand_b, cand_n, cand_chain = (np.array(v, dtype=np.int64) for v in (cand_b, cand_n, cand_chain))
    cand_s, cand_speed, cand_need = (np.array(v, dtype=np.float64) for v in (cand_s, cand_speed, cand_need))

    keep = np.ones(len(cand_b), dtype=bool)
    if cfg.drop_overlapping and len(cand_b):
        zero = np.zeros(len(cand_b))
        starts = paths_lib.paths_on_chains(chains, cand_chain, cand_s, zero, cfg.spacing_m)
        snapped = starts.pose_at(np.arange(len(cand_b)), zero)  # (M, 3) on the lane centrelines
        sizes = np.stack([log.length[cand_b, cand_n, t], log.width[cand_b, cand_n, t]], -1)
        boxes = np.concatenate([snapped, sizes], -1)
        for b in np.unique(cand_b):
            mine = np.flatnonzero(cand_b == b)
            ego = np.array([log.x[b, 0, t], log.y[b, 0, t], log.heading[b, 0, t],
                            log.length[b, 0, t], log.width[b, 0, t]])
            keep[mine] = _spawn_order_filter(boxes[mine], ego)
    kb, kn = cand_b[keep], cand_n[keep]

    counts = np.bincount(kb, minlength=bsz)
    fsz = max(int(counts.max(initial=0)), 1)
    slot = np.arange(len(kb)) - np.r_[0, np.cumsum(counts)[:-1]][kb]  # rank within its scenario
    obj = np.full((bsz, fsz), -1, dtype=np.int64)
    row = np.zeros((bsz, fsz), dtype=np.int64)
    speed0, length, width = (np.zeros((bsz, fsz)) for _ in range(3))
    obj[kb, slot], row[kb, slot], speed0[kb, slot] = kn, np.arange(len(kb)), cand_speed[keep]
    length[kb, slot], width[kb, slot] = log.length[kb, kn, t], log.width[kb, kn, t]
    if not len(kb):  # no agent anywhere: one placeholder row keeps the arrays well formed
        stub = np.array([[0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 1.0, 0.0]])  # 1 m along +x, on no lane
        chains = [paths_lib.LaneChain([], stub, np.full(2, maps_lib.NO_LANE, np.int32), np.full(2, np.nan, np.float32),
                                      1.0, np.zeros(0), np.zeros(0, np.int64))]
        kept_chain, kept_s, kept_need = [0], [0.0], [1.0]
    else:
        kept_chain, kept_s, kept_need = cand_chain[keep], cand_s[keep], cand_need[keep]
    batched = paths_lib.paths_on_chains(chains, np.asarray(kept_chain), np.asarray(kept_s),
                                        np.asarray(kept_need), cfg.spacing_m)
    progress = np.zeros((bsz, fsz))
    return IDMAgentState(obj=obj, row=row, active=obj >= 0, progress_m=progress, speed_mps=speed0,
                         pose=batched.pose_at(row, progress), length_m=length, width_m=width,
                         replayed=replayed, paths=batched, config=cfg)


def _objects_now(state: IDMAgentState, ego_box: np.ndarray, ego_speed: np.ndarray,
                 logged: types.Trajectory, active: np.ndarray) -> types.Trajectory:
    """Every object at one step (B, N): replayed log, IDM agents' poses, the ego in slot 0."""
    now = logged.map(np.copy)
    now.valid[:] &= state.replayed
    h = ego_box[:, 2]
    for name, value in (("x", ego_box[:, 0]), ("y", ego_box[:, 1]), ("heading", h),
                        ("length", ego_box[:, 3]), ("width", ego_box[:, 4]),
                        ("vx", ego_speed * np.cos(h)), ("vy", ego_speed * np.sin(h))):
        getattr(now, name)[:, 0] = value
    now.valid[:, 0] = True
    _write_agents(now, state, active)
    return now


def _write_agents(out: types.Trajectory, state: IDMAgentState, active: np.ndarray) -> None:
    """Scatter active agents' poses, velocities and sizes into (B, N) object arrays, in place."""
    fsz, nsz = state.obj.shape[1], out.shape[-1]
    slot = np.flatnonzero(active)
    dest = (slot // fsz) * nsz + np.take(state.obj, slot)
    pose = state.pose.reshape(-1, 3)[slot]
    v = np.take(state.speed_mps, slot)
    c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    for name, value in (("x", pose[:, 0]), ("y", pose[:, 1]), ("heading", pose[:, 2]),
                        ("vx", v * c), ("vy", v * s), ("length", np.take(state.length_m, slot)),
                        ("width", np.take(state.width_m, slot))):
        getattr(out, name).reshape(-1)[dest] = value
    out.valid.reshape(-1)[dest] = True


def step_idm_agents(state: IDMAgentState, ego_box: np.ndarray, ego_speed: np.ndarray,
                    log: types.Trajectory, step: int, light_lanes: np.ndarray,
                    light_states: np.ndarray, dt: float) -> tuple[IDMAgentState, types.Trajectory]:
    """Move the agents from ``step`` to ``step + 1``; returns the new state and objects (B, N).

    ego_box (B, 5): x, y, heading, length, width of the ego box as the agents see it;
    ego_speed (B,) [m/s]; log (B, N, T); light_lanes (B, K) lane indices (-1 padded) with
    light_states (B, K, T) TrafficLight codes. Replayed objects and lights are read at step + 1
    (the devkit's update reads them at the next iteration). In the returned slice the ego slot
    (0), padding, unspawned vehicles and agents that left are invalid.
    """
    cfg = state.config
    nxt = step + 1
    assert nxt < log.shape[-1], "step_idm_agents: no log step after the last one"
    # 1. agents that drifted beyond the radius around the ego leave for good
    far = np.hypot(state.pose[..., 0] - ego_box[:, :1], state.pose[..., 1] - ego_box[:, 1:2])
    active = state.active & (far <= cfg.radius_m)

    # 2. the leader of every agent: nearest object on its corridor, red light, end of its path
    logged = log.map(lambda a: a[:, :, nxt].copy())  # (B, N) at step + 1
    objects = _objects_now(state, ego_box, ego_speed, logged, active)
    lead = paths_lib.corridor_leaders(
        state.paths, state.row, state.progress_m, state.length_m, state.width_m,
        idm_lib.lookahead_distance(state.speed_mps, cfg.idm), active, objects, exclude=state.obj)
    light_index = state.light_index
    if state.light_lanes is None or not np.array_equal(state.light_lanes, light_lanes):
        light_index = paths_lib.stop_light_index(state.paths, state.row, light_lanes)
    front = 0.5 * state.length_m
    stop_gap = np.minimum(
        paths_lib.red_light_gap(state.paths, state.row, state.progress_m, front, light_index,
                                light_states[:, :, nxt]),
        paths_lib.path_end_gap(state.paths, state.row, state.progress_m, front))
    by_object = lead.gap_m < stop_gap
    gap = np.where(by_object, lead.gap_m, stop_gap)
    lead_speed = np.where(by_object, lead.speed_mps, 0.0)

    # 3. IDM towards the speed limit of the lane the agent is on, then along the path
    act = np.flatnonzero(active)  # compacted (A,)
    row, s, v = np.take(state.row, act), np.take(state.progress_m, act), np.take(state.speed_mps, act)
    v0 = idm_lib.target_speed(state.paths.value_at(state.paths.speed_limit_mps, row, s), cfg.idm)
    accel = idm_lib.idm_acceleration(v, np.take(gap, act), np.take(lead_speed, act), v0, cfg.idm)
    s, v, pose = idm_lib.follow_path(state.paths, row, s, v, accel, dt, cfg.idm)
    progress, speed, poses = state.progress_m.copy(), state.speed_mps.copy(), state.pose.copy()
    progress.reshape(-1)[act], speed.reshape(-1)[act] = s, v
    poses.reshape(-1, 3)[act] = pose
    new = dataclasses.replace(state, active=active, progress_m=progress, speed_mps=speed, pose=poses,
                              light_lanes=np.array(light_lanes, copy=True), light_index=light_index)

    # 4. the objects at step + 1
    out = logged
    out.valid[:] &= new.replayed
    _write_agents(out, new, active)
    out.valid[:, 0] = False
    return new, out
