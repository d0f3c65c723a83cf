"""AnchorPolicy: the checkpoint:PATH sim planner in closed loop."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from r2lpl.model import anchors, checkpoint, features, policy
from r2lpl.sim import maps, runner
from r2lpl.sim import registry

import scenes
import test_planner as tp


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    lib = tp.tiny_library()
    model = tp.tiny_model(seed=2, lib=lib)
    path = tmp_path_factory.mktemp("policy") / "tiny.pt"
    checkpoint.save_checkpoint(path, model, lib, {})
    policy.register()  # checkpoint:PATH, as the CLI and the evaluate task do
    return path, model, lib


def test_closed_loop_plan_is_the_argmax_anchor_in_the_map_frame(ckpt) -> None:
    path, model, lib = ckpt
    pol = registry.make_planner(f"checkpoint:{path}")
    assert isinstance(pol, policy.AnchorPolicy) and pol.name == f"checkpoint:{path}"
    assert not pol.privileged
    seen = []

    class Spy:  # records what the policy saw and decided at every step
        name, privileged = pol.name, False

        def reset(self, batch_info=None):
            pol.reset(batch_info)

        def plan(self, obs):
            plan = pol.plan(obs)
            seen.append((obs, plan, pol.last_output))
            return plan

    sset = scenes.straight_set(2)
    sset.scenarios[:] = [scenes.straight_scenario(f"s{i}", speed_mps=8.0 + i, num_steps=30,
                                                  others=[dict(x=60.0, y=3.5, speed=9.0)]) for i in range(2)]
    road_maps = {k: maps.RoadMap(v) for k, v in sset.maps.items()}
    res = runner.simulate(runner.make_batch(sset.scenarios, road_maps), Spy(),
                          runner.SimConfig(controller="lqr"))
    assert len(seen) == 9 and np.isfinite(res.ego_states).all()
    for obs, plan, out in seen[::4]:
        with torch.no_grad():
            logits = model(features.build_features(obs, model.cfg.features).to_torch())
        np.testing.assert_array_equal(out.anchor_index, logits.argmax(1).numpy())
        expected = anchors.to_map_frame(lib.poses[out.anchor_index][:, None], obs.ego_state[:, :3])[:, 0]
        np.testing.assert_allclose(plan.poses, expected, atol=1e-9)
        assert plan.poses.shape == (2, 20, 3)
        np.testing.assert_array_equal(plan.times_s, anchors.ANCHOR_TIMES_S)
        assert out.top_index.shape == (2, 32) and out.top_logits.shape == (2, 32)
        np.testing.assert_array_equal(out.top_index[:, 0], out.anchor_index)
        assert (np.diff(out.top_logits, axis=1) <= 0).all()
        np.testing.assert_allclose(out.probability, logits.softmax(1).max(1).values.numpy(), rtol=1e-6)


def test_from_model_and_bad_names(ckpt, tmp_path) -> None:
    _, model, lib = ckpt
    pol = policy.AnchorPolicy.from_model(model, lib)
    assert pol.name.startswith("checkpoint:") and pol.last_output is None
    with pytest.raises(ValueError, match="not library"):
        policy.AnchorPolicy.from_model(model, tp.tiny_library(seed=7))
    with pytest.raises(ValueError, match=r"missing\.pt: no such file"):
        registry.make_planner(f"checkpoint:{tmp_path / 'missing.pt'}")
    assert registry.PLANNER_PREFIXES["checkpoint"] is policy.AnchorPolicy
