"""Shared fixtures of the R² stage tests: a tiny checkpoint, small scenes, scripted policies."""

from __future__ import annotations

import numpy as np

import scenes
import test_planner as tp
from r2lpl.model import anchors, checkpoint, policy
from r2lpl.sim import maps, planners, types


def tiny_checkpoint(path, seed: int = 2):
    """A tiny-preset planner over anchors k-means'd from synthetic futures, saved at ``path``."""
    lib = tp.tiny_library()
    model = tp.tiny_model(seed=seed, lib=lib)
    checkpoint.save_checkpoint(path, model, lib, {"made_by": "tests"})
    return path, model, lib


def blocked_scenario(sid: str, gap_m: float = 25.0, speed_mps: float = 10.0, num_steps: int = 80
                     ) -> types.Scenario:
    """The ego at ``speed_mps`` on lane0 with a stopped car ``gap_m`` (centre to centre) ahead of
    the ego's position at the current step; the expert (the log) changes to lane1 on the left
    over 3 s, so it never hits it."""
    x_now = 20.0 + speed_mps * 20 * 0.1  # straight_scenario: x = 20 + v t, current step 20
    sc = scenes.straight_scenario(sid, speed_mps=speed_mps, num_steps=num_steps,
                                  others=[dict(x=x_now + gap_m, y=0.0, speed=0.0)])
    tr = sc.tracks
    t = np.arange(num_steps) * sc.dt
    u = np.clip((t - sc.current_step * sc.dt) / 3.0, 0.0, 1.0)
    tr.y[0] = 3.5 * (3 * u**2 - 2 * u**3)
    tr.vy[0] = np.gradient(tr.y[0], sc.dt)
    tr.heading[0] = np.arctan2(tr.vy[0], tr.vx[0])
    return sc


def blocked_set(n: int = 2, num_steps: int = 80) -> types.ScenarioSet:
    return types.ScenarioSet([blocked_scenario(f"b{i}", gap_m=25.0 + 5 * i, num_steps=num_steps) for i in range(n)],
                             {"straight": scenes.straight_map()})


def road_maps(sset: types.ScenarioSet) -> dict:
    return {k: maps.RoadMap(v) for k, v in sset.maps.items()}


class ScriptedPolicy:
    """An AnchorPolicy stand-in that always plays one anchor (e.g. "keep going")."""

    privileged = False

    def __init__(self, library: anchors.AnchorLibrary, anchor: int):
        self.library, self.anchor, self.name = library, int(anchor), f"scripted:{anchor}"
        self.last_output = None

    def reset(self, batch_info=None) -> None:
        self.last_output = None

    def plan(self, obs: planners.Observation) -> planners.PlannedTrajectory:
        b = len(obs.ego_state)
        k = self.library.size
        logits = np.full((b, k), -5.0, np.float32)
        logits[:, self.anchor] = 5.0
        order = np.argsort(-logits, axis=1, kind="stable")[:, :min(32, k)]
        self.last_output = policy.PolicyOutput(np.full(b, self.anchor, np.int64), np.full(b, 0.9, np.float32),
                                               order, np.take_along_axis(logits, order, 1))
        chosen = self.library.poses[np.full(b, self.anchor)]
        poses = anchors.to_map_frame(chosen[:, None], np.asarray(obs.ego_state)[:, :3])[:, 0]
        return planners.PlannedTrajectory(poses, anchors.ANCHOR_TIMES_S.copy())
