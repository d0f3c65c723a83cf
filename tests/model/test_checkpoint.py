"""Checkpoints: exact round trip, and one-line refusals of bad files."""

from __future__ import annotations


import pytest
import torch

from r2lpl.model import checkpoint

import test_planner as tp


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    lib = tp.tiny_library()
    model = tp.tiny_model(seed=1, lib=lib)
    path = tmp_path_factory.mktemp("ck") / "model.pt"
    checkpoint.save_checkpoint(path, model, lib, {"epoch": 3, "note": "tiny"})
    return path, model, lib


def rewrite(src, dst, edit) -> None:
    ck = torch.load(src, weights_only=True)
    edit(ck)
    torch.save(ck, dst)


def test_round_trip_reproduces_logits_exactly(saved) -> None:
    path, model, lib = saved
    feats = tp.scene_features().to_torch()
    loaded, lib2, meta = checkpoint.load_checkpoint(path, library=lib)
    assert meta == {"epoch": 3, "note": "tiny"} and lib2.id == lib.id and lib2.params == lib.params
    assert loaded.cfg == model.cfg and not loaded.training
    with torch.no_grad():
        assert torch.equal(loaded(feats), model(feats))
    assert not list(path.parent.glob("*.tmp"))  # the atomic write left no temporary behind


def test_missing_and_corrupt_files_are_refused(saved, tmp_path) -> None:
    path, _, _ = saved
    with pytest.raises(ValueError, match=r"checkpoint .*nope\.pt: no such file"):
        checkpoint.load_checkpoint(tmp_path / "nope.pt")
    bad = tmp_path / "truncated.pt"
    bad.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(ValueError, match=r"truncated\.pt: not a readable checkpoint"):
        checkpoint.load_checkpoint(bad)
    rewrite(path, bad, lambda ck: ck.pop("state_dict"))
    with pytest.raises(ValueError, match=r"truncated\.pt: missing field\(s\) \['state_dict'\]"):
        checkpoint.load_checkpoint(bad)


def test_mismatched_anchor_library_is_refused(saved, tmp_path) -> None:
    path, _, lib = saved
    other = tp.tiny_library(seed=5)
    with pytest.raises(ValueError, match=f"trained with anchor library {lib.id}, but library {other.id}"):
        checkpoint.load_checkpoint(path, library=other)
    bad = tmp_path / "edited.pt"
    rewrite(path, bad, lambda ck: ck["library"]["poses"].mul_(1.01))
    with pytest.raises(ValueError, match=r"edited\.pt: library poses/params do not match its id"):
        checkpoint.load_checkpoint(bad)


def test_wrong_config_is_refused(saved, tmp_path) -> None:
    path, _, _ = saved
    bad = tmp_path / "cfg.pt"
    rewrite(path, bad, lambda ck: ck["planner_config"].update(hidden=64))
    with pytest.raises(ValueError, match=r"cfg\.pt: state_dict does not fit planner_config"):
        checkpoint.load_checkpoint(bad)
    rewrite(path, bad, lambda ck: ck["planner_config"].update(width=3))
    with pytest.raises(ValueError, match=r"cfg\.pt: planner_config does not match PlannerConfig"):
        checkpoint.load_checkpoint(bad)
    rewrite(path, bad, lambda ck: ck["feature_config"].update(max_agents=99))
    with pytest.raises(ValueError, match=r"cfg\.pt: feature_config .* differs"):
        checkpoint.load_checkpoint(bad)


def test_save_refuses_a_library_the_model_was_not_built_with(saved, tmp_path) -> None:
    _, model, _ = saved
    with pytest.raises(ValueError, match="not library"):
        checkpoint.save_checkpoint(tmp_path / "x.pt", model, tp.tiny_library(seed=5), {})
    with pytest.raises(ValueError, match="meta must hold plain JSON"):
        checkpoint.save_checkpoint(tmp_path / "x.pt", model, saved[2], {"bad": object()})
