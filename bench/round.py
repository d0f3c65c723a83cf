"""One ROCL round: wall time by stage and peak memory.

Runs the `rocl` round flow (preset ``cpu`` unless told otherwise) on a scenario set — a FORMAT.md
folder given with ``--scenarios``, else the preset's synthetic set — in a fresh store (or the one
given) against a private Prefect server on 127.0.0.1. The base policy is pretrained first when the
store has none (timed apart: ``pretrain_s``), and the set is made before the clock starts; round
1's evaluation of pi_0 and the expert is off (``rocl.evaluate_base=false``) unless ``--set`` says. The round's stages are read back from the catalog's
``stage_runs``: per stage the wall span (first start to last end: sharded stages overlap) and
the busy time summed over its shards.

Peak memory: the largest resident set of any one process (this one and the task runner's workers,
``getrusage``) and the peak of the whole process tree sampled every 0.2 s (psutil).
Last line: JSON with ``round_s``, ``peak_rss_mb``, ``peak_tree_rss_mb``, ``pretrain_s`` and
``<stage>_s`` per stage.
"""

from __future__ import annotations

import argparse
import pathlib
import resource
import sys
import tempfile
import threading
import time

import psutil

import _common


class TreeRss:
    """Peak summed RSS of this process and all its descendants, sampled in a thread."""

    def __init__(self, every_s: float = 0.2):
        self.every_s, self.peak, self._stop = every_s, 0, threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        me = psutil.Process()
        while not self._stop.is_set():
            total = 0
            for p in [me, *me.children(recursive=True)]:
                try:
                    total += p.memory_info().rss
                except psutil.Error:
                    pass
            self.peak = max(self.peak, total)
            self._stop.wait(self.every_s)

    def __enter__(self) -> "TreeRss":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", type=pathlib.Path, default=None, help="scenario set folder for the round")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--round", type=int, default=1)
    ap.add_argument("--store", type=pathlib.Path, default=None, help="store (default: a fresh temporary one)")
    ap.add_argument("--run", default="bench-round")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="section.field=value")
    args = ap.parse_args()
    store = (args.store or pathlib.Path(tempfile.mkdtemp(prefix="r2lpl-bench-round-"))).resolve()
    # a steady-state round: round 1's extra evaluation of pi_0 and the expert is left out
    over = (["rocl.evaluate_base=false", *args.overrides]
            + ([f"scenarios.path={args.scenarios.resolve()}"] if args.scenarios else []))

    from r2lpl.pipeline import demo

    with demo.prefect_server(store):
        from r2lpl.pipeline import flows
        from r2lpl.storage import catalog as catalog_lib

        cat = catalog_lib.Catalog(store)
        flows.scenarios(run=args.run, store=str(store), preset=args.preset, overrides=over)  # the set: not timed
        pretrain_s = 0.0
        if args.round == 1 and flows.find_stage(str(store), args.run, 0, "train") is None:
            t0 = time.perf_counter()
            flows.pretrain(run=args.run, store=str(store), preset=args.preset, overrides=over)
            pretrain_s = time.perf_counter() - t0
        first_id = cat.query("SELECT coalesce(max(id), 0) AS i FROM stage_runs").column("i")[0].as_py()
        with TreeRss() as tree:
            t0 = time.perf_counter()
            out = flows.rocl_round(run=args.run, store=str(store), preset=args.preset, round=args.round,
                                   overrides=over)
            round_s = time.perf_counter() - t0
        stages = cat.query(  # computed (not reused) stages and shards of this round's flow run
            "SELECT stage, count(*) AS attempts, sum(epoch(ended - started)) AS busy_s, "
            "epoch(max(ended) - min(started)) AS span_s FROM stage_runs WHERE id > $first AND status = 'completed' "
            "GROUP BY stage ORDER BY min(id)", params={"first": first_id}).to_pylist()
    kib = max(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)
    print(f"round {args.round} ({args.preset}) on {args.scenarios or 'the preset set'}: {round_s:.1f} s "
          f"(pretrain first: {pretrain_s:.1f} s); scores {out['scores']}; store {store}")
    print(f"{'stage':<20} {'attempts':>8} {'span s':>8} {'busy s':>8}")
    for s in stages:
        print(f"{s['stage']:<20} {s['attempts']:>8} {s['span_s']:>8.1f} {s['busy_s']:>8.1f}")
    print(f"peak RSS: {kib / 1024:.0f} MB in one process, {tree.peak / 2**20:.0f} MB over the process tree")
    _common.emit({"round_s": round(round_s, 2), "pretrain_s": round(pretrain_s, 2),
                  "peak_rss_mb": round(kib / 1024, 1), "peak_tree_rss_mb": round(tree.peak / 2**20, 1),
                  **{f"{s['stage'].replace('-', '_')}_s": round(s["span_s"], 2) for s in stages}})


if __name__ == "__main__":
    sys.exit(main())
