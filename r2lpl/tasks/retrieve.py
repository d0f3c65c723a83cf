"""Target retrieval at mined rollout states (METHOD.md §5, R² part 2), and the RoaD-style baseline.

For one mined state s^pi_t (`retrieve_rollout.restore_scene`: the rollout's ego state in the logged scene at
that step), `retrieve_target` reads as METHOD.md §5's steps:

1. deviation   — `state_deviation` from the log at the same time, `deviation_class`;
2. preselect   — `preselect_anchors`: route-compatible, drivable anchors, the stop anchor kept;
3. Q           — `rule_scores` (model.targets.score_anchors: tracker + bicycle, then Q);
                 valid = Q > 0, none valid -> `Unrecoverable` (counted by the caller);
4. signals     — `normalised_rule_score` (q-bar), `reference_consistency` (c^ref),
                 `expert_consistency` (c^E);
5. scores      — `target_scores`: class weights and the near-log gate; with
                 ``plan_weight`` > 0 (ours), `with_plan_consistency` mixes in c^P, the
                 closeness to the anchor the policy itself chose at the state;
6. target      — the top 256 positive anchors as a `RetrievedTarget`; a frame whose best score
                 y* <= min_best_score (code: 0.15) is `Unrecoverable` with LOW_BEST_SCORE.

Mode "road" (METHOD.md §7, RoaD-style SFT) replaces 2-6 by `road_target`: the logged expert
future re-anchored at the rollout state, its nearest anchors by distance, no Q filter.

METHOD.md gives no numbers for c^ref and c^E's alpha_H, alpha_P, alpha_psi, alpha_v; the
defaults below are ours (documented per field): they put an anchor that follows the log
within ~0.5 m, ~5 % progress, ~1 deg and ~0.3 m/s above the near-log gate's 0.75.
"""

from __future__ import annotations

import dataclasses
import enum
import time
import typing
from typing import Annotated, ClassVar, Literal, Optional, Union

import numpy as np

from r2lpl import configs

from r2lpl.model import anchors as anchors_lib
from r2lpl.model import targets as targets_lib
from r2lpl.sim import controller as controller_lib
from r2lpl.sim import kernels as sim_kernels
from r2lpl.sim import maps as maps_lib
from r2lpl.sim import scorer as scorer_lib
from r2lpl.sim import types

Mode = Literal["r2", "road"]
MODES = typing.get_args(Mode)
NO_VALID_ANCHOR = "no_valid_anchor"  # every preselected anchor has Q = 0
NO_EXPERT_FUTURE = "no_expert_future"  # RoaD mode: the log has no future at this step
LOW_BEST_SCORE = "low_best_score"  # y* <= min_best_score: the code's frame filter
CLASS_NOT_RETRIEVED = "class_not_retrieved"  # the state's class is not in RetrievalConfig.classes
UNRECOVERABLE_REASONS = (NO_VALID_ANCHOR, NO_EXPERT_FUTURE, LOW_BEST_SCORE, CLASS_NOT_RETRIEVED)
StateClass = Literal["near", "recoverable", "far"]  # RecoverabilityClass by name (storage.schemas.STATE_CLASSES)
Controller = Literal["lqr-batch", "lqr", "none"]
CONTROLLERS = typing.get_args(Controller)
SCORE_HORIZON_STEPS = 40  # 4 s of logged futures at 0.1 s are needed beyond "now"
_MID_POSE = anchors_lib.ANCHOR_STEPS // 2 - 1  # pose at 2.0 s: the anchor's mid point
_END_POSE = anchors_lib.ANCHOR_STEPS - 1  # pose at 4.0 s


class RecoverabilityClass(enum.IntEnum):
    """METHOD.md §5 step 1: how far the rollout state is from the log at the same time."""

    NEAR = 0
    RECOVERABLE = 1
    FAR = 2


@configs.stage_config
class RetrievalConfig:
    """METHOD.md §5 numbers as defaults; fields marked "ours" are not in METHOD.md."""
    label: ClassVar[str] = "retrieval"

    mode: Annotated[Mode, configs.field(
        "r2: retrieved targets | road: the log re-anchored (RoaD-style SFT, the ablation)")] = "r2"
    classes: Annotated[tuple[StateClass, ...], configs.field(
        "(ours) deviation classes given a target; a mined state of another class is discarded "
        "(class_not_retrieved) before preselection. METHOD.md: all three", min_length=1)] = (
        "near", "recoverable", "far")
    # 1. deviation classes (inclusive bounds)
    near_position_m: Annotated[float, configs.field("[m] near: position deviation at most this ...")] = 1.0
    near_heading_deg: Annotated[float, configs.field("[deg] ... heading deviation at most this ...")] = 15.0
    near_speed_mps: Annotated[float, configs.field("[m/s] ... and speed deviation at most this")] = 2.0
    recoverable_position_m: Annotated[float, configs.field(
        "[m] recoverable: position deviation at most this ...")] = 5.0
    recoverable_heading_deg: Annotated[float, configs.field(
        "[deg] ... and heading deviation at most this; else far")] = 45.0
    # 2. preselection (code): at the anchor's mid (2 s) and end (4 s) points
    max_candidates: Annotated[int, configs.field(
        "(code) at most this many preselected anchors are scored", ge=1)] = 1024
    route_distance_m: Annotated[float, configs.field("[m] mid/end point at most this far from the route's path")] = 6.0
    route_heading_deg: Annotated[float, configs.field("[deg] mid/end heading within this of the path's")] = 60.0
    drivable_margin_m: Annotated[float, configs.field(
        "[m] (ours) mid/end rear axle at most this far outside the drivable area")] = 0.0
    # 3. Q: feasible under the tracker (the method's code, METHOD.md "feasible"): "lqr-batch" (default)
    # fits each anchor once and tracks it, as PDM scores its proposals (tuplan_garage's batch
    # tracker; 8 ms per frame of ~400 anchors against 30 ms, bench/retrieve.py); "lqr" refits the
    # rest of the anchor every step (the devkit's closed-loop tracker); "none" = as planned
    controller: Annotated[Controller, configs.field(
        "tracker under which Q is scored: lqr-batch | lqr | none (as planned)")] = "lqr-batch"
    scorer: Annotated[scorer_lib.ScorerConfig, configs.field(
        "constants of Q (sim.scorer.ScorerConfig)")] = scorer_lib.ScorerConfig()
    # 4. signals (all ours). c^ref = exp(-mean dist / ref_distance_scale_m - mean |dpsi| / ref_heading_scale_rad)
    ref_distance_scale_m: Annotated[float, configs.field(
        "[m] c^ref: half a lane, e^-1 at a mean half-lane offset")] = 1.75
    ref_heading_scale_rad: Annotated[float, configs.field("[rad] c^ref heading scale (~14 deg)")] = 0.25
    # c^E = exp(-aH dH - aP dP - apsi dpsi - av dv)
    alpha_shape: Annotated[float, configs.field(
        "[1/m] c^E on d_H, the symmetric Hausdorff distance of the positions")] = 0.2
    alpha_progress: Annotated[float, configs.field(
        "c^E on d_P = |p_a - p_E| / max(|p_a|, |p_E|, progress_floor_m)")] = 1.0
    alpha_heading: Annotated[float, configs.field("[1/rad] c^E on d_psi, the mean absolute heading difference")] = 1.0
    alpha_speed: Annotated[float, configs.field("[s/m] c^E on d_v, the mean absolute speed difference")] = 0.2
    progress_floor_m: Annotated[float, configs.field("[m] keeps d_P finite for a standing expert and anchor")] = 2.0
    # 5. class weights (q-bar, c^ref, c^E) and the near-log gate
    weights_near: Annotated[tuple[float, float, float], configs.field(
        "(q-bar, c^ref, c^E) weights of a near state")] = (0.10, 0.10, 0.80)
    weights_recoverable: Annotated[tuple[float, float, float], configs.field(
        "(q-bar, c^ref, c^E) of a recoverable state")] = (0.65, 0.30, 0.05)
    weights_far: Annotated[tuple[float, float, float], configs.field(
        "(q-bar, c^ref, c^E) of a far state")] = (0.80, 0.20, 0.00)
    near_gate_margin: Annotated[float, configs.field("near-log gate: c^E within this of the best ...")] = 0.05
    near_gate_min: Annotated[float, configs.field("... and at least this stay positive")] = 0.75
    # 5b. plan consistency (ours; README "rules of the rounds"): among near-equal corrections the
    # one closest to what the policy was doing, so consecutive targets do not jump between plans
    plan_weight: Annotated[float, configs.field(
        "(ours) w_P: y <- (1 - w_P) y + w_P c^P on the positives, c^P = exp(-d / plan_distance_scale_m), "
        "d the mean distance [m] from the anchor pi chose at the state; 0: METHOD.md", ge=0.0, le=1.0)] = 0.0
    plan_distance_scale_m: Annotated[float, configs.field(
        "[m] (ours) c^P: e^-1 at this mean distance from the policy's own anchor", gt=0.0)] = 1.0
    # 6. stored target
    top_k: Annotated[int, configs.field("positive anchors stored per target", ge=1)] = 256
    min_best_score: Annotated[Optional[float], configs.field(
        "(code; METHOD.md §5.6) drop a frame whose best score y* <= this; None: keep all")] = 0.15
    # RoaD mode (ours): the pretraining "distance" kernel (model.targets.TargetConfig defaults)
    road_num_nearest: Annotated[int, configs.field("(ours) RoaD mode: the nearest anchors kept", ge=1)] = 128
    road_temperature_m: Annotated[float, configs.field(
        "[m] (ours) RoaD mode: y = exp(-d / T), d the mean position error")] = 1.0

    def class_weights(self, cls: RecoverabilityClass) -> tuple[float, float, float]:
        return {RecoverabilityClass.NEAR: self.weights_near, RecoverabilityClass.RECOVERABLE:
                self.weights_recoverable, RecoverabilityClass.FAR: self.weights_far}[RecoverabilityClass(cls)]


@dataclasses.dataclass(frozen=True)
class SceneState:
    """What retrieval needs at one mined state: the rollout's ego in the logged scene.

    ``agents_future`` (N, 41) the logged objects from now (index 0) at 0.1 s, ego excluded,
    invalid past the log's end; ``expert_future`` (41, 3) the logged ego's rear-axle poses
    from now and ``expert_speed_mps`` (41,), with ``expert_valid`` (41,); ``light_lanes`` (K,)
    the road-map lanes with a light and ``light_states`` (K, 41) their TrafficLight codes from now.
    """

    scenario_id: str
    step: int  # the step's index in the source (aligned index for a SimBatch)
    ego_state: np.ndarray  # (7,) rear-axle dynamic state (controller.StateIndex)
    ego_history: types.Trajectory | None  # (1, H) ego box history up to now (for features)
    agents_future: types.Trajectory
    categories: np.ndarray  # (N,)
    road_map: maps_lib.RoadMap
    route: maps_lib.ReferencePath
    expert_future: np.ndarray
    expert_speed_mps: np.ndarray
    expert_valid: np.ndarray
    dt: float  # [s]
    light_lanes: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))  # (K,) lane indices
    light_states: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 41), np.int8))  # (K, 41) from now
    policy_anchor: int = -1  # the library anchor the rollout's policy executed at this state; -1: none

    def expert_at_anchor_times(self) -> tuple[np.ndarray, np.ndarray]:
        """The logged ego's rear-axle poses (20, 3) and validity (20,) at ANCHOR_TIMES_S."""
        idx = np.rint(anchors_lib.ANCHOR_TIMES_S / self.dt).astype(np.int64)
        return self.expert_future[idx], self.expert_valid[idx]


@dataclasses.dataclass(frozen=True)
class Deviation:
    """METHOD.md §5 step 1 Δ from the log at the same time (arrays or scalars): position [m],
    |heading| [rad], |speed| [m/s] differences and route progress ego - expert [m]."""

    position_m: np.ndarray
    heading_rad: np.ndarray
    speed_mps: np.ndarray
    progress_m: np.ndarray


@dataclasses.dataclass(frozen=True)
class RetrievedTarget:
    """METHOD.md §5 step 6: the sample's sparse target Y_t and what was learnt about the state.

    ``anchor_ids`` (P <= top_k,) library ids, best first, with ``scores`` (P,) y > 0;
    ``best_score`` y*; ``best_q`` the teacher's Q (NaN in RoaD mode).
    """

    anchor_ids: np.ndarray
    scores: np.ndarray
    best_score: float
    best_q: float
    recoverability: RecoverabilityClass
    deviation: Deviation
    num_preselected: int
    num_valid: int
    near_gate_relaxed: bool  # no anchor reached near_gate_min: only the margin gate applied

    @property
    def teacher(self) -> int:
        return int(self.anchor_ids[0])


@dataclasses.dataclass(frozen=True)
class Unrecoverable:
    """A mined state with no valid anchor: discarded, and counted by the caller with its reason
    (a fixed key, `UNRECOVERABLE_REASONS`; ``detail`` says more in words)."""

    reason: str
    detail: str
    recoverability: RecoverabilityClass
    deviation: Deviation
    num_preselected: int
    best_score: float | None = None  # y* of a frame the score filter dropped (LOW_BEST_SCORE)


Outcome = Union[RetrievedTarget, Unrecoverable]


# ----------------------------------------------------------------------------- 1. deviation


def state_deviation(ego_state: np.ndarray, expert_pose: np.ndarray, expert_speed_mps: np.ndarray,
                    route: maps_lib.ReferencePath) -> Deviation:
    """METHOD.md §5 step 1: Δ = (position, heading, speed, progress) of rollout ego states
    (..., 7) against the logged ego's rear-axle poses (..., 3) and speeds (...) at the same time."""
    ego_state = np.asarray(ego_state, dtype=np.float64)
    expert_pose = np.asarray(expert_pose, dtype=np.float64)
    si = controller_lib.StateIndex
    d_xy = ego_state[..., :2] - expert_pose[..., :2]
    s, _, _ = route.project(np.stack([ego_state[..., :2], expert_pose[..., :2]], 0))
    return Deviation(np.hypot(d_xy[..., 0], d_xy[..., 1]),
                     np.abs(types.wrap_angle(ego_state[..., si.HEADING] - expert_pose[..., 2])),
                     np.abs(ego_state[..., si.VELOCITY] - np.asarray(expert_speed_mps, dtype=np.float64)),
                     s[0] - s[1])


def deviation_class(dev: Deviation, cfg: RetrievalConfig = RetrievalConfig()) -> np.ndarray:
    """METHOD.md §5 step 1 class (int array of RecoverabilityClass): near if position <= 1.0 m,
    heading <= 15 deg and speed <= 2.0 m/s; recoverable if position <= 5.0 m and heading <= 45 deg;
    else far. Bounds are inclusive; NaN deviations (no log) are far."""
    pos, head, speed = (np.asarray(a, dtype=np.float64) for a in (dev.position_m, dev.heading_rad, dev.speed_mps))
    near = (pos <= cfg.near_position_m) & (head <= np.deg2rad(cfg.near_heading_deg)) & (speed <= cfg.near_speed_mps)
    rec = (pos <= cfg.recoverable_position_m) & (head <= np.deg2rad(cfg.recoverable_heading_deg))
    return np.where(near, RecoverabilityClass.NEAR,
                    np.where(rec, RecoverabilityClass.RECOVERABLE, RecoverabilityClass.FAR)).astype(np.int64)


# ----------------------------------------------------------------------------- 2. preselection


def _route_errors(poses: np.ndarray, route: maps_lib.ReferencePath) -> tuple[np.ndarray, np.ndarray]:
    """Distance [m] to the reference path (lateral, plus the overshoot past either end) and
    absolute heading error [rad] of map-frame poses (..., 3)."""
    s, lateral, path_heading = route.project(poses[..., :2])
    overshoot = np.maximum(0.0, -s) + np.maximum(0.0, s - route.length)
    return np.hypot(lateral, overshoot), np.abs(types.wrap_angle(poses[..., 2] - path_heading))


def preselect_anchors(anchors_map_frame: np.ndarray, route: maps_lib.ReferencePath, road_map: maps_lib.RoadMap,
                      stop_index: int, cfg: RetrievalConfig = RetrievalConfig()) -> np.ndarray:
    """METHOD.md §5 step 2: (C <= max_candidates,) int64 sorted ids of the anchors (K, 20, 3),
    map frame, compatible with the route: at the mid (2 s) and end (4 s) poses (code), reference-
    path distance <= 6.0 m, heading error <= 60 deg, rear axle inside the drivable area. The stop
    anchor is always kept; over the cap, the anchors nearest the path (mean of the two
    distances, ties by id) fill it."""
    key = anchors_map_frame[:, [_MID_POSE, _END_POSE]]  # (K, 2, 3)
    dist, heading_err = _route_errors(key, route)
    outside = road_map.distance_to_drivable(key[..., :2])
    ok = ((dist <= cfg.route_distance_m) & (heading_err <= np.deg2rad(cfg.route_heading_deg))
          & (outside <= cfg.drivable_margin_m)).all(-1)
    ok[stop_index] = False  # added back below, outside the cap's competition
    ids = np.flatnonzero(ok)
    if len(ids) > cfg.max_candidates - 1:
        order = np.argsort(dist[ids].mean(-1), kind="stable")
        ids = ids[order[:cfg.max_candidates - 1]]
    return np.sort(np.r_[ids, stop_index]).astype(np.int64)


# ----------------------------------------------------------------------------- 3. Q


def rule_scores(scene: SceneState, anchors_map_frame: np.ndarray, cfg: RetrievalConfig = RetrievalConfig()
                ) -> scorer_lib.ScoreResult:
    """METHOD.md §5 step 3: Q of map-frame anchors (C, 20, 3) at the scene's state, each driven
    by the tracker from the current dynamic state (``cfg.controller``) against the logged objects,
    progress capped by the logged expert's over the horizon, the logged lights at the same times."""
    ends = [0, SCORE_HORIZON_STEPS]
    context = scorer_lib.ScoreContext.from_state(
        scene.ego_state, scorer_lib.expert_progress(scene.route, scene.expert_future[ends], scene.expert_valid[ends]),
        scene.light_lanes, scene.light_states[:, 1:])
    return targets_lib.score_anchors(scene.ego_state, anchors_map_frame, anchors_lib.ANCHOR_TIMES_S,
                                     scene.agents_future, scene.categories, scene.road_map, scene.route,
                                     cfg.scorer, cfg.controller, context)


# ----------------------------------------------------------------------------- 4. signals


def normalised_rule_score(q: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(C,) METHOD.md §5 step 4 q-bar: Q min-max normalised over the valid anchors (1 for all of
    them when their Q are equal), 0 elsewhere."""
    q = np.asarray(q, dtype=np.float64)
    if not valid.any():
        return np.zeros_like(q)
    lo, hi = q[valid].min(), q[valid].max()
    scaled = (q - lo) / (hi - lo) if hi - lo > 1e-12 else np.ones_like(q)
    return np.where(valid, scaled, 0.0)


def reference_consistency(anchors_map_frame: np.ndarray, route: maps_lib.ReferencePath,
                          cfg: RetrievalConfig = RetrievalConfig()) -> np.ndarray:
    """(C,) METHOD.md §5 step 4 c^ref, alignment with the route's reference path (ours):
    exp(-mean distance / ref_distance_scale_m - mean |heading error| / ref_heading_scale_rad)
    over the anchor's 20 poses."""
    dist, heading_err = _route_errors(anchors_map_frame, route)
    return np.exp(-dist.mean(-1) / cfg.ref_distance_scale_m - heading_err.mean(-1) / cfg.ref_heading_scale_rad)


def _chord_speeds(now_xy: np.ndarray, poses: np.ndarray, step_s: float) -> np.ndarray:
    """(..., H) speeds [m/s] between consecutive positions, starting from now (..., 2)."""
    xy = np.concatenate([np.broadcast_to(now_xy, poses.shape[:-2] + (1, 2)), poses[..., :2]], -2)
    return np.linalg.norm(np.diff(xy, axis=-2), axis=-1) / step_s


def expert_consistency(anchors_map_frame: np.ndarray, ego_state: np.ndarray, expert_poses: np.ndarray,
                       expert_valid: np.ndarray, expert_now: np.ndarray, route: maps_lib.ReferencePath,
                       cfg: RetrievalConfig = RetrievalConfig()) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """METHOD.md §5 step 4 c^E = exp(-a_H d_H - a_P d_P - a_psi d_psi - a_v d_v) (C,) and its terms.

    anchors (C, 20, 3) and the logged future ``expert_poses`` (20, 3) at ANCHOR_TIMES_S, map frame,
    compared on the valid expert times: d_H the symmetric Hausdorff distance of the positions
    (shape) [m]; d_P the symmetric progress mismatch |p_a - p_E| / max(|p_a|, |p_E|, floor), p the
    route progress from now (rollout ego / logged ego ``expert_now`` (3,)) to the last valid time;
    d_psi the mean |heading difference| [rad]; d_v the mean |speed difference| [m/s] (chord speeds
    from now). No valid expert time: c^E = 0.
    """
    anchors = np.asarray(anchors_map_frame, dtype=np.float64)
    num = anchors.shape[0]
    keep = np.flatnonzero(expert_valid)
    if len(keep) == 0:
        zero = np.zeros(num)
        return zero, {"shape_m": zero + np.inf, "progress": zero + np.inf, "heading_rad": zero + np.inf,
                      "speed_mps": zero + np.inf}
    a, e = anchors[:, keep], np.asarray(expert_poses, dtype=np.float64)[keep]
    d_shape = np.empty(num)
    sim_kernels.hausdorff_distances(np.ascontiguousarray(a), np.ascontiguousarray(e), d_shape)  # over (C, V, V)
    last = keep[-1]
    pts = np.concatenate([anchors[:, last, :2], [ego_state[:2], expert_now[:2], expert_poses[last, :2]]])
    s, _, _ = route.project(pts)
    p_a, p_e = s[:num] - s[num], s[num + 2] - s[num + 1]
    d_progress = np.abs(p_a - p_e) / np.maximum(np.maximum(np.abs(p_a), abs(p_e)), cfg.progress_floor_m)
    d_heading = np.abs(types.wrap_angle(a[..., 2] - e[None, :, 2])).mean(-1)
    step_s = anchors_lib.ANCHOR_DT_S
    v_a = _chord_speeds(ego_state[:2], anchors, step_s)[:, keep]
    v_e = _chord_speeds(expert_now[:2], np.asarray(expert_poses, dtype=np.float64), step_s)[keep]
    d_speed = np.abs(v_a - v_e[None]).mean(-1)
    c_e = np.exp(-cfg.alpha_shape * d_shape - cfg.alpha_progress * d_progress
                 - cfg.alpha_heading * d_heading - cfg.alpha_speed * d_speed)
    return c_e, {"shape_m": d_shape, "progress": d_progress, "heading_rad": d_heading, "speed_mps": d_speed}


# ----------------------------------------------------------------------------- 5. scores


def target_scores(q: np.ndarray, c_ref: np.ndarray, c_e: np.ndarray, cls: RecoverabilityClass,
                  cfg: RetrievalConfig = RetrievalConfig()) -> tuple[np.ndarray, bool]:
    """METHOD.md §5 step 5: y_i = w_q q-bar_i + w_ref c^ref_i + w_E c^E_i on the valid anchors
    (Q > 0; 0 elsewhere) with the class's weights; near class: only anchors with c^E within 0.05
    of the best valid c^E and >= 0.75 stay positive. Returns (y (C,), relaxed): where no valid
    anchor reaches 0.75 the gate keeps those within the margin (relaxed = True) rather than
    leaving a near-log state without any target."""
    valid = np.asarray(q) > 0.0
    w_q, w_ref, w_e = cfg.class_weights(cls)
    y = np.where(valid, w_q * normalised_rule_score(q, valid) + w_ref * c_ref + w_e * c_e, 0.0)
    relaxed = False
    if RecoverabilityClass(cls) == RecoverabilityClass.NEAR and valid.any():
        close = valid & (c_e >= c_e[valid].max() - cfg.near_gate_margin)
        gate = close & (c_e >= cfg.near_gate_min)
        relaxed = not gate.any()
        y = np.where(close if relaxed else gate, y, 0.0)
    return y, relaxed


def plan_consistency(anchor_poses_ego: np.ndarray, policy_pose_ego: np.ndarray,
                     cfg: RetrievalConfig = RetrievalConfig()) -> np.ndarray:
    """(C,) c^P = exp(-d / plan_distance_scale_m) (ours), d [m] the mean position distance over
    the 20 poses between each candidate (C, 20, 3) and the policy's own anchor (20, 3), both in
    the ego frame of the state: 1 for the policy's choice, e^-1 one scale away."""
    d = targets_lib.anchor_distances(np.asarray(policy_pose_ego), np.asarray(anchor_poses_ego))
    return np.exp(-d / cfg.plan_distance_scale_m)


def with_plan_consistency(y: np.ndarray, c_p: np.ndarray, cfg: RetrievalConfig = RetrievalConfig()
                          ) -> np.ndarray:
    """(C,) y' = (1 - w_P) y + w_P c^P on the positives (y > 0), 0 elsewhere (ours): of
    corrections within a few hundredths of each other the one nearest the policy's own plan
    becomes the teacher, while a clearly better one (Q, the log) still wins; w_P = 0 gives y."""
    if cfg.plan_weight == 0.0:
        return y
    return np.where(y > 0, (1.0 - cfg.plan_weight) * y + cfg.plan_weight * c_p, 0.0)


def candidate_target_scores(scene: SceneState, library: anchors_lib.AnchorLibrary, ids: np.ndarray,
                            anchors_map_frame: np.ndarray, q: np.ndarray, cls: RecoverabilityClass,
                            cfg: RetrievalConfig = RetrievalConfig()) -> tuple[np.ndarray, bool]:
    """METHOD.md §5 steps 4-5 for the preselected ``ids`` (C,) with their map-frame poses
    (C, 20, 3) and Q (C,): the signals, then y (C,) and whether the near-log gate was relaxed
    (`target_scores`), with the policy's own anchor mixed in where ``plan_weight`` > 0
    (`with_plan_consistency`; a state with no recorded policy anchor keeps y)."""
    c_ref = reference_consistency(anchors_map_frame, scene.route, cfg)
    expert_poses, expert_valid = scene.expert_at_anchor_times()
    c_e, _ = expert_consistency(anchors_map_frame, scene.ego_state, expert_poses, expert_valid,
                                scene.expert_future[0], scene.route, cfg)
    y, relaxed = target_scores(q, c_ref, c_e, cls, cfg)
    if cfg.plan_weight > 0.0 and scene.policy_anchor >= 0:
        c_p = plan_consistency(library.poses[ids], library.poses[scene.policy_anchor], cfg)
        y = with_plan_consistency(y, c_p, cfg)
    return y, relaxed


def keeps_frame(best_score: float, cfg: RetrievalConfig = RetrievalConfig()) -> bool:
    """METHOD.md §5.6 (code): a frame stays only if its best score y* > min_best_score (None: always)."""
    return cfg.min_best_score is None or best_score > cfg.min_best_score


def top_positive(ids: np.ndarray, y: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """METHOD.md §5 step 6: the (<= k) positive anchors' ids and scores, best first (ties by id)."""
    pos = np.flatnonzero(y > 0)
    order = pos[np.lexsort((ids[pos], -y[pos]))][:k]
    return ids[order].astype(np.int64), y[order].astype(np.float32)


# ----------------------------------------------------------------------------- one mined state


def scene_deviation(scene: SceneState) -> Deviation:
    """Δ of the scene's rollout ego against the log at the same time (NaN where the log ends)."""
    if not scene.expert_valid[0]:
        nan = np.float64(np.nan)
        return Deviation(nan, nan, nan, nan)
    return state_deviation(scene.ego_state, scene.expert_future[0], scene.expert_speed_mps[0], scene.route)


def classify_scene(scene: SceneState, cfg: RetrievalConfig = RetrievalConfig()
                   ) -> tuple[Deviation, RecoverabilityClass, Unrecoverable | None]:
    """METHOD.md §5 step 1 at one mined state: its deviation and class, and the `Unrecoverable`
    (CLASS_NOT_RETRIEVED) of a class left out of ``cfg.classes`` (None: the class is retrieved;
    METHOD.md retrieves every class)."""
    dev = scene_deviation(scene)
    cls = RecoverabilityClass(int(deviation_class(dev, cfg)))
    if cls.name.lower() in cfg.classes:
        return dev, cls, None
    return dev, cls, Unrecoverable(CLASS_NOT_RETRIEVED, f"{cls.name.lower()} state: not in classes {cfg.classes}",
                                   cls, dev, 0)


def retrieve_target(scene: SceneState, library: anchors_lib.AnchorLibrary,
                    cfg: RetrievalConfig = RetrievalConfig(), timings: dict[str, float] | None = None) -> Outcome:
    """METHOD.md §5 at one mined state: a `RetrievedTarget`, or `Unrecoverable` with its reason
    when no preselected anchor has Q > 0. Mode "road" gives `road_target` instead.
    ``timings`` (optional) accumulates seconds per stage: preselect, score, signals."""
    if cfg.mode == "road":
        return road_target(scene, library, cfg)
    clock = _Clock(timings)
    # 1. deviation from the log at the same time
    dev, cls, left_out = classify_scene(scene, cfg)
    if left_out is not None:
        return left_out
    # 2. preselection
    anchors_map = anchors_lib.to_map_frame(library.poses, scene.ego_state[:3])  # (K, 20, 3)
    ids = preselect_anchors(anchors_map, scene.route, scene.road_map, library.stop_index, cfg)
    cand = anchors_map[ids]
    clock.lap("preselect")
    # 3. Q; the valid set
    q = rule_scores(scene, cand, cfg).q
    valid = q > 0.0
    clock.lap("score")
    if not valid.any():
        return Unrecoverable(NO_VALID_ANCHOR, f"no anchor with Q > 0 among {len(ids)} preselected", cls, dev,
                             len(ids))
    # 4. signals; 5. scores; 6. the stored target
    y, relaxed = candidate_target_scores(scene, library, ids, cand, q, cls, cfg)
    top_ids, top_y = top_positive(ids, y, cfg.top_k)
    clock.lap("signals")
    if not keeps_frame(float(top_y[0]), cfg):
        return Unrecoverable(LOW_BEST_SCORE, f"best score y* = {top_y[0]:.3f} <= {cfg.min_best_score}", cls, dev,
                             len(ids), float(top_y[0]))
    best_q = float(q[np.searchsorted(ids, top_ids[0])])
    return RetrievedTarget(top_ids, top_y, float(top_y[0]), best_q, cls, dev, len(ids), int(valid.sum()), relaxed)


def road_target(scene: SceneState, library: anchors_lib.AnchorLibrary, cfg: RetrievalConfig = RetrievalConfig()
                ) -> Outcome:
    """METHOD.md §7 RoaD-style target: the logged expert future, re-anchored at the rollout
    state (its motion relative to the logged ego now, placed at the rollout ego), and the
    ``road_num_nearest`` anchors nearest it by mean position distance, y = exp(-d / T); no
    preselection and no Q filter. Without a logged future the frame is unrecoverable."""
    dev, cls, left_out = classify_scene(scene, cfg)
    if left_out is not None:
        return left_out
    expert_poses, expert_valid = scene.expert_at_anchor_times()
    if not (scene.expert_valid[0] and expert_valid.any()):
        return Unrecoverable(NO_EXPERT_FUTURE, "no logged expert future at this step", cls, dev, 0)
    rel = anchors_lib.to_ego_frame(expert_poses, scene.expert_future[0])  # (20, 3) = the re-anchored target
    diff = np.linalg.norm(library.poses[:, expert_valid, :2] - rel[None, expert_valid, :2], axis=-1)
    dist = diff.mean(-1)  # (K,)
    ids = np.argsort(dist, kind="stable")[:min(cfg.road_num_nearest, library.size)].astype(np.int64)
    y = np.exp(-dist[ids] / cfg.road_temperature_m).astype(np.float32)
    return RetrievedTarget(ids, y, float(y[0]), float("nan"), cls, dev, library.size, library.size, False)


class _Clock:
    """Adds the seconds since the last lap to timings[name] (a no-op without timings)."""

    def __init__(self, timings: dict[str, float] | None) -> None:
        self.timings = timings
        self.t = time.perf_counter()

    def lap(self, name: str) -> None:
        if self.timings is not None:
            now = time.perf_counter()
            self.timings[name] = self.timings.get(name, 0.0) + now - self.t
            self.t = now
