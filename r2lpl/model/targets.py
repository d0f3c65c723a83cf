"""Anchor-score targets at expert states (METHOD.md §3) and the anchor scorer Q they rest on.

`score_anchors` is the one place where anchors of one state meet the rule-based score Q
(METRICS.md, last section): the map-frame anchors are driven from the current dynamic state
(tracker + bicycle, as the method's code does) for 4 s at 0.1 s, and the rollouts are scored
against the logged objects at the same times. Retrieval (METHOD.md §5) reuses it.

`expert_targets` builds the sparse pretraining targets of METHOD.md §3 for a batch of expert
states: the anchors nearest the expert's 4 s future, y = Q (strategy "scorer") or a distance
kernel (strategy "distance": exp(-d / T); "gaussian": exp(-d^2 / sigma), GTRS / Hydra-MDP's
imitation target over the vocabulary, ours); a standing-still expert's teacher is the stop anchor.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Literal, Sequence

import numpy as np

from r2lpl.model import anchors as anchors_lib
from r2lpl.sim import controller as controller_lib
from r2lpl.sim import maps as maps_lib
from r2lpl.sim import scorer as scorer_lib
from r2lpl.sim import types

Strategy = Literal["scorer", "distance", "gaussian"]
STRATEGIES = typing.get_args(Strategy)
STAND_STILL_SCORE = 1.0  # y of the stop anchor when the expert stands still (its only positive)
# The strategy our pretraining uses by default (METHOD.md's code uses "scorer"). Measured with a
# K = 1024 library built from synth-train: the 128 anchors nearest an expert future span up to
# ~5 m of lateral offset and ~15 % more speed (a 4096 library is 4x denser), and Q's progress
# term makes the fastest safe one the teacher: at 25 m/s in lane the teacher was a lane change
# at 29 m/s, creeping at 1.2 m/s it covered 12-15 m in 4 s instead of 4.7 m. A cpu planner
# trained on those teachers sped and weaved: 24.3 NR on synth-random; on "distance" targets
# (same samples, same training) 50.4; "scorer" over the 16 nearest, 33.0.
PRETRAIN_STRATEGY = "distance"
# Per planner preset, the strategy its pretraining uses (`pretrain_strategy`). The cpu and paper
# presets take "gaussian" with the soft cross-entropy (model.train.PRESET_OVERRIDES'
# teacher_target): against "distance" with the argmax teacher, the same samples and training
# gave +2.3 / +4.2 NR / R on synth-random and +2.5 / +6.1 on synth-hard (README, "A base that
# reads the scene", row 5). The tiny preset (tests, smoke runs) keeps "distance".
PRESET_STRATEGY: dict[str, str] = {"tiny": PRETRAIN_STRATEGY, "cpu": "gaussian", "paper": "gaussian"}


def pretrain_strategy(preset: str, strategy: str | None = None) -> str:
    """The pretraining target strategy: ``strategy`` where given, else the preset's (PRESET_STRATEGY)."""
    if strategy is not None:
        return strategy
    if preset not in PRESET_STRATEGY:
        raise ValueError(f"unknown preset {preset!r}: choose one of {', '.join(PRESET_STRATEGY)}")
    return PRESET_STRATEGY[preset]


@dataclasses.dataclass(frozen=True)
class TargetConfig:
    """How expert-state targets are made (METHOD.md §3, code defaults)."""

    strategy: str = "scorer"  # "scorer": y = Q of the nearest anchors | "distance": y from distance
    num_nearest: int = 128  # anchors nearest the expert future that get a target
    num_candidates: int = 256  # candidate subset size in training (supervised + sampled negatives)
    stand_still_distance_m: float = 1.0  # the expert moving less than this ...
    stand_still_horizon_s: float = 2.0  # ... within this time stands still: teacher = stop anchor
    distance_temperature_m: float = 1.0  # "distance": y = exp(-d / T), d the mean position error [m]
    # "gaussian" (ours, GTRS / Hydra-MDP's soft imitation target): y = exp(-d^2 / sigma): 0.93 at the
    # nearest anchor's median 0.19 m, 0.52 at its 90th percentile 0.57 m, 0.14 at 1 m
    gaussian_sigma_m2: float = 0.5
    controller: str = "lqr"  # how anchors are driven before scoring: "lqr" (code) | "none" (as-is)
    scorer: scorer_lib.ScorerConfig = scorer_lib.ScorerConfig()

    def __post_init__(self) -> None:
        if self.strategy not in STRATEGIES:
            raise ValueError(f"target strategy {self.strategy!r}: choose one of {STRATEGIES}")
        if self.num_nearest < 1 or self.num_candidates < 1:
            raise ValueError(f"num_nearest ({self.num_nearest}) and num_candidates "
                             f"({self.num_candidates}) must be at least 1")
        if self.distance_temperature_m <= 0 or self.gaussian_sigma_m2 <= 0:
            raise ValueError(f"distance_temperature_m ({self.distance_temperature_m}) and gaussian_sigma_m2 "
                             f"({self.gaussian_sigma_m2}) must be > 0")


# --------------------------------------------------------------------------- Q of anchors

def _score_steps(cfg: scorer_lib.ScorerConfig) -> int:
    return int(round(cfg.horizon_s / cfg.dt))


def _objects_at_steps(agents_future: types.Trajectory, num_steps: int) -> types.Trajectory:
    """Objects (N, num_steps) at dt, 2 dt, ... from logged futures (N, F) whose index 0 is now;
    steps past the end of the log are invalid (near the end of a scenario F < num_steps + 1)."""
    have = agents_future.shape[-1] - 1

    def take(a: np.ndarray) -> np.ndarray:
        a = np.asarray(a)[..., 1:num_steps + 1]
        if have >= num_steps:
            return a
        return np.concatenate([a, np.zeros(a.shape[:-1] + (num_steps - a.shape[-1],), a.dtype)], -1)
    return agents_future.map(take)


def score_anchors(ego_state: np.ndarray, anchors_map_frame: np.ndarray, anchor_times_s: np.ndarray,
                  agents_future: types.Trajectory, categories: np.ndarray, road_map: maps_lib.RoadMap,
                  route: maps_lib.ReferencePath, scorer_cfg: scorer_lib.ScorerConfig = scorer_lib.ScorerConfig(),
                  controller: str = "lqr", context: scorer_lib.ScoreContext | None = None
                  ) -> scorer_lib.ScoreResult:
    """Q (METRICS.md "The rule-based trajectory score Q") of C anchors of one state.

    ego_state (7,) rear-axle dynamic state (controller.StateIndex); anchors_map_frame (C, 20, 3)
    map-frame rear-axle poses at anchor_times_s (20,) [s]; agents_future (N, F >= 41) the logged
    objects from now (index 0) at 0.1 s; categories (N,). The anchors are driven for
    horizon_s at dt (``controller`` "lqr": tracker + bicycle from the current state; "none":
    as-is), then scored with the objects at the same times (NR). ``context``: the expert's
    progress and the lights (`scorer.ScoreContext`); None: the state alone, no expert future.
    """
    steps = _score_steps(scorer_cfg)
    roll = scorer_lib.rollout_candidates(ego_state, anchors_map_frame, anchor_times_s, steps,
                                         scorer_cfg.dt, controller)
    objects = _objects_at_steps(agents_future, steps)
    context = scorer_lib.ScoreContext.from_state(ego_state) if context is None else context
    return scorer_lib.score_candidates(roll.poses, roll.speed, objects, categories, road_map, route,
                                       scorer_cfg, ego_accel=roll.accel, context=context)


def rollout_many(ego_states: np.ndarray, anchors_map_frame: np.ndarray, anchor_times_s: np.ndarray,
                 num_steps: int, dt: float, controller: str = "lqr") -> scorer_lib.CandidateRollout:
    """`scorer.rollout_candidates` for S states at once: ego_states (S, 7), anchors (S, C, H, 3)
    -> rollout fields (S, C, T, ...). The tracker acts row by row, so one (S*C)-row call per
    step (`scorer.track_plans`, the loop rollout_candidates runs) gives S separate calls' rows
    at a fraction of the Python overhead: bit for bit for S = 1, within 1e-12 otherwise (numpy's
    vectorised loops may round differently for other array lengths on some CPUs; tested)."""
    ego_states = np.asarray(ego_states, dtype=np.float64)
    anchors = np.asarray(anchors_map_frame, dtype=np.float64)
    s, c = anchors.shape[:2]
    if controller != "lqr":  # "none" is cheap already: per state
        rolls = [scorer_lib.rollout_candidates(ego_states[i], anchors[i], anchor_times_s, num_steps, dt,
                                               controller) for i in range(s)]
        return scorer_lib.CandidateRollout(*(np.stack([getattr(r, f) for r in rolls])
                                             for f in ("poses", "speed", "accel")))
    state = np.repeat(ego_states, c, axis=0)  # (S*C, 7), row s*C + c
    flat = anchors.reshape(s * c, *anchors.shape[2:])
    times = np.asarray(anchor_times_s, dtype=np.float64)
    out = scorer_lib.track_plans(state, flat, times, num_steps, dt)
    out = out.reshape(s, c, num_steps, controller_lib.NUM_STATES)
    si = controller_lib.StateIndex
    return scorer_lib.CandidateRollout(out[..., si.X:si.HEADING + 1], out[..., si.VELOCITY],
                                       out[..., si.ACCELERATION])


# --------------------------------------------------------------------------- nearest anchors

def anchor_distances(expert_future_ego_frame: np.ndarray, anchor_poses: np.ndarray) -> np.ndarray:
    """(..., K) mean position distance [m] over the 20 poses between expert futures (..., 20, 3)
    and every anchor (K, 20, 3), both ego frame (headings ignored: positions carry them)."""
    e = np.asarray(expert_future_ego_frame, dtype=np.float64)[..., None, :, :2]  # (..., 1, 20, 2)
    a = np.asarray(anchor_poses, dtype=np.float64)[..., :2]  # (K, 20, 2)
    return np.sqrt(((e - a) ** 2).sum(-1)).mean(-1)


def nearest_anchors(expert_future_ego_frame: np.ndarray, library: anchors_lib.AnchorLibrary, n: int
                    ) -> np.ndarray:
    """(min(n, K),) int64 ids of the anchors nearest the expert future (20, 3), nearest first
    (ties by id, so the order is deterministic)."""
    d = anchor_distances(expert_future_ego_frame, library.poses)
    return np.argsort(d, kind="stable")[:min(n, len(d))].astype(np.int64)


def stands_still(expert_future_ego_frame: np.ndarray, cfg: TargetConfig) -> np.ndarray:
    """(...,) bool: the expert future (..., 20, 3) is < stand_still_distance_m from now at
    stand_still_horizon_s (METHOD.md §3 stand-still rule: < 1 m in 2 s)."""
    i = int(round(cfg.stand_still_horizon_s / anchors_lib.ANCHOR_DT_S)) - 1  # pose at that time
    xy = np.asarray(expert_future_ego_frame)[..., i, :2]
    return np.hypot(xy[..., 0], xy[..., 1]) < cfg.stand_still_distance_m


# --------------------------------------------------------------------------- expert targets

def distance_kernel(distance_m: np.ndarray, cfg: TargetConfig) -> np.ndarray:
    """y of an anchor at mean position distance d [m] from the expert future: exp(-d / T)
    ("distance") or exp(-d^2 / sigma) ("gaussian"; GTRS / Hydra-MDP's soft target before its
    softmax normalisation, which the soft loss applies: t = y / sum y over the positives)."""
    d = np.asarray(distance_m, dtype=np.float64)
    if cfg.strategy == "gaussian":
        return np.exp(-d**2 / cfg.gaussian_sigma_m2)
    return np.exp(-d / cfg.distance_temperature_m)


def expert_targets(ego_states: np.ndarray, expert_futures_ego_frame: np.ndarray,
                   agents_futures: types.Trajectory, categories: np.ndarray,
                   road_maps: Sequence[maps_lib.RoadMap], routes: Sequence[maps_lib.ReferencePath],
                   library: anchors_lib.AnchorLibrary, cfg: TargetConfig = TargetConfig()
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Sparse expert-state targets Y(s) of METHOD.md §3 for S states.

    ego_states (S, 7); expert_futures_ego_frame (S, 20, 3) the expert's rear-axle future at
    ANCHOR_TIMES_S in the ego frame of ego_states[:, :3]; agents_futures (S, N, F >= 41) logged
    objects from now; categories (S, N); one RoadMap and route per state.

    Returns ids (S, T) int64 and scores (S, T) float32, -1 / 0 padded, T = min(num_nearest, K):
    the num_nearest anchors nearest the expert future with y = Q ("scorer"),
    y = exp(-d / T_d) ("distance") or y = exp(-d^2 / sigma) ("gaussian"). An expert standing still (< 1 m in 2 s) gets the stop anchor
    as its only positive (y = 1), so the teacher argmax y is the stop anchor. A state whose
    anchors all score Q = 0 keeps them as zeros: it has no positive and carries no loss.
    """
    fut = np.asarray(expert_futures_ego_frame, dtype=np.float64)
    num = len(fut)
    width = min(cfg.num_nearest, library.size)
    ids = np.full((num, width), -1, np.int64)
    scores = np.zeros((num, width), np.float32)
    if num == 0:
        return ids, scores
    dist = anchor_distances(fut, library.poses)  # (S, K)
    near = np.argsort(dist, axis=1, kind="stable")[:, :width]  # (S, T) nearest first
    still = stands_still(fut, cfg)
    moving = np.flatnonzero(~still)
    ids[moving] = near[moving]
    if cfg.strategy in ("distance", "gaussian"):
        d = np.take_along_axis(dist, near, 1)[moving]
        scores[moving] = distance_kernel(d, cfg)
    elif len(moving):
        ego_states = np.asarray(ego_states, dtype=np.float64)
        poses = library.poses[near[moving]]  # (S', T, 20, 3) ego frame
        map_frame = anchors_lib.to_map_frame(poses, ego_states[moving, :3])
        steps = _score_steps(cfg.scorer)
        roll = rollout_many(ego_states[moving], map_frame, library.times_s, steps, cfg.scorer.dt,
                            cfg.controller)
        expert_end = anchors_lib.to_map_frame(fut[moving, -1:], ego_states[moving, :3])[:, 0]  # (S', 3) at 4 s
        for j, b in enumerate(moving):
            objects = _objects_at_steps(agents_futures.map(lambda a: np.asarray(a)[b]), steps)
            p_e = scorer_lib.expert_progress(routes[b], np.stack([ego_states[b, :3], expert_end[j]]),
                                             np.ones(2, bool))
            res = scorer_lib.score_candidates(roll.poses[j], roll.speed[j], objects, np.asarray(categories)[b],
                                              road_maps[b], routes[b], cfg.scorer, ego_accel=roll.accel[j],
                                              context=scorer_lib.ScoreContext.from_state(ego_states[b], p_e))
            scores[b] = res.q
    if still.any():
        ids[still, 0] = library.stop_index
        scores[still, 0] = STAND_STILL_SCORE
    return ids, scores
