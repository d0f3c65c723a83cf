"""The trained planner as a sim planner: ``checkpoint:PATH`` (METHOD.md §2, execution).

Each step: features of the observation → model forward → argmax anchor → map frame. No
post-processing: the executed plan is exactly the chosen anchor.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import numpy as np
import torch

from r2lpl.model import anchors as anchors_lib
from r2lpl.model import checkpoint as checkpoint_lib
from r2lpl.model import features as features_lib
from r2lpl.model import planner as planner_lib
from r2lpl.sim import planners as planners_lib
from r2lpl.sim import registry

TOP_N = 32  # anchors kept per step in PolicyOutput (for rollout recording)
PREFIX = "checkpoint"
# Loaded checkpoints by (real path, mtime, size): evaluation builds a planner per batch.
_LOADED: dict[tuple, tuple[planner_lib.AnchorPlanner, anchors_lib.AnchorLibrary, dict]] = {}


@dataclasses.dataclass(frozen=True)
class PolicyOutput:
    """The last step's decision: anchor_index (B,) int64, probability (B,) float32 (softmax over
    all K), top_index (B, N) int64 and top_logits (B, N) float32, best first (N = min(32, K))."""

    anchor_index: np.ndarray
    probability: np.ndarray
    top_index: np.ndarray
    top_logits: np.ndarray


def _load(path: str):
    st = os.stat(path) if os.path.isfile(path) else None
    key = (os.path.realpath(path), st.st_mtime_ns, st.st_size) if st else None
    if key is None or key not in _LOADED:
        loaded = checkpoint_lib.load_checkpoint(path)  # raises the one-line error for a bad path
        if key is not None:
            _LOADED.clear()  # one checkpoint at a time is what evaluation needs
            _LOADED[key] = loaded
        return loaded
    return _LOADED[key]


class AnchorPolicy:
    """sim.planners.Planner over an AnchorPlanner; build from a checkpoint path or from_model."""

    privileged = False

    def __init__(self, path: str):
        model, library, meta = _load(path)
        self._setup(model, library, f"{PREFIX}:{path}", meta)

    @classmethod
    def from_model(cls, model: planner_lib.AnchorPlanner, library: anchors_lib.AnchorLibrary,
                   name: str = f"{PREFIX}:<in-memory>") -> "AnchorPolicy":
        """A policy over a model in memory (e.g. during training); the model is not copied."""
        self = cls.__new__(cls)
        self._setup(model, library, name, {})
        return self

    def _setup(self, model, library, name: str, meta: dict) -> None:
        if not torch.equal(model.anchor_poses.detach().cpu(), torch.from_numpy(library.poses)):
            raise ValueError(f"planner {name}: the model's anchors are not library {library.id}'s")
        # one intra-op thread: per-step forwards are small, and on a shared 2-core machine two
        # threads ran closed-loop evaluation 27x slower (worker processes share the cores too)
        torch.set_num_threads(1)
        self.name = name
        self.model = model
        self.library = library
        self.meta = meta
        self.last_output: PolicyOutput | None = None

    def reset(self, batch_info: Any = None) -> None:
        self.last_output = None

    def plan(self, obs: planners_lib.Observation) -> planners_lib.PlannedTrajectory:
        # 1. observe: ego-frame features of the whole batch
        feats = features_lib.build_features(obs, self.model.cfg.features)
        device = next(self.model.parameters()).device
        # 2. score every anchor
        was_training = self.model.training
        self.model.eval()
        with torch.inference_mode():  # the planner's inference path (AnchorPlanner.forward)
            logits = self.model(feats.to_torch(device)).float()  # (B, K)
        if was_training:
            self.model.train()
        # 3. select: the argmax anchor, no post-processing
        n = min(TOP_N, logits.shape[1])
        top_logits, top_index = logits.topk(n, dim=1)  # (B, n), best first
        index = logits.argmax(1)  # (B,)
        prob = logits.softmax(1).gather(1, index[:, None])[:, 0]
        self.last_output = PolicyOutput(index.cpu().numpy().astype(np.int64),
                                        prob.cpu().numpy().astype(np.float32),
                                        top_index.cpu().numpy().astype(np.int64),
                                        top_logits.cpu().numpy().astype(np.float32))
        # 4. the chosen anchor in the map frame
        chosen = self.library.poses[self.last_output.anchor_index]  # (B, 20, 3) ego frame
        ego_pose = np.asarray(obs.ego_state)[:, :3]
        poses = anchors_lib.to_map_frame(chosen[:, None], ego_pose)[:, 0]  # (B, 20, 3) map frame
        return planners_lib.PlannedTrajectory(poses, anchors_lib.ANCHOR_TIMES_S.copy())


def register() -> None:
    """Make ``checkpoint:PATH`` a planner name (sim.registry.make_planner)."""
    registry.PLANNER_PREFIXES[PREFIX] = AnchorPolicy
