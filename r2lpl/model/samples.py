"""Training samples at expert states: closed-loop features + sparse anchor-score targets.

`expert_samples` drives every scenario with the logged expert (``log-replay``, perfect
controller: the ego sits exactly on its log) through a recording planner that, every
``stride_steps`` steps, calls `features.build_features` on the very Observation the runner
hands it — so pretraining sees exactly the features of closed-loop inference — and builds
the targets of METHOD.md §3 (`targets.expert_targets`) from the privileged logged futures.

A `SampleSet` is a batch of such samples (axis S) stored as one .npz without pickle.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
from typing import Any, Callable, Sequence

import numpy as np

from r2lpl import parallel
from r2lpl.model import anchors as anchors_lib
from r2lpl.model import features as features_lib
from r2lpl.model import io as io_lib
from r2lpl.model import perturb as perturb_lib
from r2lpl.model import targets as targets_lib
from r2lpl.sim import controller as controller_lib
from r2lpl.sim import evaluation, planners, runner, types

StateIndex = controller_lib.StateIndex

DEFAULT_BATCH_SIZE = 64  # scenarios simulated in lockstep (as evaluation.evaluate_set)
_FEATURE_PREFIX = "features."
# field -> (dtype kind, trailing shape or None for "any") checked on load
_ARRAY_FIELDS = {
    "target_ids": ("i", None), "target_scores": ("f", None), "scenario_id": ("U", ()),
    "scenario_type": ("U", ()), "step": ("i", ()), "ego_state": ("f", (7,)),
    "expert_future": ("f", (anchors_lib.ANCHOR_STEPS, 3)),
}


@dataclasses.dataclass(frozen=True)
class SampleSet:
    """S training samples, every array batch first.

    features: SceneFeatures (numpy) at each state; target_ids (S, T) int64 anchor ids, -1
    padded, with target_scores (S, T) float32 y >= 0 (0 where padded); scenario_id,
    scenario_type (S,) str; step (S,) int64 the scenario's own log step; ego_state (S, 7)
    rear-axle dynamic state (controller.StateIndex); expert_future (S, 20, 3) float32 the
    expert's rear-axle future at ANCHOR_TIMES_S in the ego frame; library_id: the anchor
    library the ids index.
    """

    features: features_lib.SceneFeatures
    target_ids: np.ndarray
    target_scores: np.ndarray
    scenario_id: np.ndarray
    scenario_type: np.ndarray
    step: np.ndarray
    ego_state: np.ndarray
    expert_future: np.ndarray
    library_id: str = ""

    @property
    def size(self) -> int:
        return int(len(self.step))

    def __len__(self) -> int:
        return self.size

    @property
    def has_positive(self) -> np.ndarray:
        """(S,) samples with at least one y > 0 (the others carry no loss)."""
        return ((self.target_ids >= 0) & (self.target_scores > 0)).any(1)

    @property
    def teacher(self) -> np.ndarray:
        """(S,) int64 anchor id of the largest y (first on ties, as the loss picks), -1 without a positive."""
        y = np.where(self.target_ids >= 0, self.target_scores, -1.0)
        best = np.argmax(y, axis=1)
        ids = np.take_along_axis(self.target_ids, best[:, None], 1)[:, 0]
        return np.where(self.has_positive, ids, -1).astype(np.int64)

    def take(self, idx) -> "SampleSet":
        """Rows idx (int array, slice or bool mask)."""
        return SampleSet(self.features.take(idx), *(getattr(self, k)[idx] for k in _ARRAY_FIELDS),
                         library_id=self.library_id)

    @staticmethod
    def concat(parts: Sequence["SampleSet"]) -> "SampleSet":
        """Concatenate along S; target widths are padded (-1 / 0) to the widest part."""
        if not parts:
            raise ValueError("SampleSet.concat needs at least one part")
        ids = {p.library_id for p in parts}
        if len(ids) > 1:
            raise ValueError(f"sample sets built with different anchor libraries {sorted(ids)}")
        width = max(p.target_ids.shape[1] for p in parts)

        def pad(a: np.ndarray, value) -> np.ndarray:
            return np.pad(a, ((0, 0), (0, width - a.shape[1])), constant_values=value)
        return SampleSet(
            features_lib.SceneFeatures.concat([p.features for p in parts]),
            np.concatenate([pad(p.target_ids, -1) for p in parts]),
            np.concatenate([pad(p.target_scores, 0.0) for p in parts]),
            *(np.concatenate([getattr(p, k) for p in parts]) for k in list(_ARRAY_FIELDS)[2:]),
            library_id=parts[0].library_id)

    def save(self, path: str | os.PathLike) -> pathlib.Path:
        """Write as one .npz (no pickle), atomically and byte-deterministically."""
        arrays = {_FEATURE_PREFIX + k: v for k, v in self.features.to_numpy_dict().items()}
        arrays.update({k: np.asarray(getattr(self, k)) for k in _ARRAY_FIELDS})
        arrays["library_id"] = np.str_(self.library_id)
        return io_lib.save_npz(path, arrays)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "SampleSet":
        """Read a file written by `save`; a bad file is one ValueError naming file and field."""
        where = f"sample set {path}"
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except Exception as e:  # missing, truncated, not a zip, pickled objects ...
            raise ValueError(f"{where}: not a readable .npz ({type(e).__name__}: {e}); "
                             "regenerate it") from None
        missing = [k for k in ("library_id", *_ARRAY_FIELDS) if k not in data]
        if missing:
            raise ValueError(f"{where}: missing field {missing[0]!r}; regenerate it")
        try:
            feats = features_lib.SceneFeatures.from_numpy_dict(data, _FEATURE_PREFIX)
        except ValueError as e:
            raise ValueError(f"{where}: {e}; regenerate it") from None
        num = len(data["step"])
        for name, (kind, tail) in _ARRAY_FIELDS.items():
            a = data[name]
            if a.dtype.kind != kind and not (kind == "i" and a.dtype.kind == "u"):
                raise ValueError(f"{where}: field {name!r} has dtype {a.dtype}, expected kind {kind!r}; "
                                 "regenerate it")
            if a.ndim < 1 or len(a) != num or (tail is not None and a.shape[1:] != tail):
                raise ValueError(f"{where}: field {name!r} has shape {a.shape}, expected ({num}, ...) "
                                 f"{'' if tail is None else tail}; regenerate it")
        if data["target_ids"].shape != data["target_scores"].shape or data["target_ids"].ndim != 2:
            raise ValueError(f"{where}: field 'target_scores' has shape {data['target_scores'].shape}, "
                             f"expected {data['target_ids'].shape} like target_ids; regenerate it")
        for name in feats.field_names():
            if len(getattr(feats, name)) != num:
                raise ValueError(f"{where}: field {_FEATURE_PREFIX + name!r} has "
                                 f"{len(getattr(feats, name))} rows, expected {num}; regenerate it")
        return cls(feats, data["target_ids"].astype(np.int64), data["target_scores"].astype(np.float32),
                   data["scenario_id"], data["scenario_type"], data["step"].astype(np.int64),
                   data["ego_state"].astype(np.float64), data["expert_future"].astype(np.float32),
                   library_id=str(data["library_id"]))


# --------------------------------------------------------------------------- recording

def _anchor_columns(plan_times_s: np.ndarray) -> np.ndarray:
    """Columns of a plan (times plan_times_s) at ANCHOR_TIMES_S (the plan samples them exactly)."""
    t = np.round(np.asarray(plan_times_s, dtype=np.float64), 6)
    want = np.round(anchors_lib.ANCHOR_TIMES_S, 6)
    idx = np.searchsorted(t, want)
    assert np.all(idx < len(t)) and np.array_equal(t[np.minimum(idx, len(t) - 1)], want), \
        "the expert plan must sample every anchor time"
    return idx


class ExpertRecorder:
    """The ``log-replay`` expert (privileged) that also records a training sample per active
    scene every ``stride_steps`` simulated steps (from the first one)."""

    name = "log-replay"
    privileged = True

    def __init__(self, library: anchors_lib.AnchorLibrary, feature_cfg: features_lib.FeatureConfig,
                 target_cfg: targets_lib.TargetConfig, stride_steps: int = 5,
                 perturb_cfg: perturb_lib.PerturbConfig = perturb_lib.PerturbConfig()):
        if stride_steps < 1:
            raise ValueError(f"stride_steps must be at least 1, got {stride_steps}")
        self.expert = planners.LogReplayPlanner()
        self.library, self.feature_cfg, self.target_cfg = library, feature_cfg, target_cfg
        self.perturb_cfg = perturb_cfg
        self.stride_steps = int(stride_steps)
        self.parts: list[SampleSet] = []
        self._batch: Any = None

    def reset(self, batch_info: Any = None) -> None:
        self.expert.reset(batch_info)
        self._batch = batch_info
        self.parts = []

    def plan(self, obs: planners.Observation) -> planners.PlannedTrajectory:
        plan = self.expert.plan(obs)
        if (obs.step - self._batch.start) % self.stride_steps == 0 and obs.active.any():
            rows = np.flatnonzero(obs.active)
            # The expert's future is its plan: the log (obs.expert_future), carried on at the last
            # logged velocity where the log ends within 4 s (as log replay drives it).
            future_map = plan.poses[rows][:, _anchor_columns(plan.times_s)]
            self.parts.append(self._record(obs, rows, np.asarray(obs.ego_state, np.float64)[rows], future_map))
            if self.perturb_cfg.fraction > 0:
                moved = self._perturbed(obs, rows, future_map)
                if moved is not None:
                    self.parts.append(moved)
        return plan

    def _record(self, obs: planners.Observation, rows: np.ndarray, ego_state: np.ndarray,
                future_map: np.ndarray, rejoin_s: float = 0.0) -> SampleSet:
        """Samples of scenes ``rows`` at their ego states (len(rows), 7), ``obs`` being the
        observation at those states; the target is the logged future (map frame) in their ego
        frame, rejoined from the state over rejoin_s (`perturb.rejoining_future`; 0: as is)."""
        feats = features_lib.build_features(obs, self.feature_cfg).take(rows)
        future = anchors_lib.to_ego_frame(future_map, ego_state[:, :3])
        future = perturb_lib.rejoining_future(future, ego_state[:, StateIndex.VELOCITY], rejoin_s)
        agents = obs.objects_future.map(lambda a: a[rows])
        ids, scores = targets_lib.expert_targets(
            ego_state, future, agents, np.asarray(obs.categories)[rows], [obs.maps[b] for b in rows],
            [obs.routes[b] for b in rows], self.library, self.target_cfg)
        scen = [self._batch.scenarios[b] for b in rows]
        return SampleSet(feats, ids, scores, np.array([s.scenario_id for s in scen], dtype=str),
                         np.array([s.scenario_type for s in scen], dtype=str),
                         (obs.step - self._batch.offset[rows]).astype(np.int64), ego_state,
                         future.astype(np.float32), library_id=self.library.id)

    def _perturbed(self, obs: planners.Observation, rows: np.ndarray, future_map: np.ndarray
                   ) -> SampleSet | None:
        """Perturbed copies (`perturb`) of the chosen states among ``rows``: the ego moved, the
        scene re-centred on it, the target rejoining the log; a move into another box is dropped."""
        cfg = self.perturb_cfg
        steps = obs.step - self._batch.offset[rows]
        ids = [self._batch.scenarios[b].scenario_id for b in rows]
        chosen, offsets = perturb_lib.draw_offsets(ids, steps, cfg)
        new = perturb_lib.perturb_states(np.asarray(obs.ego_state, np.float64)[rows], offsets)
        chosen &= ~perturb_lib.collides_now(new, obs.agents.map(lambda a: np.asarray(a)[rows, :, -1]))
        if not chosen.any():
            return None
        keep = rows[chosen]
        moved_obs = perturb_lib.perturbed_observation(obs, keep, new[chosen])
        return self._record(moved_obs, keep, new[chosen], future_map[chosen], cfg.rejoin_s)


def _chunk_samples(scenarios: list[types.Scenario], maps: dict[str, types.MapData],
                   library: anchors_lib.AnchorLibrary, feature_cfg: features_lib.FeatureConfig,
                   target_cfg: targets_lib.TargetConfig, stride_steps: int,
                   perturb_cfg: perturb_lib.PerturbConfig = perturb_lib.PerturbConfig()) -> SampleSet | None:
    """Samples of one batch of scenarios sharing one map (in a worker process or not)."""
    road_maps = evaluation.road_maps_for(types.ScenarioSet(scenarios, maps))
    recorder = ExpertRecorder(library, feature_cfg, target_cfg, stride_steps, perturb_cfg)
    runner.simulate(runner.make_batch(scenarios, road_maps), recorder, runner.SimConfig(controller="perfect"))
    return SampleSet.concat(recorder.parts) if recorder.parts else None


def expert_samples(scenario_set: types.ScenarioSet, library: anchors_lib.AnchorLibrary,
                   feature_cfg: features_lib.FeatureConfig, target_cfg: targets_lib.TargetConfig,
                   stride_steps: int = 5, workers: int = 1, batch_size: int = DEFAULT_BATCH_SIZE,
                   on_batch: Callable[[int], None] | None = None,
                   perturb_cfg: perturb_lib.PerturbConfig = perturb_lib.PerturbConfig()) -> SampleSet:
    """Expert-state samples of every scenario, every stride_steps steps of the closed loop.

    Scenarios are simulated in batches per map (as `evaluation.evaluate_set`), optionally in
    ``workers`` forked processes; the result is ordered by (scenario in the set, step) whatever
    the workers, so it is the same for any ``workers``. on_batch(n) after each batch of n scenarios.
    With perturb_cfg.fraction > 0 a perturbed copy of the chosen states follows each state.
    """
    chunks = runner.batches_by_map(scenario_set.scenarios, batch_size)
    args = [(c, {c[0].map_id: scenario_set.maps[c[0].map_id]}, library, feature_cfg, target_cfg, stride_steps,
             perturb_cfg) for c in chunks]
    done = (lambda i: on_batch(len(chunks[i]))) if on_batch else None
    parts: list[SampleSet | None] = parallel.map_ordered(_chunk_samples, args, workers, on_done=done)
    kept = [p for p in parts if p is not None]
    if not kept:
        raise ValueError("no expert samples: the scenario set has no simulated steps")
    out = SampleSet.concat(kept)
    order = {s.scenario_id: i for i, s in enumerate(scenario_set.scenarios)}
    rank = np.array([order[str(x)] for x in out.scenario_id], np.int64)
    return out.take(np.lexsort((out.step, rank)))
