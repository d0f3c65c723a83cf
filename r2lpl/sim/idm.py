"""The Intelligent Driver Model as pure vectorised functions (METRICS.md "Simulation protocol", R).

IDM (Treiber et al.) gives an acceleration from the own speed, the bumper-to-bumper gap to the
leader and the leader's speed along the path:

    a = a_max * (1 - (v / v0)^delta - (s* / s)^2),
    s* = s0 + max(0, v * T + v * (v - v_lead) / (2 * sqrt(a_max * b))),

with the devkit's constants (idm_agents_observation.yaml): s0 = 1 m, T = 1.5 s, a_max = 1 m/s^2,
b = 2 m/s^2, delta = 4, and the gap clamped below at s0 (the devkit's guard against division by
zero). A free road is ``lead_distance = inf``. The devkit's forward-Euler update clips the
acceleration to [-b, a_max] and the speed at 0 (`longitudinal_step`). Every function works on
arrays of any common shape.

Differences from the devkit (idm_policy.py), each on purpose:
- the dynamic part of s* is clipped at 0 (standard IDM); the devkit squares a negative s* behind
  a faster leader and so brakes for it;
- the target speed is the lane speed limit (METRICS.md); the devkit's setter for it assigns
  nothing, so its agents always aim at 10 m/s.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from r2lpl.sim import paths as paths_lib

# Corridor length for the leader search: a stopped leader farther than
# LOOKAHEAD_GAP_FACTOR * s*(v, 0) changes the acceleration by < a_max / factor^2.
LOOKAHEAD_GAP_FACTOR = 2.0
LOOKAHEAD_MIN_M = 30.0  # [m]
LOOKAHEAD_MAX_M = 150.0  # [m]


@dataclasses.dataclass(frozen=True)
class IDMConfig:
    """IDM constants (METRICS.md; devkit idm_agents_observation.yaml)."""

    default_target_speed_mps: float = 10.0  # [m/s] where the lane speed limit is unknown
    min_gap_m: float = 1.0  # [m] s0
    headway_s: float = 1.5  # [s] T
    accel_max_mps2: float = 1.0  # [m/s^2] a_max
    decel_max_mps2: float = 2.0  # [m/s^2] b, comfortable deceleration and the Euler clip
    exponent: float = 4.0  # delta


def target_speed(speed_limit_mps: np.ndarray, cfg: IDMConfig = IDMConfig()) -> np.ndarray:
    """v0 [m/s]: the lane speed limit, the default where it is unknown (NaN) or not positive."""
    limit = np.asarray(speed_limit_mps, dtype=np.float64)
    known = np.isfinite(limit) & (limit > 0)
    return np.where(known, limit, cfg.default_target_speed_mps)


def desired_gap(speed_mps: np.ndarray, lead_speed_mps: np.ndarray,
                cfg: IDMConfig = IDMConfig()) -> np.ndarray:
    """s* [m] = s0 + max(0, v T + v (v - v_lead) / (2 sqrt(a_max b)))."""
    v = np.asarray(speed_mps, dtype=np.float64)
    dynamic = v * cfg.headway_s + v * (v - lead_speed_mps) / (
        2.0 * np.sqrt(cfg.accel_max_mps2 * cfg.decel_max_mps2))
    return cfg.min_gap_m + np.maximum(dynamic, 0.0)


def idm_acceleration(speed: np.ndarray, lead_distance: np.ndarray, lead_speed: np.ndarray,
                     target_speed: np.ndarray, cfg: IDMConfig = IDMConfig()) -> np.ndarray:
    """Unclipped IDM acceleration [m/s^2].

    speed, lead_speed [m/s] (leader's speed along the path), lead_distance [m] bumper to bumper
    (inf: free road), target_speed v0 [m/s] (> 0).
    """
    v = np.asarray(speed, dtype=np.float64)
    gap = np.maximum(np.asarray(lead_distance, dtype=np.float64), cfg.min_gap_m)
    ratio = v / target_speed
    if cfg.exponent == 4.0:  # the usual case, without the slow general power
        ratio = ratio * ratio
        free = ratio * ratio
    else:
        free = ratio ** cfg.exponent
    interaction = desired_gap(v, lead_speed, cfg) / gap  # 0 where the road is free (gap inf)
    interaction *= interaction
    return cfg.accel_max_mps2 * (1.0 - free - interaction)


def lookahead_distance(speed_mps: np.ndarray, cfg: IDMConfig = IDMConfig()) -> np.ndarray:
    """Corridor length [m] searched for a leader: LOOKAHEAD_GAP_FACTOR * s*(v, stopped leader)."""
    gap = LOOKAHEAD_GAP_FACTOR * desired_gap(speed_mps, 0.0, cfg)
    return np.clip(gap, LOOKAHEAD_MIN_M, LOOKAHEAD_MAX_M)


def longitudinal_step(progress_m: np.ndarray, speed_mps: np.ndarray, accel_mps2: np.ndarray,
                      dt_s: float, cfg: IDMConfig = IDMConfig(), semi_implicit: bool = False
                      ) -> tuple[np.ndarray, np.ndarray]:
    """One step of v' = max(0, v + clip(a, -b, a_max) dt) and s' = s + v dt (the devkit's Euler).

    ``semi_implicit``: s' = s + v' dt instead. For plans: a first pose moved by the old v dt
    would make a perfectly tracked ego keep its speed forever.
    """
    a = np.clip(accel_mps2, -cfg.decel_max_mps2, cfg.accel_max_mps2)
    speed = np.maximum(speed_mps + a * dt_s, 0.0)
    return progress_m + (speed if semi_implicit else speed_mps) * dt_s, speed


def follow_path(path: paths_lib.BatchedPaths, rows: np.ndarray, progress_m: np.ndarray,
                speed_mps: np.ndarray, accel_mps2: np.ndarray, dt_s: float,
                cfg: IDMConfig = IDMConfig()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Path-following state update: advance by v dt along path ``rows``; pose = path pose there.

    Returns (progress [m], speed [m/s], pose (..., 3) x, y [m], heading [rad] = path heading).
    Progress is clamped to the path's length: an agent at the end of its path stays there.
    """
    progress, speed = longitudinal_step(progress_m, speed_mps, accel_mps2, dt_s, cfg)
    progress = np.minimum(progress, path.length_m[rows])
    return progress, speed, path.pose_at(rows, progress)
