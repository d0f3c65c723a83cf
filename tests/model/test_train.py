"""Pretraining: a tiny planner overfits a few expert samples; seeds reproduce; the CLI runs."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

import scenes
from r2lpl.model import checkpoint, planner, samples, targets, train
from r2lpl.pipeline import cli
from r2lpl.sim import format as fmt
from r2lpl.sim import types
from r2lpl.sim.synthetic import splits

from test_samples import straight_library

SPEEDS_MPS = (2.0, 5.0, 8.0, 10.0, 12.0)  # one straight scene each: five different expert anchors


@pytest.fixture(scope="module")
def setup():
    lib = straight_library()
    cfg = dataclasses.replace(planner.PlannerConfig.preset("tiny"), num_anchors=lib.size)
    scen = [scenes.straight_scenario(f"v{int(v)}", speed_mps=v, others=[dict(x=90.0, y=3.5, speed=6.0)])
            for v in SPEEDS_MPS]
    scenario_set = types.ScenarioSet(scen, {"straight": scenes.straight_map()})
    # "distance" targets: the teacher is the anchor nearest the expert's own future
    tcfg = targets.TargetConfig(strategy="distance", num_nearest=8)
    s = samples.expert_samples(scenario_set, lib, cfg.features, tcfg, stride_steps=30)
    return lib, cfg, s


def test_a_tiny_planner_overfits_a_handful_of_samples_to_the_expert_anchor(setup, tmp_path) -> None:
    lib, cfg, s = setup
    assert len(set(s.teacher.tolist())) == len(SPEEDS_MPS)  # not one answer for all
    tc = train.TrainConfig(epochs=400, batch_size=32, lr=3e-3, seed=0, eval_every_epochs=400)
    res = train.pretrain(s, s, lib, cfg, tc, tmp_path)
    assert res.train_top1 == 1.0 and res.val_top1 == 1.0
    assert res.step_loss[-1] < 0.5 * res.step_loss[0]
    model, back, meta = checkpoint.load_checkpoint(res.checkpoint_path, lib)
    with torch.no_grad():
        pick = model(s.features.to_torch()).argmax(1).numpy()
    np.testing.assert_array_equal(pick, s.teacher)
    assert meta["train_config"]["lr"] == 3e-3 and len(meta["step_loss"]) == res.steps == 400
    assert [h["epoch"] for h in res.history] == list(range(1, 401)) and res.samples_per_s > 0
    assert res.history[0]["val_loss"] is None and res.history[-1]["val_loss"] == res.val_loss


def test_the_soft_teacher_target_trains_to_the_kernel_over_the_positives_and_argmax_to_the_teacher(setup) -> None:
    lib, cfg, s = setup
    tc_soft = train.TrainConfig(teacher_target="soft", num_candidates=lib.size)
    tc_argmax = train.TrainConfig(num_candidates=lib.size)
    torch.manual_seed(0)
    model = planner.AnchorPlanner(cfg, torch.from_numpy(lib.poses))
    feats = s.features.to_torch()
    ids, scores = torch.from_numpy(s.target_ids), torch.from_numpy(s.target_scores)
    rows = torch.arange(s.size)
    gen = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    soft, _ = train._batch_loss(model, feats, rows, ids, scores, lib.size, tc_soft, gen())
    hard, _ = train._batch_loss(model, feats, rows, ids, scores, lib.size, tc_argmax, gen())
    # by hand: CE to y / sum y over the positives (soft) or to the teacher (argmax), + 0.1 KL to q^Y
    with torch.no_grad():
        log_q = torch.log_softmax(model(feats), dim=1)  # (B, K), every anchor a candidate
    dense = torch.zeros(s.size, lib.size + 1).scatter_(1, torch.where(ids >= 0, ids, lib.size), scores)[:, :lib.size]
    q_y = dense / dense.sum(1, keepdim=True)
    kl = torch.where(dense > 0, q_y * (torch.log(q_y.clamp(min=1e-30)) - log_q), torch.zeros(())).sum(1)
    ce_soft = -(q_y * log_q).sum(1)
    ce_hard = -log_q.gather(1, torch.from_numpy(s.teacher)[:, None])[:, 0]
    torch.testing.assert_close(soft.detach(), ce_soft + 0.1 * kl, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(hard.detach(), ce_hard + 0.1 * kl, rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="teacher_target"):
        train.TrainConfig(teacher_target="nearest")


def _weights(path) -> dict[str, torch.Tensor]:
    return checkpoint.load_checkpoint(path)[0].state_dict()


def test_the_same_seed_gives_identical_weights_and_another_seed_does_not(setup, tmp_path) -> None:
    lib, cfg, s = setup
    runs = {}
    for name, seed in (("a", 1), ("b", 1), ("c", 2)):
        tc = train.TrainConfig(epochs=2, batch_size=8, lr=1e-3, seed=seed, num_candidates=10)
        runs[name] = _weights(train.pretrain(s, None, lib, cfg, tc, tmp_path / name).checkpoint_path)
    for k, v in runs["a"].items():
        assert torch.equal(v, runs["b"][k]), k
    assert any(not torch.equal(v, runs["c"][k]) for k, v in runs["a"].items())


def test_schedule_warms_up_then_decays_to_the_floor() -> None:
    cfg = train.TrainConfig(lr=1e-4, min_lr=1e-5, warmup_steps=1000)
    assert train.warmup_steps(100_000, cfg) == 1000 and train.warmup_steps(200, cfg) == 20
    lrs = [train.learning_rate(i, 200, cfg) for i in range(200)]
    assert lrs[0] == pytest.approx(1e-4 / 20) and lrs[19] == pytest.approx(1e-4)
    assert np.all(np.diff(lrs[19:]) <= 1e-15) and lrs[-1] == pytest.approx(1e-5, rel=0.01)


def test_preset_train_configs_keep_the_papers_schedule_for_paper_and_take_overrides() -> None:
    # the paper's schedule (lr 1e-4, 1000 warm-up, 30 epochs), with the soft cross-entropy of the recipe
    assert train.preset_train_config("paper") == train.TrainConfig(teacher_target="soft")
    assert train.preset_train_config("tiny").teacher_target == "argmax"
    assert [targets.pretrain_strategy(p) for p in ("tiny", "cpu", "paper")] == ["distance", "gaussian", "gaussian"]
    assert targets.pretrain_strategy("cpu", "scorer") == "scorer"
    cpu = train.preset_train_config("cpu", epochs=None, seed=3)
    assert (cpu.lr, cpu.warmup_steps, cpu.epochs, cpu.seed) == (5e-4, 300, 12, 3)
    assert train.preset_train_config("cpu", lr=1e-3).lr == 1e-3
    with pytest.raises(ValueError, match="unknown preset 'big'"):
        train.preset_train_config("big")


def test_samples_of_another_library_are_refused(setup, tmp_path) -> None:
    lib, cfg, s = setup
    other = dataclasses.replace(s, library_id="0123456789abcdef")
    with pytest.raises(ValueError, match="anchor library 0123456789abcdef"):
        train.pretrain(other, None, lib, cfg, train.TrainConfig(max_steps=1), tmp_path)


def test_pretrain_command_smoke(tmp_path) -> None:
    small = splits.generate_split("synth-train", num=1, scenario_types=("following_lane_with_lead",
                                                                         "stopping_with_lead"), catalog_seeds=(0,))
    fmt.write_scenario_set(small, tmp_path / "set")
    out = tmp_path / "out"
    res = CliRunner().invoke(cli.app, ["pretrain", "--scenarios", str(tmp_path / "set"), "--preset", "tiny",
                                       "--out", str(out), "--val-scenarios", str(tmp_path / "set"),
                                       "--set", "train.max_steps=2", "--stride-steps", "20", "--seed", "3"])
    assert res.exit_code == 0, res.output
    for name in ("anchors.npz", "planner.pt", "pretrain.json"):
        assert (out / name).is_file(), name
    report = json.loads((out / "pretrain.json").read_text())
    assert report["library"]["k"] == 64 and report["train"]["steps"] == 2
    assert report["closed_loop"]["num_scenarios"] == 2 and 0.0 <= report["closed_loop"]["score"] <= 100.0
    assert report["train_samples"]["samples"] > 0 and report["train"]["val_loss"] is not None
    assert "closed-loop NR score" in res.output
