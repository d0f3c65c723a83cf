"""Expert-state samples on a tiny straight-road scene: closed-loop features, targets, storage."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import scenes
from r2lpl.model import anchors, features, samples, targets
from r2lpl.sim import evaluation, planners, runner

from test_targets import straight_anchor

STRIDE = 10


def straight_library() -> anchors.AnchorLibrary:
    """Stop plus straight anchors at several speeds, braking or not, in lane or moving over."""
    poses = [np.zeros((20, 3))] + [straight_anchor(v, d, y) for v in (2.0, 5.0, 8.0, 9.0, 10.0, 12.0)
                                   for d in (0.0, 2.0) for y in (0.0, 3.5)]
    return anchors.AnchorLibrary.create(np.stack(poses), 0, {"k": len(poses), "source": "test"})


class CapturingExpert(planners.LogReplayPlanner):
    """Log replay that keeps every observation it is shown (to compare against)."""

    def reset(self, batch_info=None) -> None:
        super().reset(batch_info)
        self.seen: dict[int, planners.Observation] = {}

    def plan(self, obs):
        self.seen[obs.step] = obs
        return super().plan(obs)


@pytest.fixture(scope="module")
def scene_set():
    return scenes.straight_set(2)


@pytest.fixture(scope="module")
def cfgs():
    return features.FeatureConfig(max_agents=4, max_lanes=6), targets.TargetConfig(num_nearest=8)


@pytest.fixture(scope="module")
def sample_set(scene_set, cfgs):
    return samples.expert_samples(scene_set, straight_library(), *cfgs, stride_steps=STRIDE)


def test_samples_hold_the_closed_loop_features_of_the_same_state(scene_set, cfgs, sample_set) -> None:
    feature_cfg, target_cfg = cfgs
    expert = CapturingExpert()
    road_maps = evaluation.road_maps_for(scene_set)
    runner.simulate(runner.make_batch(scene_set.scenarios, road_maps), expert, runner.SimConfig(controller="perfect"))
    # every 10th simulated step of both scenes (steps 20 ... 160 of 171), ordered by scene then step
    assert sample_set.step.tolist() == list(range(20, 170, STRIDE)) * 2
    assert sample_set.scenario_id.tolist() == ["s0"] * 15 + ["s1"] * 15
    for i in (0, 7, 16, 29):
        b = int(sample_set.scenario_id[i][1:])
        obs = expert.seen[int(sample_set.step[i])]  # both scenes start at 20: aligned index = step
        want = features.build_features(obs, feature_cfg).take([b]).to_numpy_dict()
        got = sample_set.features.take([i]).to_numpy_dict()
        for name, value in want.items():
            np.testing.assert_array_equal(got[name], value, err_msg=name)
        np.testing.assert_array_equal(sample_set.ego_state[i], obs.ego_state[b])


def test_targets_follow_the_expert_future(sample_set) -> None:
    lib = straight_library()
    # scene s1 drives 9 m/s straight: its ego-frame future is 9 t along +x
    i = 16
    np.testing.assert_allclose(sample_set.expert_future[i, :, 0], 9.0 * anchors.ANCHOR_TIMES_S, atol=1e-4)
    np.testing.assert_allclose(sample_set.expert_future[i, :, 1:], 0.0, atol=1e-4)
    d = targets.anchor_distances(sample_set.expert_future[i], lib.poses)  # (K,) [m]
    ids = sample_set.target_ids[i]
    # the 8 nearest, nearest first (the stored future is float32: near-ties may swap, so compare distances)
    np.testing.assert_allclose(d[ids], np.sort(d)[:8], atol=1e-4)
    assert sample_set.has_positive.all() and sample_set.library_id == lib.id
    assert sample_set.target_ids.dtype == np.int64 and sample_set.target_scores.dtype == np.float32


def test_workers_do_not_change_the_samples(scene_set, cfgs, sample_set) -> None:
    # The same batches in worker processes: the same computation on the same shapes, bit for bit.
    by_one = samples.expert_samples(scene_set, straight_library(), *cfgs, stride_steps=STRIDE, batch_size=1)
    other = samples.expert_samples(scene_set, straight_library(), *cfgs, stride_steps=STRIDE, workers=2,
                                   batch_size=1)
    _assert_same(other, by_one)


def test_batch_size_does_not_change_the_samples_beyond_rounding(scene_set, cfgs, sample_set) -> None:
    # Scenes simulated one at a time instead of together: numpy's vectorised loops may round
    # other array lengths differently on some CPUs, so floats agree within a float32 step.
    by_one = samples.expert_samples(scene_set, straight_library(), *cfgs, stride_steps=STRIDE, batch_size=1)
    _assert_same(by_one, sample_set, rtol=1e-6, atol=1e-6)


def _assert_same(a: samples.SampleSet, b: samples.SampleSet, rtol: float = 0.0, atol: float = 0.0) -> None:
    """Fields equal: integers, strings and masks exactly, floats within rtol / atol (0: bit for bit)."""
    def same(x, y, name):
        if np.asarray(x).dtype.kind == "f" and (rtol or atol):
            np.testing.assert_allclose(x, y, rtol=rtol, atol=atol, err_msg=name)
        else:
            np.testing.assert_array_equal(x, y, err_msg=name)
    assert a.library_id == b.library_id
    for f in dataclasses.fields(samples.SampleSet):
        if f.name == "features":
            for name, value in a.features.to_numpy_dict().items():
                same(value, getattr(b.features, name), name)
        elif f.name != "library_id":
            same(getattr(a, f.name), getattr(b, f.name), f.name)


def test_save_load_round_trip(tmp_path, sample_set) -> None:
    path = sample_set.save(tmp_path / "samples.npz")
    back = samples.SampleSet.load(path)
    _assert_same(back, sample_set)
    assert back.scenario_id.dtype.kind == "U"
    assert len(back.take(np.arange(3))) == 3
    both = samples.SampleSet.concat([back.take(slice(0, 2)), back.take(slice(2, 5))])
    _assert_same(both, back.take(slice(0, 5)))


def test_a_bad_file_is_refused_with_its_name_and_field(tmp_path, sample_set) -> None:
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(ValueError, match=r"sample set .*junk\.npz: not a readable \.npz"):
        samples.SampleSet.load(junk)
    good = sample_set.save(tmp_path / "good.npz")
    cut = tmp_path / "cut.npz"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(ValueError, match=r"cut\.npz"):
        samples.SampleSet.load(cut)
    with np.load(good) as z:
        arrays = {k: z[k] for k in z.files}
    np.savez(tmp_path / "nofield.npz", **{k: v for k, v in arrays.items() if k != "target_scores"})
    with pytest.raises(ValueError, match=r"nofield\.npz: missing field 'target_scores'"):
        samples.SampleSet.load(tmp_path / "nofield.npz")
    np.savez(tmp_path / "short.npz", **{**arrays, "ego_state": arrays["ego_state"][:3]})
    with pytest.raises(ValueError, match=r"short\.npz: field 'ego_state' has shape \(3, 7\)"):
        samples.SampleSet.load(tmp_path / "short.npz")
    np.savez(tmp_path / "feat.npz", **{k: v for k, v in arrays.items() if k != "features.lanes"})
    with pytest.raises(ValueError, match=r"feat\.npz: .*lanes"):
        samples.SampleSet.load(tmp_path / "feat.npz")
