"""One round's LPL update, re-run on that round's own data under a changed learner config.

Reads round R of a finished run in a store (its retrieved samples and targets, π_{R−1}'s
checkpoint, the run's expert samples: the files the train stage read), applies `--set
lpl.field=value` changes to the learner config round R ran with (its checkpoint's; the cpu
preset's where round R is not trained yet) and the frame filters below, runs `lpl.train_round`
exactly as the train stage does (the round's seed, held-out scenarios and diagnostic samples), and writes the
new checkpoint to --out. Memory replay is not re-run: use it on round 1 (empty memory), or read
its figures as the update without replay. Closed-loop scores come from `r2lpl evaluate
--planner checkpoint:OUT/planner.pt` on a split the run never saw.

Frame filters (what a change to mining or retrieval would have kept, emulated on the kept
targets): --classes keeps the listed state classes; --failure-window N keeps a frame's
failure reason only if its failure is <= N steps ahead (`mine.failure_window_steps` = N, for
N below the run's) and drops frames left with no reason.

--measure trains nothing: it takes the run's own π_R (round R's checkpoint) and its learner
config, and prints the same figures for π_{R−1} before and π_R after, e.g. the pick-in-P and
pick-score figures on a store written before the train stage recorded them.

Last line: JSON with the trained sample count, steps, seconds and the round diagnostics
(`diagnostics.PickFigures` before/after on expert, trained and held-out samples: top-1, pick
in P, pick score / y*, pick distance).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import time

import numpy as np
import pyarrow.parquet as pq

from r2lpl.model import checkpoint as checkpoint_lib, diagnostics, lpl, samples as samples_lib
from r2lpl.pipeline import config as config_lib
from r2lpl.tasks import train_stage


def _kept_classes(targets_file: pathlib.Path, size: int, failure_window: int | None) -> np.ndarray:
    """(S,) the state class of each sample of a retrieve shard ('' where the filters drop it)."""
    t = pq.read_table(targets_file, columns=["sample_index", "state_class", "discarded", "reasons",
                                             "steps_to_failure"]).to_pydict()
    out = np.full(size, "", dtype=object)
    for idx, cls, discarded, reasons, to_failure in zip(t["sample_index"], t["state_class"], t["discarded"],
                                                        t["reasons"], t["steps_to_failure"]):
        if discarded or idx is None or idx < 0:
            continue
        kept = set(reasons or ())
        if failure_window is not None and (to_failure is None or to_failure > failure_window):
            kept.discard("failure")
        out[idx] = cls if kept else ""
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--store", type=pathlib.Path, required=True)
    ap.add_argument("--run", required=True)
    ap.add_argument("--round", type=int, default=1, dest="round_")
    ap.add_argument("--out", type=pathlib.Path, required=True, help="folder for planner.pt and probe.json")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=JSON",
                    help="an lpl field, e.g. max_steps=250, on top of the learner config round R ran with "
                         "(its checkpoint's; the cpu preset's where round R is not trained yet)")
    ap.add_argument("--classes", default="near,recoverable,far")
    ap.add_argument("--failure-window", type=int, default=None, metavar="STEPS")
    ap.add_argument("--measure", action="store_true", help="no training: measure the run's own round-R policy")
    args = ap.parse_args()

    run_dir = args.store / args.run
    r_dir = run_dir / f"round={args.round_}"
    trained_path = r_dir / "train/checkpoint.pt"
    trained = None
    if trained_path.is_file():  # the learner config round R ran with (stored `for_round`: seed + R)
        trained, _, trained_meta = checkpoint_lib.load_checkpoint(trained_path)
        base = {**trained_meta["lpl_config"]}
        base["seed"] -= args.round_
    elif args.measure:
        raise SystemExit(f"{trained_path}: no such file (--measure needs round {args.round_} trained)")
    else:  # not trained yet: the cpu preset's learner
        base = dataclasses.asdict(config_lib.load_config(preset="cpu").lpl)
    changes = {}
    for kv in args.set:
        name, value = kv.split("=", 1)
        changes[name.removeprefix("lpl.")] = json.loads(value)
    cfg = dataclasses.replace(lpl.LPLConfig(**base), **changes).for_round(args.round_)
    fields = {"from": "round checkpoint" if trained is not None else "cpu preset", **changes}
    model, library, _ = checkpoint_lib.load_checkpoint(run_dir / f"round={args.round_ - 1}/train/checkpoint.pt")
    shards = sorted((r_dir / "retrieve").glob("samples-*.npz"))
    if not shards:
        raise SystemExit(f"{r_dir / 'retrieve'}: no samples-*.npz (is round {args.round_} of {args.run} retrieved?)")
    parts, classes = [], []
    for path in shards:
        s = samples_lib.SampleSet.load(path)
        parts.append(s)
        classes.append(_kept_classes(path.with_name(path.name.replace("samples-", "targets-")).with_suffix(".parquet"),
                                     s.size, args.failure_window))
    round_new = samples_lib.SampleSet.concat(parts)
    keep = np.isin(np.concatenate(classes), args.classes.split(","))
    expert = samples_lib.SampleSet.load(run_dir / "round=0/pretrain/samples-train.npz")

    # the round's held-out scenarios stay held out (all classes); the filters apply to D_r only
    _, held_out = train_stage.split_held_out(round_new, cfg, args.round_)
    held = diagnostics.held_out_scenarios(round_new.scenario_id, cfg.holdout_fraction, f"round={args.round_}")
    new = round_new.take((~held if held_out is not None else np.ones_like(keep)) & keep)
    sets = {"expert": expert, "train": new, "held_out": held_out}
    before = train_stage.evaluate_sets(model, sets, cfg)
    t0 = time.perf_counter()
    steps = 0
    if args.measure:
        model = trained
    else:
        reference = None  # λ_ED held to π_0 (expert_der_reference = base) past round 1
        if cfg.expert_der_to_base and args.round_ > 1:
            reference = checkpoint_lib.load_checkpoint(run_dir / "round=0/train/checkpoint.pt", library)[0]
        steps = lpl.train_round(model, new, None, None, expert, cfg, expert_reference=reference).steps
    seconds = time.perf_counter() - t0
    after = train_stage.evaluate_sets(model, sets, cfg)

    args.out.mkdir(parents=True, exist_ok=True)
    if not args.measure:
        checkpoint_lib.save_checkpoint(args.out / "planner.pt", model, library, {
            "stage": "round-probe", "round": args.round_, "lpl_config": dataclasses.asdict(cfg)})
    row = {"run": args.run, "round": args.round_, "measure": args.measure, "lpl": fields,
           "classes": args.classes.split(","), "failure_window": args.failure_window, "num_trained": int(new.size),
           "steps": steps, "train_s": round(seconds, 1)}
    for name in sets:
        for field in ("top1", "in_positives", "score_ratio", "pick_distance_m"):
            row[f"{name}_{field}"] = [getattr(before[name], field), getattr(after[name], field)]
    (args.out / "probe.json").write_text(json.dumps(row, indent=1))
    print(json.dumps(row))


if __name__ == "__main__":
    main()
