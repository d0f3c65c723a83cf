"""Pretrain a base planner with one recipe and measure it: the base-planner ablation (issue 17).

    python bench/pretrain.py --train sets/synth-train --eval sets/synth-random --eval sets/synth-hard \
        --out /tmp/pre/row2 [--no-ego-history] [--ego-state-dropout 0.75] [--perturb 0.5] \
        [--hidden 32] [--encoder-depth 2] [--epochs 20] [--workers 2] \
        [--target-strategy gaussian --teacher-target soft]

Figures: expert samples/s, training samples/s, pretraining minutes (library, samples, training
apart), open-loop top-1 on held-out training scenarios against a kinematics-only baseline (the
teacher of the nearest training sample in [speed, acceleration, steering]: what a planner that
extrapolates its own motion gets), parameters, and the closed-loop NR and R (LQR) of every
--eval set. The last line is the JSON of all of it. Samples are cached under --cache by the
inputs that make them (scenarios, library, features, targets, stride, perturbation).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import pathlib
import time

import torch

from r2lpl.model import anchors as anchors_lib
from r2lpl.model import losses
from r2lpl.model import planner as planner_lib
from r2lpl.model import policy
from r2lpl.model import samples as samples_lib
from r2lpl.model import targets as targets_lib
from r2lpl.model import train as train_lib
from r2lpl.sim import evaluation, format as format_lib, runner


def _cached_samples(cache: pathlib.Path, name: str, key: dict, make) -> tuple[samples_lib.SampleSet, float]:
    digest = hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:16]
    path = cache / f"{name}-{digest}.npz"
    if path.exists():
        return samples_lib.SampleSet.load(path), 0.0
    t0 = time.perf_counter()
    out = make()
    secs = time.perf_counter() - t0
    out.save(path)
    return out, secs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--train", type=pathlib.Path, required=True)
    ap.add_argument("--eval", type=pathlib.Path, action="append", default=[])
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("--cache", type=pathlib.Path, default=pathlib.Path("/tmp/r2lpl-pretrain-cache"))
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--ego-history", action=argparse.BooleanOptionalAction, default=None)
    ap.add_argument("--ego-state-dropout", type=float, default=None)
    ap.add_argument("--perturb", type=float, default=None, help="share of states with a perturbed copy")
    ap.add_argument("--rejoin-s", type=float, default=None)
    ap.add_argument("--perturb-heading", type=float, default=None, help="heading offset bound [rad]")
    ap.add_argument("--hidden", type=int, default=None)
    ap.add_argument("--heads", type=int, default=None)
    ap.add_argument("--encoder-depth", type=int, default=None)
    ap.add_argument("--decoder-depth", type=int, default=None)
    ap.add_argument("--epochs", type=int, default=None)
    ap.add_argument("--lr", type=float, default=None)
    ap.add_argument("--max-steps", type=int, default=None)
    ap.add_argument("--target-strategy", choices=targets_lib.STRATEGIES, default=None,
                    help="default: the preset's (model.targets.PRESET_STRATEGY)")
    ap.add_argument("--teacher-target", choices=losses.TEACHER_TARGETS, default=None,
                    help="L_AS's first term (model.train.TrainConfig.teacher_target)")
    ap.add_argument("--stride", type=int, default=5)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    args.cache.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()

    planner_cfg = planner_lib.PlannerConfig.preset(args.preset)
    model_over = {k: v for k, v in {"ego_history": args.ego_history, "ego_state_dropout": args.ego_state_dropout,
                                    "hidden": args.hidden, "heads": args.heads, "encoder_depth": args.encoder_depth,
                                    "decoder_depth": args.decoder_depth}.items() if v is not None}
    planner_cfg = dataclasses.replace(planner_cfg, **model_over)
    perturb_cfg = train_lib.preset_perturb_config(args.preset)
    perturb_over = {k: v for k, v in {"fraction": args.perturb, "rejoin_s": args.rejoin_s,
                                      "heading_rad": args.perturb_heading}.items() if v is not None}
    perturb_cfg = dataclasses.replace(perturb_cfg, **perturb_over)
    train_cfg = train_lib.preset_train_config(args.preset, epochs=args.epochs, lr=args.lr, max_steps=args.max_steps,
                                              seed=args.seed, teacher_target=args.teacher_target)
    target_cfg = targets_lib.TargetConfig(strategy=targets_lib.pretrain_strategy(args.preset, args.target_strategy))

    t0 = time.perf_counter()
    train_set, val_set = train_lib.split_holdout(format_lib.read_scenario_set(args.train)[0])
    t_read = time.perf_counter() - t0
    lib_path = args.cache / f"anchors-{hashlib.sha256(str(args.train.resolve()).encode()).hexdigest()[:12]}-{args.preset}-{args.seed}.npz"
    t0 = time.perf_counter()
    if lib_path.exists():
        library = anchors_lib.load_library(lib_path)
    else:
        library = train_lib.build_library(train_set, anchors_lib.PRESET_K[args.preset], seed=args.seed)
        anchors_lib.save_library(library, lib_path)
    t_library = time.perf_counter() - t0
    planner_cfg = dataclasses.replace(planner_cfg, num_anchors=library.size)
    key = {"train": str(args.train.resolve()), "library": library.id, "features": planner_cfg.features,
           "targets": target_cfg, "stride": args.stride}
    train_s, t_train_samples = _cached_samples(
        args.cache, "train", {**key, "perturb": perturb_cfg},
        lambda: samples_lib.expert_samples(train_set, library, planner_cfg.features, target_cfg, args.stride,
                                           args.workers, perturb_cfg=perturb_cfg))
    val_s, _ = _cached_samples(
        args.cache, "val", key,
        lambda: samples_lib.expert_samples(val_set, library, planner_cfg.features, target_cfg, args.stride,
                                           args.workers))

    t0 = time.perf_counter()
    result = train_lib.pretrain(train_s, val_s, library, planner_cfg, train_cfg, args.out)
    t_train = time.perf_counter() - t0
    figures = {
        "recipe": {"planner": {k: v for k, v in dataclasses.asdict(planner_cfg).items() if k != "features"},
                   "targets": dataclasses.asdict(target_cfg),
                   "perturb": dataclasses.asdict(perturb_cfg), "train": dataclasses.asdict(train_cfg),
                   "stride": args.stride, "train_set": str(args.train)},
        "parameters": planner_lib.AnchorPlanner(planner_cfg, torch.from_numpy(library.poses)).num_params(),
        "train_samples": train_s.size, "val_samples": val_s.size,
        "expert_samples_per_s": train_s.size / t_train_samples if t_train_samples else None,
        "train_samples_per_s": result.samples_per_s,
        "minutes": {"read": t_read / 60, "library": t_library / 60, "samples": t_train_samples / 60,
                    "train": t_train / 60},
        "train_loss": result.train_loss, "val_loss": result.val_loss, "val_top1": result.val_top1,
        "train_top1": result.train_top1, "kinematic_top1": train_lib.kinematic_baseline_top1(train_s, val_s),
        "closed_loop": {},
    }
    policy.register()
    torch.set_num_threads(1)
    for path in args.eval:
        scen = format_lib.read_scenario_set(path)[0]
        for agents in ("log", "idm"):
            t0 = time.perf_counter()
            res = evaluation.evaluate_set(scen, f"checkpoint:{args.out / 'planner.pt'}",
                                          runner.SimConfig(agents=agents), workers=args.workers)
            label = "NR" if agents == "log" else "R"
            figures["closed_loop"][f"{path.name} {label}"] = {
                "score": res.summary["score"], "minutes": (time.perf_counter() - t0) / 60,
                "metrics": res.summary["metrics"],
                "by_type": {t: v["score"] for t, v in res.summary["by_type"].items()}}
            res.write(args.out / f"eval-{path.name}-{label}")
    figures["minutes"]["all"] = (time.perf_counter() - t_all) / 60
    (args.out / "figures.json").write_text(json.dumps(figures, indent=2, default=str) + "\n")
    print(json.dumps(figures, default=str))


if __name__ == "__main__":
    main()
