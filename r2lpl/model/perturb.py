"""State perturbation of expert samples: recovery data for pretraining (issue 17).

Every pretraining state lies exactly on the expert's log, so the planner never sees a state
off the log and how the expert would return, and closed loop drifts it there at once. PlanTF's
remedy, as measured there (Test14-random NR 71.9 -> 86.0): move the current ego pose (x, y,
heading) and speed by a random offset, re-centre the scene on the moved pose, and keep the
expert's future as the target. Here the target rejoins the log smoothly instead of jumping to
it: a quintic from the moved state (its pose and speed, no acceleration) to the logged pose
and velocity at ``rejoin_s`` (Diffusion Planner's choice), then the log itself.

Pure functions over arrays; `perturbed_observation` builds the Observation the features are
taken from, so a perturbed sample's features are exactly those built at the perturbed pose.
"""

from __future__ import annotations

import dataclasses
import zlib

import numpy as np

from r2lpl.model import anchors as anchors_lib
from r2lpl.sim import controller as controller_lib
from r2lpl.sim import geometry, planners, types

StateIndex = controller_lib.StateIndex


@dataclasses.dataclass(frozen=True)
class PerturbConfig:
    """Which recorded expert states get a perturbed copy, and how far it is moved (uniform draws)."""

    fraction: float = 0.0  # share of recorded states that also get a perturbed copy (0 = off)
    longitudinal_m: float = 1.0  # offset along the ego heading, uniform in ± [m]
    lateral_m: float = 0.75  # offset across it [m]
    heading_rad: float = 0.35  # heading offset [rad]
    speed_mps: float = 1.0  # speed offset [m/s] (the speed stays >= 0)
    rejoin_s: float = 2.0  # the target rejoins the logged future by this time [s]; 0 = the log as is
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0.0 <= self.fraction <= 1.0:
            raise ValueError(f"perturb config: fraction must lie in [0, 1], got {self.fraction}")
        for name in ("longitudinal_m", "lateral_m", "heading_rad", "speed_mps", "rejoin_s"):
            if getattr(self, name) < 0:
                raise ValueError(f"perturb config: {name} must be >= 0, got {getattr(self, name)}")
        if 0 < self.rejoin_s and not np.any(np.isclose(anchors_lib.ANCHOR_TIMES_S, self.rejoin_s)):
            raise ValueError(f"perturb config: rejoin_s {self.rejoin_s} must be one of the anchor times "
                             f"{anchors_lib.ANCHOR_TIMES_S.round(1).tolist()} s")


def draw_offsets(scenario_ids, steps, cfg: PerturbConfig) -> tuple[np.ndarray, np.ndarray]:
    """(chosen (S,) bool, offsets (S, 4) [dx_m, dy_m, dheading_rad, dspeed_mps], ego frame).

    Each state's draw depends only on (seed, scenario id, step), so samples are the same for
    any batch composition or worker count."""
    num = len(steps)
    chosen = np.zeros(num, bool)
    offsets = np.zeros((num, 4))
    half = np.array([cfg.longitudinal_m, cfg.lateral_m, cfg.heading_rad, cfg.speed_mps])
    for i, (sid, step) in enumerate(zip(scenario_ids, steps)):
        rng = np.random.default_rng([cfg.seed, zlib.crc32(str(sid).encode()), int(step)])
        chosen[i] = rng.random() < cfg.fraction
        offsets[i] = rng.uniform(-1.0, 1.0, 4) * half
    return chosen, offsets


def perturb_states(ego_states: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """(S, 7) rear-axle states moved by offsets (S, 4) given in each state's own ego frame."""
    st = np.array(ego_states, dtype=np.float64)
    h = st[:, StateIndex.HEADING]
    c, s = np.cos(h), np.sin(h)
    st[:, StateIndex.X] += c * offsets[:, 0] - s * offsets[:, 1]
    st[:, StateIndex.Y] += s * offsets[:, 0] + c * offsets[:, 1]
    st[:, StateIndex.HEADING] = h + offsets[:, 2]
    st[:, StateIndex.VELOCITY] = np.maximum(0.0, st[:, StateIndex.VELOCITY] + offsets[:, 3])
    return st


def collides_now(ego_states: np.ndarray, agents_now: types.Trajectory) -> np.ndarray:
    """(S,) whether the ego box at rear-axle states (S, 7) overlaps any valid object box now
    (agents_now (S, N): the objects at the current step)."""
    h = ego_states[:, StateIndex.HEADING]
    ex, ey = controller_lib.rear_axle_to_center(ego_states[:, StateIndex.X], ego_states[:, StateIndex.Y], h)
    hit = geometry.boxes_overlap(ex[:, None], ey[:, None], h[:, None], types.EGO.length_m, types.EGO.width_m,
                                 agents_now.x, agents_now.y, agents_now.heading, agents_now.length,
                                 agents_now.width)
    return (hit & agents_now.valid).any(1)


def _moved_history(history: types.Trajectory, old: np.ndarray, new: np.ndarray) -> types.Trajectory:
    """(S, 1, H) box-centre history moved rigidly with the rear-axle pose old (S, 7) -> new (S, 7),
    velocities rotated with it and the current frame's scaled to the new speed."""
    dh = (new[:, StateIndex.HEADING] - old[:, StateIndex.HEADING])[:, None, None]
    c, s = np.cos(dh), np.sin(dh)
    ox, oy = old[:, StateIndex.X][:, None, None], old[:, StateIndex.Y][:, None, None]
    nx, ny = new[:, StateIndex.X][:, None, None], new[:, StateIndex.Y][:, None, None]
    px, py = history.x - ox, history.y - oy
    vx, vy = c * history.vx - s * history.vy, s * history.vx + c * history.vy
    v_old = old[:, StateIndex.VELOCITY][:, None]
    ratio = np.where(v_old > 1e-3, new[:, StateIndex.VELOCITY][:, None] / np.maximum(v_old, 1e-3), 1.0)
    vx[..., -1] *= ratio
    vy[..., -1] *= ratio
    slow = v_old[:, 0] <= 1e-3  # standing: the new speed points along the new heading
    vx[slow, :, -1] = (new[slow, StateIndex.VELOCITY] * np.cos(new[slow, StateIndex.HEADING]))[:, None]
    vy[slow, :, -1] = (new[slow, StateIndex.VELOCITY] * np.sin(new[slow, StateIndex.HEADING]))[:, None]
    return dataclasses.replace(history, x=nx + c * px - s * py, y=ny + s * px + c * py,
                               heading=history.heading + dh, vx=vx, vy=vy)


def perturbed_observation(obs: planners.Observation, rows: np.ndarray, new_states: np.ndarray
                          ) -> planners.Observation:
    """The Observation with the ego of scenes ``rows`` moved to new_states (len(rows), 7): its
    state and its own history move; the scene (agents, map, route, lights) stays where it is."""
    ego_state = np.array(obs.ego_state, dtype=np.float64)
    old = ego_state[rows]
    ego_state[rows] = new_states
    moved = _moved_history(obs.ego_history.map(lambda a: np.asarray(a)[rows]), old, new_states)
    history = obs.ego_history.map(lambda a: np.array(a))
    for name in ("x", "y", "heading", "vx", "vy"):
        getattr(history, name)[rows] = getattr(moved, name)
    return dataclasses.replace(obs, ego_state=ego_state, ego_history=history)


def _quintic(p0, v0, p1, v1, duration_s: float, t: np.ndarray) -> np.ndarray:
    """Quintic Hermite positions at times t (Q,) [s] from (p0, v0) to (p1, v1), zero acceleration
    at both ends; p, v (S, 2) -> (S, Q, 2)."""
    tau = (t / duration_s)[None, :, None]
    h0 = 1 - 10 * tau**3 + 15 * tau**4 - 6 * tau**5
    h1 = tau - 6 * tau**3 + 8 * tau**4 - 3 * tau**5
    h4 = -4 * tau**3 + 7 * tau**4 - 3 * tau**5
    h5 = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    return (h0 * p0[:, None] + h1 * duration_s * v0[:, None] + h4 * duration_s * v1[:, None]
            + h5 * p1[:, None])


def rejoining_future(future_ego_frame: np.ndarray, speed_mps: np.ndarray, rejoin_s: float) -> np.ndarray:
    """The target of a moved state: the logged future (S, 20, 3) at ANCHOR_TIMES_S, already in the
    moved ego frame, rejoined from the ego (origin, heading 0, speed (S,)) by a quintic that
    meets the log's pose and velocity at rejoin_s; the log itself after. rejoin_s 0: unchanged."""
    fut = np.array(future_ego_frame, dtype=np.float64)
    if rejoin_s <= 0:
        return fut
    t = anchors_lib.ANCHOR_TIMES_S
    j = int(np.argmin(np.abs(t - rejoin_s)))
    nxt, prv = min(j + 1, len(t) - 1), max(j - 1, 0)
    v1 = (fut[:, nxt, :2] - fut[:, prv, :2]) / (t[nxt] - t[prv])  # (S, 2) the log's velocity there
    p0 = np.zeros((len(fut), 2))
    v0 = np.stack([np.asarray(speed_mps, np.float64), np.zeros(len(fut))], -1)
    head = t[: j + 1]
    pos = _quintic(p0, v0, fut[:, j, :2], v1, t[j], head)  # (S, j + 1, 2)
    # headings along the curve: the direction of motion, from one-sided differences of the curve
    # with the start included; where it barely moves, the log's heading blended in
    prev = np.concatenate([np.zeros((len(fut), 1, 2)), pos[:, :-1]], 1)
    step = pos - prev
    moving = np.hypot(step[..., 0], step[..., 1]) > 1e-3
    tau = head / t[j]
    blend = fut[:, : j + 1, 2] * (10 * tau**3 - 15 * tau**4 + 6 * tau**5)
    heading = np.where(moving, np.arctan2(step[..., 1], step[..., 0]), blend)
    heading[:, -1] = fut[:, j, 2]
    fut[:, : j + 1, :2] = pos
    fut[:, : j + 1, 2] = heading
    return fut
