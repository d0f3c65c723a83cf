"""Planner checkpoints: one file that rebuilds the model with no flags (STYLE.md, nanoGPT).

The file embeds the PlannerConfig, its FeatureConfig, the anchor library (poses, id, params,
stop index), the state dict and a caller's ``meta`` dict. It is read with
``torch.load(weights_only=True)``, so it holds only tensors and plain Python values.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib

import numpy as np
import torch

from r2lpl import atomic
from r2lpl.model import anchors as anchors_lib
from r2lpl.model import planner as planner_lib

FORMAT = "r2lpl-anchor-planner"
VERSION = 1
_FIELDS = ("format", "version", "planner_config", "feature_config", "library", "state_dict", "meta")
_LIBRARY_FIELDS = ("poses", "id", "stop_index", "params_json")


def save_checkpoint(path: str | os.PathLike, model: planner_lib.AnchorPlanner,
                    library: anchors_lib.AnchorLibrary, meta: dict) -> None:
    """Write model + library + meta to ``path`` atomically (tmp file in the same dir + rename)."""
    path = pathlib.Path(path)
    poses = torch.from_numpy(np.ascontiguousarray(library.poses, dtype=np.float32))
    if not torch.equal(model.anchor_poses.detach().cpu(), poses):
        raise ValueError(f"checkpoint {path}: the model's anchors are not library {library.id}'s")
    try:
        json.dumps(meta)  # plain values only: weights_only loading refuses anything else
    except TypeError as e:
        raise ValueError(f"checkpoint {path}: meta must hold plain JSON values ({e})") from None
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "planner_config": model.cfg.to_dict(),
        "feature_config": dataclasses.asdict(model.cfg.features),
        "library": {"poses": poses, "id": library.id, "stop_index": int(library.stop_index),
                    "params_json": json.dumps(library.params, sort_keys=True)},
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "meta": dict(meta),
    }
    atomic.write_stream(path, lambda fh: torch.save(payload, fh))


def _fail(path, what: str) -> ValueError:
    return ValueError(f"checkpoint {path}: {what}")


def load_checkpoint(path: str | os.PathLike, library: anchors_lib.AnchorLibrary | None = None
                    ) -> tuple[planner_lib.AnchorPlanner, anchors_lib.AnchorLibrary, dict]:
    """(model in eval mode, its anchor library, meta). Refuses, with one line naming the file and
    the field, a missing or corrupt file, a config that does not fit the weights, or — when
    ``library`` is given — a checkpoint trained with a different library."""
    if not os.path.isfile(path):
        raise _fail(path, "no such file; give the path of a saved checkpoint")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise _fail(path, f"not a readable checkpoint ({type(e).__name__}: {str(e).splitlines()[0][:200]})") from None
    if not isinstance(ck, dict):
        raise _fail(path, f"holds a {type(ck).__name__}, not a checkpoint dict")
    missing = [k for k in _FIELDS if k not in ck]
    if missing:
        raise _fail(path, f"missing field(s) {missing}; re-save it with model.checkpoint.save_checkpoint")
    if ck["format"] != FORMAT or ck["version"] != VERSION:
        raise _fail(path, f"format {ck['format']!r} v{ck['version']}, expected {FORMAT!r} v{VERSION}")

    # configs
    try:
        cfg = planner_lib.PlannerConfig.from_dict(ck["planner_config"])
    except (TypeError, KeyError, ValueError) as e:
        raise _fail(path, f"planner_config does not match PlannerConfig ({e})") from None
    if dataclasses.asdict(cfg.features) != ck["feature_config"]:
        raise _fail(path, f"feature_config {ck['feature_config']} differs from planner_config.features "
                          f"{dataclasses.asdict(cfg.features)}")

    # anchor library
    lib_d = ck["library"]
    missing = [k for k in _LIBRARY_FIELDS if not isinstance(lib_d, dict) or k not in lib_d]
    if missing:
        raise _fail(path, f"library is missing field(s) {missing}")
    try:
        poses = lib_d["poses"].numpy().astype(np.float32)
        params = json.loads(lib_d["params_json"])
    except (AttributeError, TypeError, ValueError) as e:
        raise _fail(path, f"library poses/params unreadable ({type(e).__name__}: {e})") from None
    if anchors_lib.library_id(poses, params) != lib_d["id"]:
        raise _fail(path, f"library poses/params do not match its id {lib_d['id']} (file corrupt)")
    stored = anchors_lib.AnchorLibrary(poses, int(lib_d["stop_index"]), params, lib_d["id"])
    if library is not None and library.id != stored.id:
        raise _fail(path, f"trained with anchor library {stored.id}, but library {library.id} was given; "
                          "use the library the checkpoint was trained with")

    # weights
    try:
        model = planner_lib.AnchorPlanner(cfg, torch.from_numpy(poses))
        model.load_state_dict(ck["state_dict"], strict=True)
    except (RuntimeError, ValueError) as e:
        first = " ".join(str(e).split())[:300]
        raise _fail(path, f"state_dict does not fit planner_config ({first})") from None
    if not torch.equal(model.anchor_poses, torch.from_numpy(poses)):
        raise _fail(path, f"state_dict anchor_poses differ from library {stored.id}")
    model.eval()
    return model, stored, dict(ck["meta"])
