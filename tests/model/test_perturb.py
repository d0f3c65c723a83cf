"""Recovery data for pretraining (issue 17): state perturbation with re-centring, and the ego
token's inputs (no ego history, state dropout)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

import scenes
from r2lpl.model import anchors, features, perturb, samples, targets
from r2lpl.sim import controller

from test_planner import TINY, scene_features, tiny_model
from test_samples import STRIDE, CapturingExpert, straight_library

SI = controller.StateIndex
PERTURB_ALL = perturb.PerturbConfig(fraction=1.0, rejoin_s=0.0)


@pytest.fixture(scope="module")
def cfgs():
    return features.FeatureConfig(max_agents=4, max_lanes=6), targets.TargetConfig(num_nearest=8)


@pytest.fixture(scope="module")
def perturbed_set(cfgs):
    return samples.expert_samples(scenes.straight_set(2), straight_library(), *cfgs, stride_steps=STRIDE,
                                  perturb_cfg=PERTURB_ALL)


def test_offsets_depend_on_the_state_alone_and_respect_the_bounds() -> None:
    cfg = perturb.PerturbConfig(fraction=0.5, seed=3)
    ids, steps = [f"s{i % 7}" for i in range(400)], np.arange(400)
    chosen, off = perturb.draw_offsets(ids, steps, cfg)
    again, off2 = perturb.draw_offsets(ids[::-1], steps[::-1], cfg)  # another order, same draws
    np.testing.assert_array_equal(chosen, again[::-1])
    np.testing.assert_array_equal(off, off2[::-1])
    assert 0.4 < chosen.mean() < 0.6
    assert (np.abs(off) <= [1.0, 0.75, 0.35, 1.0]).all() and (np.abs(off) > [0.9, 0.7, 0.3, 0.9]).any(0).all()
    assert not perturb.draw_offsets(ids, steps, dataclasses.replace(cfg, fraction=0.0))[0].any()


def test_a_perturbed_sample_holds_the_features_built_at_the_perturbed_pose(cfgs, perturbed_set) -> None:
    feature_cfg, _ = cfgs
    scene_set = scenes.straight_set(2)
    expert = CapturingExpert()
    road_maps = samples.evaluation.road_maps_for(scene_set)
    samples.runner.simulate(samples.runner.make_batch(scene_set.scenarios, road_maps), expert,
                            samples.runner.SimConfig(controller="perfect"))
    # every state is followed by its perturbed copy (fraction 1, nothing to collide with on this road)
    assert perturbed_set.size == 2 * 30
    for i in (1, 15, 33):
        b, step = int(perturbed_set.scenario_id[i][1:]), int(perturbed_set.step[i])
        obs = expert.seen[step]
        _, off = perturb.draw_offsets([perturbed_set.scenario_id[i]], [step], PERTURB_ALL)
        new = perturb.perturb_states(np.asarray(obs.ego_state)[[b]], off)
        np.testing.assert_allclose(perturbed_set.ego_state[i], new[0])
        assert np.hypot(*(new[0, :2] - obs.ego_state[b, :2])) > 0.01
        moved = perturb.perturbed_observation(obs, np.array([b]), new)
        want = features.build_features(moved, feature_cfg).take([b]).to_numpy_dict()
        got = perturbed_set.features.take([i]).to_numpy_dict()
        for name, value in want.items():
            np.testing.assert_array_equal(got[name], value, err_msg=name)
        # the ego's own box now sits at the new pose in its new frame: the current frame of its
        # history is where an unperturbed sample's is (box centre ahead of the rear axle)
        np.testing.assert_allclose(got["ego_history"][0, -1, :4], perturbed_set.features.ego_history[i - 1, -1, :4],
                                   atol=1e-5)


def test_the_recentred_target_is_the_expert_future_in_the_new_frame(perturbed_set) -> None:
    for i in (1, 31):
        plain, moved = i - 1, i  # the same logged state, unperturbed and perturbed
        future_map = anchors.to_map_frame(perturbed_set.expert_future[plain].astype(np.float64),
                                          perturbed_set.ego_state[plain, :3])
        want = anchors.to_ego_frame(future_map, perturbed_set.ego_state[moved, :3])
        np.testing.assert_allclose(perturbed_set.expert_future[moved], want, atol=1e-4)


def test_the_rejoining_target_starts_at_the_ego_and_meets_the_log_at_rejoin_time() -> None:
    t = anchors.ANCHOR_TIMES_S
    log = np.stack([8.0 * t + 0.5, np.full_like(t, -0.75), np.zeros_like(t)], -1)[None]  # 0.75 m to the right
    out = perturb.rejoining_future(log, np.array([8.0]), 2.0)
    j = int(np.argmin(np.abs(t - 2.0)))
    np.testing.assert_allclose(out[0, j:], log[0, j:])  # the log from 2 s on
    assert abs(out[0, 0, 1]) < 0.05 and abs(out[0, 0, 0] - 8.0 * 0.2) < 0.1  # first pose: ahead, barely sideways
    assert np.all(np.diff(out[0, : j + 1, 1]) <= 1e-9)  # moves monotonically over to the log's lane offset
    assert np.all(np.abs(out[0, : j + 1, 2]) < 0.35)  # headings follow the gentle curve
    np.testing.assert_array_equal(perturb.rejoining_future(log, np.array([8.0]), 0.0), log)


def test_a_move_into_another_box_is_dropped() -> None:
    state = np.zeros((1, 7))
    r = samples.types.EGO.rear_axle_to_center_m
    box = samples.types.Trajectory(*(np.array([[v]]) for v in (r + 6.0, 0.0, 0.0, 0.0, 0.0, 4.0, 2.0)),
                                   valid=np.array([[True]]))
    assert not perturb.collides_now(state, box)[0]
    assert perturb.collides_now(perturb.perturb_states(state, np.array([[1.5, 0, 0, 0]])), box)[0]


def test_state_dropout_masks_the_kinematic_fields_at_the_configured_rate() -> None:
    cfg = dataclasses.replace(TINY, ego_state_dropout=0.75)
    model = tiny_model(cfg=cfg).train()
    f = scene_features(cfg, n=3).to_torch()
    big = features.SceneFeatures.concat([f] * 400)  # 1200 samples
    torch.manual_seed(0)
    motion, mask, dyn = model.ego_inputs(big)
    dropped = (dyn == 0).all(1)
    assert 0.70 < float(dropped.float().mean()) < 0.80
    assert (motion[dropped][..., 4:] == 0).all() and (dyn[~dropped] == big.ego_dynamics[~dropped]).all()
    np.testing.assert_array_equal(motion[..., :4].numpy(), big.ego_history[..., :4].numpy())  # the pose stays
    torch.testing.assert_close(mask, big.ego_history_mask)
    model.eval()  # no dropout at inference
    motion, _, dyn = model.ego_inputs(big)
    assert torch.equal(dyn, big.ego_dynamics) and torch.equal(motion, big.ego_history)


def test_without_ego_history_only_the_current_frame_is_seen() -> None:
    cfg = dataclasses.replace(TINY, ego_history=False)
    model = tiny_model(cfg=cfg)
    f = scene_features(cfg).to_torch()
    _, mask, _ = model.ego_inputs(f)
    assert mask[:, -1].all() and not mask[:, :-1].any()
    # so the past cannot change the logits
    g = dataclasses.replace(f, ego_history=torch.cat([f.ego_history[:, :-1] + 3.0, f.ego_history[:, -1:]], 1))
    torch.testing.assert_close(model(f), model(g))


def _lead_or_free(scenario_id: str, lead: bool, offset_m: float) -> samples.types.Scenario:
    """10 m/s on a straight road; with a stopped car ahead the expert brakes at 2.5 m/s^2 from
    now to a stop, without it cruises: the same ego motion up to now, another future."""
    others = [dict(x=70.0 + offset_m, y=0.0)] if lead else []
    s = scenes.straight_scenario(scenario_id, speed_mps=10.0, others=others)
    if lead:
        t = np.clip(np.arange(s.num_steps) - s.current_step, 0, None) * s.dt  # [s] since now
        v = np.maximum(0.0, 10.0 - 2.5 * t)
        dist = np.where(t < 4.0, 10.0 * t - 1.25 * t**2, 20.0)
        s.tracks.x[0] = 20.0 + 10.0 * s.current_step * s.dt + dist - 10.0 * s.dt * (s.current_step - np.arange(s.num_steps)).clip(0)
        s.tracks.vx[0] = v
    return s


def test_a_kinematics_only_planner_cannot_tell_a_lead_vehicle_the_scene_model_can(tmp_path) -> None:
    from r2lpl.model import train

    def make(prefix, n):
        scen = [_lead_or_free(f"{prefix}{i}", lead=i % 2 == 0, offset_m=float(i)) for i in range(n)]
        return samples.types.ScenarioSet(scen, {"straight": scenes.straight_map()})
    lib = straight_library()
    feature_cfg = features.FeatureConfig(max_agents=4, max_lanes=6)
    target_cfg = targets.TargetConfig(strategy="distance", num_nearest=4)
    train_s = samples.expert_samples(make("t", 12), lib, feature_cfg, target_cfg, stride_steps=1000)
    val_s = samples.expert_samples(make("v", 8), lib, feature_cfg, target_cfg, stride_steps=1000)
    assert len(set(train_s.teacher.tolist())) == 2  # braking and cruising teachers
    np.testing.assert_allclose(train_s.features.ego_dynamics[:, 0], 10.0, atol=1e-3)  # one speed for all
    kinematic = train.kinematic_baseline_top1(train_s, val_s)
    cfg = dataclasses.replace(TINY, num_anchors=lib.size, features=feature_cfg)
    tc = train.TrainConfig(epochs=150, batch_size=12, lr=3e-3, warmup_steps=10, num_candidates=lib.size,
                           num_negatives=0, eval_every_epochs=150)
    result = train.pretrain(train_s, val_s, lib, cfg, tc, tmp_path)
    assert kinematic <= 0.5 + 1e-9  # its only input is the same for both futures
    assert result.val_top1 == 1.0
