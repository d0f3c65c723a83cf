"""The synthetic world's traffic: IDM drivers, lane changes, right of way, pedestrians; batched.

A `World` describes one scenario's population: vehicles and cyclists on lane-graph paths,
each with its own `Driver` (desired speed, headway, gaps, acceleration, politeness, gap
acceptance, reaction time), scripted events (a stop, a speed cap, a lane change or a cut-in
in front of the ego), pedestrians walking along waypoints (a crosswalk "gate" they pass only
when the signal, the traffic and a trigger allow), and static objects (parked cars, cones,
barriers). `simulate` steps B worlds in lockstep for T steps and returns their tracks.

One step (array code over B worlds x F vehicle slots):
1. poses from (path row, arc s, lateral offset d) — d is a lane change in progress;
2. leaders: the nearest object on each vehicle's path corridor (`paths.corridor_leaders`),
   pedestrians also as the box they will sweep in the next PED_SWEEP_S (drivers yield to
   people on the crosswalk);
3. stops: red lights, yellow where the driver can stop comfortably, scripted stops, and right
   of way (`conflicts`): a driver who yields waits at its stop point while a priority
   vehicle will reach the conflict within its gap acceptance;
4. IDM with the driver's parameters towards its desired speed (the limit anticipated ahead),
   a start-up reaction delay after standing still;
5. lane changes: MOBIL (incentive and safety) for drivers that may, scripted ones when their
   trigger fires (a cut-in: when the vehicle is the given gap ahead of the ego) and it is safe;
6. pedestrians walk; vehicles that reach their path's end leave.

Slot 0 of every world is the ego. In the first pass (no ego drive yet) it is a *ghost*: an
IDM driver on the ego's path that others follow and yield to, used to time events relative to
where the ego will be (and so that no first-pass vehicle drives through the ego's place).
In the second pass it is the expert's actual drive, visible to everyone, and every vehicle
replays its first-pass state (``pinned``) until the ego or an already re-simulated vehicle
becomes its leader or its right-of-way partner; from then on it is simulated (so nobody
ignores the ego's drive, and nothing else changes). The arrays of a batch live in `batch`,
the decisions (IDM, right of way, lane changes, walking) in `behaviour`.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from r2lpl.sim import maps as maps_lib
from r2lpl.sim import paths as paths_lib
from r2lpl.sim import types
from r2lpl.sim.synthetic import batch as batch_lib
from r2lpl.sim.synthetic import behaviour, layouts

DT_S = batch_lib.DT_S  # [s]
NUM_STEPS = 171
PED_SWEEP_S = 3.0  # [s] drivers keep clear of the box a walking pedestrian sweeps


@dataclasses.dataclass(frozen=True)
class Driver:
    """One driver's behaviour (IDM, MOBIL, right of way)."""

    desired_speed_factor: float = 1.0  # x the (anticipated) speed limit
    max_speed_mps: float = math.inf  # [m/s] buses, cyclists
    headway_s: float = 1.5  # [s] IDM T
    min_gap_m: float = 2.0  # [m] IDM s0
    accel_mps2: float = 1.2  # [m/s^2] IDM a
    decel_mps2: float = 2.0  # [m/s^2] IDM b (comfortable)
    max_decel_mps2: float = 7.0  # [m/s^2] emergency braking limit
    gap_acceptance_s: float = 4.5  # [s] accepted arrival time of a priority vehicle
    reaction_s: float = 0.8  # [s] start-up delay after standing
    politeness: float = 0.3  # MOBIL p
    safe_decel_mps2: float = 2.5  # [m/s^2] MOBIL: the new follower must not brake harder
    lane_change_s: float = 4.0  # [s] duration of a lane change
    mobil: bool = False  # may change lanes on its own
    yields_to_ego: bool = True  # treats the ego as a priority vehicle at conflicts


@dataclasses.dataclass(frozen=True)
class LaneChange:
    """A scripted lane change to path ``target``; with ``ego_gap_m`` a cut-in in front of the ego."""

    target: int
    earliest_step: int = 0
    ego_gap_m: tuple[float, float] | None = None  # [m] bumper gap ahead of the ego that fires it


@dataclasses.dataclass
class VehicleSpec:
    track_id: str
    path: int  # index into World.paths
    s_m: float  # [m] start arc (box centre) on the path
    speed_mps: float
    length_m: float = 4.6
    width_m: float = 1.9
    driver: Driver = Driver()
    category: int = int(types.ObjectCategory.VEHICLE)
    lateral_m: float = 0.0  # [m] resting offset from the path, left + (cyclists ride right)
    spawn_step: int = 0  # appears at its start (when clear) from this step
    stop_s_m: float = math.inf  # [m] scripted stop point on its path ...
    stop_release_step: int = 10**9  # ... held until this step
    speed_cap_mps: np.ndarray | None = None  # (T,) [m/s] scripted cap on the desired speed
    lane_change: LaneChange | None = None


@dataclasses.dataclass
class PathSpec:
    """A connected lane sequence; ``reference`` replaces its centreline (e.g. an ego lane change)."""

    lanes: list[str]
    reference: maps_lib.ReferencePath | None = None
    left: int = -1  # neighbour paths a driver may change to (indices into World.paths)
    right: int = -1


@dataclasses.dataclass
class PedestrianSpec:
    track_id: str
    waypoints: np.ndarray  # (W, 2) [m] the walk; it waits at waypoint ``gate`` until allowed
    speed_mps: float
    gate: int = 0
    start_step: int = 0
    signal_group: str | None = None  # may pass the gate only with this group green
    wait_for_gap: bool = True  # ... and with no vehicle arriving within PED_GAP_S
    ego_trigger_m: float = math.nan  # ... and with the ego this close (front to crossing)
    crossing_point: np.ndarray | None = None  # (2,) [m] where the walk crosses the road
    length_m: float = 0.6
    width_m: float = 0.6
    category: int = int(types.ObjectCategory.PEDESTRIAN)


@dataclasses.dataclass
class StaticSpec:
    track_id: str
    x: float
    y: float
    heading: float
    length_m: float
    width_m: float
    category: int


@dataclasses.dataclass
class World:
    """One scenario's traffic before the ego drives: the map, paths, agents and lights."""

    layout: layouts.Layout
    road: maps_lib.RoadMap
    paths: list[PathSpec]
    ego: VehicleSpec  # the ego's path, start and (ghost) driver
    vehicles: list[VehicleSpec]
    pedestrians: list[PedestrianSpec] = dataclasses.field(default_factory=list)
    statics: list[StaticSpec] = dataclasses.field(default_factory=list)
    lights: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)  # connector -> (T,)
    num_steps: int = NUM_STEPS


@dataclasses.dataclass
class TrafficLog:
    """A world's simulated traffic: tracks (N, T) without the ego, and the ego slot's track."""

    track_ids: list[str]
    categories: np.ndarray  # (N,) int8
    tracks: types.Trajectory  # (N, T)
    ghost: types.Trajectory  # (1, T) the ego slot (ghost or the given drive)
    ghost_s_m: np.ndarray  # (T,) the ego slot's arc on its path
    freed: np.ndarray  # (F - 1,) vehicles re-simulated in the second pass
    record: dict[str, np.ndarray]  # per-step vehicle state (T, F) for a second pass


STATE_FIELDS = ("row", "s", "v", "d0", "lc_t0", "lc_from", "lc_ds", "active", "done", "still", "lc_done")
ROW_FIELDS = ("row", "lc_from")  # path rows: global in a batch, per world in a record


def _initial_state(bt: batch_lib.Batch) -> dict[str, np.ndarray]:
    shape = (bt.nb, bt.f)
    return {
        "row": bt.row.copy(), "s": bt.s.copy(), "v": bt.v.copy(), "d0": np.zeros(shape),
        "lc_t0": np.full(shape, -1, np.int64), "lc_from": np.full(shape, -1, np.int64),
        "lc_ds": np.zeros(shape), "active": bt.exists & (bt.spawn <= 0), "done": np.zeros(shape, bool),
        "still": np.zeros(shape, np.int64), "lc_done": np.zeros(shape, bool),
    }


def _poses(bt: batch_lib.Batch, st: dict, step: int) -> dict[str, np.ndarray]:
    """Box centre x, y, heading and centre velocity of every vehicle slot now."""
    fr = bt.paths.frame_at(st["row"], st["s"])  # (4, B, F)
    d, rate = behaviour.lateral(bt, st, step)
    nx, ny = -fr[3], fr[2]
    v = st["v"]
    return {
        "x": fr[0] + d * nx, "y": fr[1] + d * ny,
        "heading": np.arctan2(fr[3], fr[2]) + np.arctan2(rate, np.maximum(v, 1.0)),
        "vx": v * fr[2] + rate * nx, "vy": v * fr[3] + rate * ny, "lat": d,
    }


def _ped_positions(bt: batch_lib.Batch, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(B, P, 2) positions and (B, P) headings at arcs u along the pedestrians' waypoints."""
    if bt.p == 0:
        return np.zeros((bt.nb, 0, 2)), np.zeros((bt.nb, 0))
    k = np.clip((bt.ped_arc <= u[..., None]).sum(-1) - 1, 0, bt.ped_wp.shape[2] - 2)
    a = np.take_along_axis(bt.ped_wp, k[..., None, None].repeat(2, -1), 2)[:, :, 0]
    c = np.take_along_axis(bt.ped_wp, (k + 1)[..., None, None].repeat(2, -1), 2)[:, :, 0]
    arc0 = np.take_along_axis(bt.ped_arc, k[..., None], 2)[..., 0]
    seg = c - a
    length = np.linalg.norm(seg, axis=-1)
    frac = np.clip((u - arc0) / np.maximum(length, 1e-9), 0.0, 1.0)
    return a + frac[..., None] * seg, np.arctan2(seg[..., 1], seg[..., 0])


def simulate(worlds: list[World], ego_drives: list[types.Trajectory] | None = None,
             records: list[dict[str, np.ndarray]] | None = None) -> list[TrafficLog]:
    """Step B worlds for their T steps; with ``ego_drives`` (each (1, T)) the second pass.

    records: each world's first-pass TrafficLog.record; vehicles replay it until they react to
    the ego or to a re-simulated vehicle.
    """
    bt = batch_lib.Batch(worlds)
    b, f, t_all, p, sn = bt.nb, bt.f, bt.t, bt.p, bt.s_n
    second = ego_drives is not None
    st = _initial_state(bt)
    rec = None
    if second:
        assert records is not None, "the second pass needs the first pass's records"
        rec = {k: np.zeros((t_all, b, f), dtype=records[0][k].dtype) for k in STATE_FIELDS}
        rec["ped_u"], rec["ped_started"] = np.zeros((t_all, b, p)), np.zeros((t_all, b, p), bool)
        for i, r in enumerate(records):
            for k in STATE_FIELDS + ("ped_u", "ped_started"):
                width = r[k].shape[1]
                rec[k][:, i, :width] = r[k]
            for k in ROW_FIELDS:  # records hold rows within their world
                rec[k][:, i] = np.where(rec[k][:, i] >= 0, rec[k][:, i] + bt.row0[i], -1)
        ego = types.Trajectory.stack([d.map(lambda a: a[:1]) for d in ego_drives], 1, t_all)
        ego = ego.map(lambda a: a[:, 0])  # (B, T)
        ego_s = np.zeros((b, t_all))
        for i in range(b):
            ego_s[i] = bt.refs[int(bt.row[i, 0])].project(np.stack([ego.x[i], ego.y[i]], -1))[0]
        pinned = bt.exists.copy()
        pinned[:, 0] = False
    out = {k: np.zeros((t_all, b, f)) for k in ("x", "y", "heading", "vx", "vy")}
    out_valid = np.zeros((t_all, b, f), bool)
    out_s = np.zeros((t_all, b))
    record = {k: np.zeros((t_all, b, f), dtype=st[k].dtype) for k in STATE_FIELDS}
    ped_u = np.minimum(np.zeros((b, p)), bt.ped_gate)
    ped_started = np.zeros((b, p), bool)
    ped_out = {k: np.zeros((t_all, b, p)) for k in ("x", "y", "heading", "vx", "vy")}
    ped_rec_u, ped_rec_started = np.zeros((t_all, b, p)), np.zeros((t_all, b, p), bool)
    bidx = np.arange(b)[:, None]
    own = np.broadcast_to(np.arange(f)[None, :], (b, f))

    for step in range(t_all):
        if second:
            for k in STATE_FIELDS:
                st[k] = np.where(pinned, rec[k][step], st[k])
            st["s"][:, 0], st["active"][:, 0] = ego_s[:, step], True
            st["v"][:, 0] = np.hypot(ego.vx[:, step], ego.vy[:, step])
            st["row"][:, 0], st["lc_t0"][:, 0] = bt.row[:, 0], -1
        for k in STATE_FIELDS:
            record[k][step] = st[k]
        pose = _poses(bt, st, step)
        if second:
            for k in ("x", "y", "heading", "vx", "vy"):
                pose[k][:, 0] = getattr(ego, k)[:, step]
        active = st["active"]
        for k in ("x", "y", "heading", "vx", "vy"):
            out[k][step] = pose[k]
        out_valid[step] = active
        out_s[step] = st["s"][:, 0]

        # pedestrians now (the second pass replays the first's)
        if second:
            ped_u, ped_started = rec["ped_u"][step], rec["ped_started"][step]
        ped_rec_u[step], ped_rec_started[step] = ped_u, ped_started
        ped_xy, ped_h = _ped_positions(bt, ped_u)
        moving = ped_started & (ped_u < bt.ped_total) | (ped_u < bt.ped_gate)
        ped_v = np.where(moving & bt.ped_exists, bt.ped_speed, 0.0)
        for k, val in (("x", ped_xy[..., 0]), ("y", ped_xy[..., 1]), ("heading", ped_h),
                       ("vx", ped_v * np.cos(ped_h)), ("vy", ped_v * np.sin(ped_h))):
            ped_out[k][step] = val
        if step == t_all - 1:
            break

        # 2. leaders among every object now (+ the boxes walking pedestrians sweep)
        sweep = ped_started & (ped_u < bt.ped_total) & bt.ped_exists
        reach = bt.ped_speed * PED_SWEEP_S
        vis = active.copy()  # the ghost too: followers queue behind where the ego will be
        objects = types.Trajectory(
            x=np.concatenate([pose["x"], ped_xy[..., 0], bt.st["x"],
                              ped_xy[..., 0] + 0.5 * reach * np.cos(ped_h)], 1),
            y=np.concatenate([pose["y"], ped_xy[..., 1], bt.st["y"],
                              ped_xy[..., 1] + 0.5 * reach * np.sin(ped_h)], 1),
            heading=np.concatenate([pose["heading"], ped_h, bt.st["heading"], ped_h], 1),
            vx=np.concatenate([pose["vx"], ped_v * np.cos(ped_h), np.zeros((b, sn)), np.zeros((b, p))], 1),
            vy=np.concatenate([pose["vy"], ped_v * np.sin(ped_h), np.zeros((b, sn)), np.zeros((b, p))], 1),
            length=np.concatenate([bt.length, bt.ped_size[..., 0], bt.st["length"], reach + 0.8], 1),
            width=np.concatenate([bt.width, bt.ped_size[..., 1], bt.st["width"], np.full((b, p), 1.2)], 1),
            valid=np.concatenate([vis, bt.ped_exists, bt.st_exists, sweep], 1),
        )
        spawn_now = bt.exists & ~active & ~st["done"] & (bt.spawn <= step)
        look = np.clip(2.0 * (bt.s0 + st["v"] * bt.headway + st["v"] ** 2 / (2 * bt.b)), 30.0, 150.0)
        lead = paths_lib.corridor_leaders(bt.paths, st["row"], st["s"], bt.length, bt.width, look,
                                          active | spawn_now, objects, exclude=own)
        gap, lead_v, lead_i = lead.gap_m, lead.speed_mps, lead.index
        changing = st["lc_t0"] >= 0
        if changing.any():  # mid-change, also keep clear of the old lane's leader
            old_s = st["s"] + st["lc_ds"]
            old_row = np.where(changing, st["lc_from"], st["row"])
            d_now, _ = behaviour.lateral(bt, st, step)
            still_old = changing & (np.abs(d_now - bt.lateral) > 1.0)
            lo = paths_lib.corridor_leaders(bt.paths, old_row, old_s, bt.length, bt.width, look,
                                            still_old & active, objects, exclude=own)
            closer = still_old & (lo.gap_m < gap)
            gap, lead_v, lead_i = (np.where(closer, lo.gap_m, gap), np.where(closer, lo.speed_mps, lead_v),
                                   np.where(closer, lo.index, lead_i))

        # spawns: appear when the entry is clear
        if spawn_now.any():
            ok = spawn_now & (gap > bt.s0 + st["v"] * bt.headway * 0.7)
            i, j = np.nonzero(ok)  # no vehicle (of that world) where it would appear
            near = np.hypot(pose["x"][i] - pose["x"][i, j][:, None], pose["y"][i] - pose["y"][i, j][:, None])
            clash = (near < 0.5 * (bt.length[i] + bt.length[i, j][:, None]) + 1.0) & vis[i]
            ok[i[clash.any(-1)], j[clash.any(-1)]] = False
            st["active"] = active = active | ok
            st["v"] = np.where(ok, np.minimum(st["v"], np.where(np.isfinite(gap), lead_v + 2.0, np.inf)), st["v"])

        # 3. stops: lights, scripted stops, right of way, path end
        front = 0.5 * bt.length
        v = st["v"]
        stop_gap = np.full((b, f), np.inf)
        li = bt.stop_light[st["row"]]  # (B, F, C)
        stop_s = bt.paths.stop_s_m[st["row"]]
        state = bt.light_states[bidx[..., None], np.maximum(li, 0), step]
        g_light = stop_s - (st["s"] + front)[..., None]
        can_stop = g_light > v[..., None] ** 2 / (2.0 * bt.b[..., None])
        must = (li >= 0) & (stop_s > st["s"][..., None]) & (
            (state == types.TrafficLight.RED) | ((state == types.TrafficLight.YELLOW) & can_stop))
        light_gap = np.where(must, g_light, np.inf).min(-1, initial=np.inf)
        stop_gap = np.minimum(stop_gap, light_gap)
        scripted = (step < bt.stop_release) & (st["s"] + front < bt.stop_s + 1.0)
        stop_gap = np.minimum(stop_gap, np.where(scripted, bt.stop_s - (st["s"] + front), np.inf))
        yield_gap, yield_to = behaviour.right_of_way(bt, st, active, light_gap, second)
        stop_gap = np.minimum(stop_gap, yield_gap)

        # 4. IDM towards the anticipated limit
        allow = bt.paths.value_at(bt.v_allow, st["row"], st["s"])
        v0 = np.minimum(np.minimum(bt.v_factor * allow, bt.v_max), bt.cap[:, :, step])
        acc = behaviour.idm_accel(v, gap, lead_v, v0, bt.headway, bt.s0, bt.a, bt.b)
        acc = np.minimum(acc, behaviour.idm_accel(v, stop_gap, 0.0, v0, bt.headway, np.minimum(bt.s0, 1.0), bt.a, bt.b))
        want = (v < 0.1) & (acc > 0)  # free to go after standing: the driver reacts first
        st["still"] = np.where(want, st["still"] + 1, 0)
        hold = want & (st["still"] < bt.reaction)
        acc = np.where(hold, 0.0, np.clip(acc, -bt.b_max, bt.a))
        if second:
            newly = pinned & active & (((lead_i >= 0) & ((lead_i == 0) | ~_pinned_at(pinned, lead_i)))
                                       | ((yield_to >= 0) & ((yield_to == 0) | ~_pinned_at(pinned, yield_to))))
            pinned &= ~newly

        # 5. lane changes
        behaviour.lane_changes(bt, st, pose, gap, lead_v, acc, v0, objects, active, step)

        # 6. integrate; pedestrians walk; leave at the path's end
        v_new = np.maximum(v + acc * DT_S, 0.0)
        ds = np.maximum(0.5 * (v + v_new) * DT_S, 0.0)
        st["s"] = np.where(active, st["s"] + ds, st["s"])
        st["v"] = np.where(active, v_new, st["v"])
        st["lc_t0"] = np.where((st["lc_t0"] >= 0) & (step + 1 - st["lc_t0"] >= bt.lc_steps), -1, st["lc_t0"])
        end = bt.paths.length_m[st["row"]] - 0.5
        leave = active & (st["s"] >= end)
        leave[:, 0] = False
        st["s"][:, 0] = np.minimum(st["s"][:, 0], end[:, 0])
        st["active"] = active & ~leave
        st["done"] |= leave
        ped_u, ped_started = behaviour.walk(bt, ped_u, ped_started, pose, active, vis, st, step)

    record["ped_u"], record["ped_started"] = ped_rec_u, ped_rec_started
    return _logs(bt, out, out_valid, out_s, ped_out, record, None if not second else ~pinned)


def _pinned_at(pinned: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """pinned[b, idx[b, f]] for object indices idx (vehicle slots only; others count as pinned)."""
    f = pinned.shape[1]
    inside = (idx >= 0) & (idx < f)
    return np.where(inside, np.take_along_axis(pinned, np.clip(idx, 0, f - 1), 1), True)


def _logs(bt: batch_lib.Batch, out: dict, out_valid: np.ndarray, out_s: np.ndarray, ped_out: dict, record: dict,
          freed: np.ndarray | None) -> list[TrafficLog]:
    logs = []
    t_all = bt.t
    for i, w in enumerate(bt.worlds):
        nv, npd, ns = len(w.vehicles), len(w.pedestrians), len(w.statics)
        n = nv + npd + ns
        tr = types.Trajectory.zeros((n, t_all))
        for k in ("x", "y", "heading", "vx", "vy"):
            getattr(tr, k)[:nv] = out[k][:, i, 1:1 + nv].T
            getattr(tr, k)[nv:nv + npd] = ped_out[k][:, i, :npd].T
        tr.valid[:nv] = out_valid[:, i, 1:1 + nv].T
        tr.length[:nv] = bt.length[i, 1:1 + nv, None]
        tr.width[:nv] = bt.width[i, 1:1 + nv, None]
        tr.valid[nv:nv + npd] = True
        tr.length[nv:nv + npd] = bt.ped_size[i, :npd, 0, None]
        tr.width[nv:nv + npd] = bt.ped_size[i, :npd, 1, None]
        for k, key in (("x", "x"), ("y", "y"), ("heading", "heading"), ("length", "length"), ("width", "width")):
            getattr(tr, k)[nv + npd:] = bt.st[key][i, :ns, None]
        tr.valid[nv + npd:] = True
        object.__setattr__(tr, "heading", types.wrap_angle(tr.heading))
        cats = np.concatenate([bt.category[i, 1:1 + nv], bt.ped_cat[i, :npd], bt.st_cat[i, :ns]]).astype(np.int8)
        ghost = types.Trajectory.zeros((1, t_all))
        for k in ("x", "y", "heading", "vx", "vy"):
            getattr(ghost, k)[0] = out[k][:, i, 0]
        ghost.length[:], ghost.width[:], ghost.valid[:] = types.EGO.length_m, types.EGO.width_m, True
        object.__setattr__(ghost, "heading", types.wrap_angle(ghost.heading))
        logs.append(TrafficLog(
            track_ids=bt.ids[i][1:] + bt.ped_ids[i] + bt.st_ids[i], categories=cats, tracks=tr, ghost=ghost,
            ghost_s_m=out_s[:, i].copy(),
            freed=np.zeros(nv, bool) if freed is None else freed[i, 1:1 + nv].copy(),
            record={**{k: (np.where(record[k][:, i, :1 + nv] >= 0, record[k][:, i, :1 + nv] - bt.row0[i], -1)
                           if k in ROW_FIELDS else record[k][:, i, :1 + nv].copy()) for k in STATE_FIELDS},
                    "ped_u": record["ped_u"][:, i, :npd].copy(),
                    "ped_started": record["ped_started"][:, i, :npd].copy()}))
    return logs
