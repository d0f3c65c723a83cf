"""`r2lpl report`: one self-contained HTML page of a run's ROCL rounds, every number from catalog SQL.

Sections, after the paper's figures and tables:
1. round curve — the policy's score per round on each split and protocol, the expert's dashed (Fig. 4);
2. round table — score and the five metric columns per round (Table II), and the data per round;
3. data evolution — retrieved samples by reason, memory by reason and by source round (Fig. 7);
4. round diagnostics — the catalog view ``round_diagnostics``: teacher concentration, entropy of
   q^Y and of the DER targets, top-1 before/after training on expert states, trained and
   held-out retrieved frames, frames per class and discard reason (what shows a collapse coming);
   and the view ``pick_consistency``: how often and how far the executed pick jumps between steps
   of each round's rollout, and how sure it is (what shows a comfort loss coming);
5. backward transfer — the policy on the scenarios earlier rounds mined (forgetting);
6. variants — runs sharing the run's prefix, or those given (Table IV);
7. worst scenarios — the last policy's lowest-scoring scenarios, drawn (Fig. 5/6) when
   `r2lpl.tasks.pictures` provides the drawings, and links to the rollouts' MCAP drives of the
   mined scenarios (open in Foxglove; relative to the page, so they work beside the store);
8. stage timing — stage_runs of the run.

Pictures are matplotlib PNGs inlined as base64 ``data:`` URIs; the page loads nothing else (no
script, no external stylesheet), so it can be mailed or archived as one file.
"""

from __future__ import annotations

import base64
import dataclasses
import functools
import html
import importlib
import io
import math
import os
import pathlib
from typing import Any, Callable, Optional, Sequence

import jinja2
import markupsafe

from r2lpl import atomic
from r2lpl.storage import catalog as catalog_lib

POLICY_PREFIX = "checkpoint:"
DEFAULT_EXPERT = "log-replay"
# The papers' per-metric columns of Table II: (scores column, header).
METRIC_COLUMNS = (
    ("mean_no_ego_at_fault_collisions", "collisions"),
    ("mean_time_to_collision_within_bound", "TTC"),
    ("mean_drivable_area_compliance", "drivable"),
    ("mean_ego_is_comfortable", "comfort"),
    ("mean_ego_progress_along_expert_route", "progress"),
)
REASON_COLOURS = {"failure": "#d62728", "risk": "#ff7f0e", "conflict": "#1f77b4", None: "#7f7f7f"}
WORST_SCENARIOS = 3
PICTURE_FUNCTIONS = ("mined_state_figure", "rollout_strip_figure")


class ReportError(ValueError):
    """The run cannot be reported (one line naming the run and the fix)."""


# ----------------------------------------------------------------------------- data (SQL only)


def rows(cat: catalog_lib.Catalog, sql: str, **params: Any) -> list[dict]:
    """A query's rows as dicts (every number of the page comes through here)."""
    t = cat.query(sql, params=params or None)
    return t.to_pylist()


@dataclasses.dataclass(frozen=True)
class RunInfo:
    run: str
    config: dict
    rounds_set: str  # the rounds' own scenario set (scores.split)
    expert: str
    variant: str


def run_info(cat: catalog_lib.Catalog, run: str) -> RunInfo:
    config = cat.run_config(run)
    if config is None:
        known = [r["run"] for r in rows(cat, "SELECT run FROM runs ORDER BY run")]
        raise ReportError(f"run {run!r} is not in {cat.path} (runs: {', '.join(known) or 'none'}); "
                          "pass --run with one of them, or --store for another store")
    scen = config.get("scenarios", {})
    if scen.get("path"):
        rounds_set = pathlib.Path(scen["path"]).name or "scenarios"
    else:
        rounds_set = scen.get("split", "") if not scen.get("seed") else f"{scen.get('split')}-s{scen['seed']}"
    rocl = config.get("rocl", {})
    return RunInfo(run, config, rounds_set, rocl.get("expert_planner", DEFAULT_EXPERT), rocl.get("variant", "?"))


def policy_scores(cat, run: str) -> list[dict]:
    return rows(cat, "SELECT round, split, protocol, score, num_scenarios, "
                     + ", ".join(c for c, _ in METRIC_COLUMNS)
                     + " FROM scores WHERE run = $run AND starts_with(planner, $prefix) ORDER BY split, protocol, round",
                run=run, prefix=POLICY_PREFIX)


def expert_scores(cat, run: str, expert: str) -> list[dict]:
    return rows(cat, "SELECT split, protocol, avg(score) AS score FROM scores WHERE run = $run AND planner = $expert "
                     "GROUP BY ALL ORDER BY ALL", run=run, expert=expert)


def data_per_round(cat, run: str) -> list[dict]:
    return rows(cat, """
        WITH m AS (SELECT round, count(*) AS mined, count(DISTINCT scenario_id) AS mined_scenarios
                   FROM mined_frames WHERE run = $run GROUP BY round),
             t AS (SELECT round, count(*) FILTER (NOT discarded) AS targets, count(*) FILTER (discarded) AS discarded
                   FROM targets WHERE run = $run GROUP BY round),
             mem AS (SELECT round, count(*) AS memory FROM memory WHERE run = $run GROUP BY round)
        SELECT round, mined, mined_scenarios, targets, discarded, memory
        FROM m FULL JOIN t USING (round) FULL JOIN mem USING (round) ORDER BY round""", run=run)


def retrieved_by_reason(cat, run: str) -> list[dict]:
    return rows(cat, "SELECT round, primary_reason AS reason, count(*) AS n FROM targets "
                     "WHERE run = $run AND NOT discarded GROUP BY ALL ORDER BY ALL", run=run)


def memory_by_reason(cat, run: str) -> list[dict]:
    return rows(cat, "SELECT round, primary_reason AS reason, count(*) AS n FROM memory WHERE run = $run "
                     "GROUP BY ALL ORDER BY ALL", run=run)


def memory_by_source(cat, run: str) -> list[dict]:
    return rows(cat, "SELECT round, source_round, count(*) AS n FROM memory WHERE run = $run GROUP BY ALL ORDER BY ALL",
                run=run)


def round_diagnostics_rows(cat, run: str) -> list[dict]:
    """The run's rows of the ``round_diagnostics`` view, shares and top-1 in percent (a column a
    store written before it existed lacks reads NULL)."""
    pct = ("teacher_top1_share", "teacher_top10_share",
           *(f"{name}_{figure}_{when}" for name in ("expert", "train", "held_out")
             for figure in ("top1", "pick_in_p", "pick_score") for when in ("before", "after")))
    present = set(cat.query("SELECT * FROM round_diagnostics LIMIT 0").column_names)
    return rows(cat, "SELECT round, kept_targets, distinct_teachers, "
                + ", ".join(f"{f'100 * {c}' if c in present else 'NULL'} AS {c}" for c in pct)
                + ", q_y_entropy, median_positives, der_target_entropy, stored_response_entropy, "
                "expert_pick_distance_m_before, expert_pick_distance_m_after, kept_near, kept_recoverable, kept_far, "
                "discarded_no_valid_anchor, discarded_low_best_score, discarded_class_not_retrieved, held_out_scenarios "
                "FROM round_diagnostics WHERE run = $run ORDER BY round", run=run)


def pick_consistency_rows(cat, run: str) -> list[dict]:
    """The run's rows of the ``pick_consistency`` view (one per round's rollout, which drives
    pi_{r-1}), the switch share and the pick probability in percent."""
    return rows(cat, "SELECT round, policy_round, step_pairs, 100 * pick_switch_share AS pick_switch_share, "
                     "100 * mean_pick_probability AS mean_pick_probability, mean_abs_jerk_mps3, p95_abs_jerk_mps3 "
                     "FROM pick_consistency WHERE run = $run ORDER BY round", run=run)


def backward_transfer_rows(cat, run: str) -> list[dict]:
    return rows(cat, "SELECT round, split, protocol, source_round, num_scenarios, score, score_at_source, "
                     "backward_transfer FROM backward_transfer WHERE run = $run ORDER BY split, protocol, round, "
                     "source_round", run=run)


def compare_runs(cat, run: str, compare: Sequence[str] | None) -> list[str]:
    """The runs of the variants table: ``compare`` (with ``run`` first), else every run sharing
    ``run``'s prefix (its id up to the last '-' or '_', or the whole id). An entry ``RUN@STORE``
    is a run of another store (variants run side by side, one store each: one writer per
    catalog)."""
    if compare:
        return [run, *[r for r in compare if r != run]]
    cut = max(run.rfind("-"), run.rfind("_"))
    prefix = run[:cut + 1] if cut > 0 else run
    found = [r["run"] for r in rows(cat, "SELECT run FROM runs WHERE starts_with(run, $p) ORDER BY run", p=prefix)]
    return [run, *[r for r in found if r != run]]


def run_and_store(entry: str, home: pathlib.Path) -> tuple[str, pathlib.Path]:
    """A variants-table entry, ``RUN`` (of the report's store ``home``) or ``RUN@STORE``."""
    run, at, store = entry.partition("@")
    return run, (pathlib.Path(store).expanduser().resolve() if at else home)


def variant_scores(cat, runs: Sequence[str], split: str, protocol: str = "NR") -> list[dict]:
    """The policy's score per round of each entry of ``runs`` on ``split`` (``run`` = the entry)."""
    out = []
    for entry in runs:
        run, store = run_and_store(entry, cat.root)
        found = rows(cat if store == cat.root else catalog_lib.Catalog(store),
                     "SELECT s.round, s.score, r.config->'rocl'->>'variant' AS variant FROM scores s "
                     "JOIN runs r USING (run) WHERE s.run = $run AND s.split = $split AND s.protocol = $protocol "
                     "AND starts_with(s.planner, $prefix) ORDER BY s.round",
                     run=run, split=split, protocol=protocol, prefix=POLICY_PREFIX)
        out += [{"run": entry, **r} for r in found]
    return out


def worst_scenarios(cat, run: str, split: str, protocol: str = "NR", limit: int = WORST_SCENARIOS) -> list[dict]:
    """The last round's policy's lowest-scoring scenarios (metrics shard '<split>.<protocol>.checkpoint_*')."""
    return rows(cat, """
        WITH last AS (SELECT max(round) AS round FROM metrics WHERE run = $run AND shard LIKE $pattern ESCAPE '!')
        SELECT m.round, m.scenario_id, m.scenario_type, 100 * m.score AS score,
               100 * m.no_ego_at_fault_collisions AS collisions, 100 * m.drivable_area_compliance AS drivable,
               100 * m.ego_progress_along_expert_route AS progress
        FROM metrics m, last WHERE m.run = $run AND m.round = last.round AND m.shard LIKE $pattern ESCAPE '!'
        ORDER BY m.score, m.scenario_id LIMIT $limit""",
                run=run, pattern=f"{split}.{protocol}.checkpoint!_%", limit=limit)


def mcap_drives(cat, run: str) -> list[dict]:
    """The rollouts' MCAP drive logs of the run (the current registration of each file)."""
    return rows(cat, "SELECT round, name AS scenario_id, path FROM artifacts a WHERE run = $run AND stage = 'rollout' "
                     "AND format = 'mcap' AND id = (SELECT max(id) FROM artifacts b WHERE b.path = a.path) "
                     "ORDER BY round, name", run=run)


def drive_links(cat, run: str, link_dir: pathlib.Path | None) -> list[dict]:
    """Per round, (href, scenario id) of each mined scenario's drive (href relative to
    ``link_dir``, the page's folder; a file URI without one)."""
    drives = mcap_drives(cat, run)
    out = []
    for rnd in sorted({d["round"] for d in drives}):
        links = []
        for d in (d for d in drives if d["round"] == rnd):
            target = pathlib.Path(cat.root) / d["path"]
            href = os.path.relpath(target, link_dir) if link_dir is not None else target.resolve().as_uri()
            links.append((pathlib.Path(href).as_posix() if link_dir is not None else href, d["scenario_id"]))
        out.append({"round": rnd, "links": links})
    return out


def stage_timing(cat, run: str) -> list[dict]:
    return rows(cat, "SELECT round, stage, count(*) FILTER (status = 'completed') AS computed, "
                     "count(*) FILTER (status = 'cached') AS reused, count(*) FILTER (status = 'failed') AS failed, "
                     "round(sum(epoch(ended - started)) FILTER (status = 'completed'), 1) AS seconds "
                     "FROM stage_runs WHERE run = $run GROUP BY ALL ORDER BY round, min(id)", run=run)


# ----------------------------------------------------------------------------- pictures


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def png_data_uri(fig) -> str:
    """A matplotlib figure as a base64 PNG ``data:`` URI (the figure is closed)."""
    plt = _pyplot()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def round_curve_figure(policy: list[dict], expert: list[dict]):
    """Fig. 4: score per round, one panel per (split, protocol); the expert's score dashed."""
    plt = _pyplot()
    panels = sorted({(r["split"], r["protocol"]) for r in policy})
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.2), squeeze=False)
    for ax, (split, protocol) in zip(axes[0], panels):
        pts = [(r["round"], r["score"]) for r in policy if (r["split"], r["protocol"]) == (split, protocol)]
        ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-", color="#1f77b4", label="policy")
        for e in expert:
            if (e["split"], e["protocol"]) == (split, protocol):
                ax.axhline(e["score"], ls="--", color="#2ca02c", label="expert (log)")
        ax.set_title(f"{split} · {protocol}")
        ax.set_xlabel("round")
        ax.set_ylabel("score")
        ax.set_xticks(sorted({p[0] for p in pts}))
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    return fig


def _stacked(ax, data: list[dict], group: str, colours: Callable[[Any], str], title: str, label: Callable[[Any], str]):
    rounds = sorted({r["round"] for r in data})
    rank = {g: i for i, g in enumerate(REASON_COLOURS)}  # reasons: failure > risk > conflict
    groups = sorted({r[group] for r in data}, key=lambda g: (rank.get(g, len(rank)), g if isinstance(g, int) else str(g)))
    bottom = [0.0] * len(rounds)
    for g in groups:
        h = [sum(r["n"] for r in data if r["round"] == x and r[group] == g) for x in rounds]
        ax.bar(rounds, h, bottom=bottom, color=colours(g), label=label(g), width=0.7)
        bottom = [b + v for b, v in zip(bottom, h)]
    ax.set_title(title)
    ax.set_xlabel("round")
    ax.set_xticks(rounds)
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)


def data_evolution_figure(retrieved: list[dict], mem_reason: list[dict], mem_source: list[dict]):
    """Fig. 7: retrieved samples by reason per round, memory by reason and by source round."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.4))
    reason_colour = lambda g: REASON_COLOURS.get(g, "#7f7f7f")  # noqa: E731
    _stacked(axes[0], retrieved, "reason", reason_colour, "retrieved targets D_r by reason", str)
    _stacked(axes[1], mem_reason, "reason", reason_colour, "memory M_{r+1} by reason", str)
    cmap = plt.get_cmap("viridis")
    last = max([r["source_round"] for r in mem_source] or [1])
    _stacked(axes[2], mem_source, "source_round", lambda g: cmap((g - 1) / max(1, last - 1) * 0.85),
             "memory M_{r+1} by source round", lambda g: f"from round {g}")
    axes[0].set_ylabel("samples")
    fig.tight_layout()
    return fig


def _png_file_uri(path: pathlib.Path) -> str:
    return "data:image/png;base64," + base64.b64encode(path.read_bytes()).decode("ascii")


def scenario_pictures(cat, run: str, info: RunInfo, worst: list[dict]) -> tuple[list[tuple[str, str]], str | None]:
    """Fig. 5/6-style drawings (`r2lpl.tasks.pictures`) of each worst scenario's latest mined
    state (its ``targets`` row: candidates, target, the policy's choice) and of that round's
    rollout strip, as (caption, data URI); or no pictures and the reason why not."""
    try:
        pictures = importlib.import_module("r2lpl.tasks.pictures")
    except ModuleNotFoundError:
        return [], "r2lpl.tasks.pictures is not there"
    missing = [f for f in PICTURE_FUNCTIONS if not hasattr(pictures, f)]
    if missing:
        return [], f"r2lpl.tasks.pictures has no {', '.join(missing)}"
    import tempfile

    from r2lpl.model import anchors as anchors_lib
    from r2lpl.sim import evaluation, types
    from r2lpl.sim import format as fmt
    from r2lpl.pipeline import config as config_lib

    folder = rows(cat, "SELECT path FROM artifacts WHERE run = $run AND stage = 'scenarios' AND shard = $set "
                       "AND name = 'scenarios' ORDER BY id DESC LIMIT 1", run=run, set=info.rounds_set)
    library = rows(cat, "SELECT path FROM artifacts WHERE run = $run AND stage = 'anchors' ORDER BY id DESC LIMIT 1",
                   run=run)
    if not folder or not library:
        return [], f"run {run!r} has no scenario set {info.rounds_set!r} or anchor library in the catalog"
    full = fmt.read_scenario_set(cat.root / pathlib.PurePosixPath(folder[0]["path"]).parent)[0]
    lib = anchors_lib.load_library(cat.root / library[0]["path"])
    retrieve_cfg = config_lib.section_of("retrieve", info.config.get("retrieve"))
    out = []
    with tempfile.TemporaryDirectory(prefix="r2lpl-report-") as tmp:
        for i, w in enumerate(worst):
            mined = rows(cat, "SELECT * EXCLUDE (path) FROM targets WHERE run = $run AND scenario_id = $sid "
                              "ORDER BY round DESC, discarded, step LIMIT 1", run=run, sid=w["scenario_id"])
            if not mined:
                continue  # never mined: nothing of R² to draw
            row, r = mined[0], mined[0]["round"]
            scenario = full.by_id(w["scenario_id"])
            road_map = evaluation.road_maps_for(types.ScenarioSet([scenario], {scenario.map_id: full.maps[scenario.map_id]}))[scenario.map_id]
            fig5 = pictures.mined_state_figure(row, scenario, road_map, lib, pathlib.Path(tmp) / f"{i}-mined.png",
                                               retrieve_cfg)
            out.append((f"Fig. 5 · {w['scenario_id']}: mined state at step {row['step']} of round {r} "
                        f"({row['state_class']}, {'discarded' if row['discarded'] else 'target kept'})",
                        _png_file_uri(pathlib.Path(fig5))))
            steps = cat.query("SELECT * EXCLUDE (run, round, shard, path) FROM rollout_steps WHERE run = $run AND "
                              "round = $round AND scenario_id = $sid ORDER BY step",
                              params={"run": run, "round": r, "sid": w["scenario_id"]})
            targets = cat.query("SELECT * EXCLUDE (run, round, shard, path) FROM targets WHERE run = $run AND "
                                "round = $round AND scenario_id = $sid ORDER BY step",
                                params={"run": run, "round": r, "sid": w["scenario_id"]})
            fig6 = pictures.rollout_strip_figure(steps, targets, scenario, road_map, pathlib.Path(tmp) / f"{i}-strip.png")
            out.append((f"Fig. 6 · {w['scenario_id']}: round {r} rollout and its mined states "
                        f"(final policy's score {w['score']:.1f})", _png_file_uri(pathlib.Path(fig6))))
    return out, None if out else "none of the worst scenarios was ever mined"


# ----------------------------------------------------------------------------- HTML

TEMPLATE = "report.html"  # r2lpl/pipeline/templates/: the page's markup and stylesheet


def _escape(value: Any) -> markupsafe.Markup:
    """Jinja's finalize: every ``{{ value }}`` escaped as ``html.escape`` does (``&#x27;``, where
    markupsafe writes ``&#39;``), so the page's bytes are those of the f-string page it replaced;
    markup (a macro's output) passes as it is. Autoescape escapes whatever skips this."""
    return value if isinstance(value, markupsafe.Markup) else markupsafe.Markup(html.escape(str(value)))


def _cell(v: Any) -> str:
    """A table cell's text: two decimals for a float, a dash for nothing (NULL, NaN)."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, float):
        return f"{v:.2f}"
    return str(v)


@functools.cache
def _environment() -> jinja2.Environment:
    env = jinja2.Environment(loader=jinja2.PackageLoader("r2lpl.pipeline", "templates"), autoescape=True,
                             finalize=_escape, undefined=jinja2.StrictUndefined, trim_blocks=True,
                             lstrip_blocks=True, keep_trailing_newline=True)
    env.filters["cell"] = _cell
    return env


def round_table_rows(policy: list[dict], split: str, protocol: str) -> list[dict]:
    out, base = [], None
    for r in policy:
        if (r["split"], r["protocol"]) != (split, protocol):
            continue
        base = r["score"] if base is None else base
        out.append({"round": r["round"], "score": r["score"], "delta": r["score"] - base,
                    **{h: 100 * r[c] for c, h in METRIC_COLUMNS}, "n": r["num_scenarios"]})
    return out


def variants_rows(scores: list[dict], runs: Sequence[str]) -> tuple[list[dict], list[int]]:
    rounds = sorted({r["round"] for r in scores})
    out = []
    for run in runs:
        mine = {r["round"]: r for r in scores if r["run"] == run}
        if not mine:
            continue
        row = {"run": run, "variant": next(iter(mine.values()))["variant"],
               **{f"r{k}": mine[k]["score"] if k in mine else None for k in rounds}}
        done = [mine[k]["score"] for k in rounds if k in mine and k > 0]
        row["best"], row["last"] = (max(done), done[-1]) if done else (None, None)
        out.append(row)
    return out, rounds


def build_report(store: str | pathlib.Path, run: str, compare: Sequence[str] | None = None,
                 link_dir: pathlib.Path | None = None) -> str:
    """The report page of ``run`` as one HTML string (the template's sections, in order; file
    links relative to ``link_dir``)."""
    cat = catalog_lib.Catalog(store)
    info = run_info(cat, run)
    policy = policy_scores(cat, run)
    expert = expert_scores(cat, run, info.expert)
    expert_of = {(e["split"], e["protocol"]): e["score"] for e in expert}
    retrieved, mem_reason, mem_source = retrieved_by_reason(cat, run), memory_by_reason(cat, run), memory_by_source(cat, run)
    runs = compare_runs(cat, run, compare)
    vrows, vrounds = variants_rows(variant_scores(cat, runs, info.rounds_set), runs)
    worst = worst_scenarios(cat, run, info.rounds_set)
    pictures, why = scenario_pictures(cat, run, info, worst) if worst else ([], None)
    return _environment().get_template(TEMPLATE).render(
        run=run, variant=info.variant, preset=info.config.get("preset"), rounds_set=info.rounds_set,
        expert=info.expert, store=cat.root,
        round_curve=png_data_uri(round_curve_figure(policy, expert)) if policy else None,
        round_columns=[("round", "round"), ("score", "score"), ("delta", "Δ base")]
        + [(h, h) for _, h in METRIC_COLUMNS] + [("n", "scenarios")],
        round_tables=[{"split": split, "protocol": protocol, "expert": expert_of.get((split, protocol)),
                       "rows": round_table_rows(policy, split, protocol)}
                      for split, protocol in sorted({(r["split"], r["protocol"]) for r in policy})],
        data_rows=data_per_round(cat, run),
        evolution=(png_data_uri(data_evolution_figure(retrieved, mem_reason, mem_source))
                   if retrieved or mem_reason else None),
        diagnostics_rows=round_diagnostics_rows(cat, run),
        consistency_rows=pick_consistency_rows(cat, run),
        backward_rows=backward_transfer_rows(cat, run),
        runs=", ".join(runs), expert_nr=expert_of.get((info.rounds_set, "NR")), variant_rows=vrows,
        variant_columns=[("run", "run"), ("variant", "variant")]
        + [(f"r{k}", "base" if k == 0 else f"round {k}") for k in vrounds] + [("best", "best"), ("last", "last")],
        worst_rows=worst, pictures=pictures, pictures_missing=why, drives=drive_links(cat, run, link_dir),
        timing_rows=stage_timing(cat, run))


def write_report(store: str | pathlib.Path, run: str, out: str | pathlib.Path,
                 compare: Optional[Sequence[str]] = None) -> pathlib.Path:
    """Write the page atomically; returns its path."""
    out = pathlib.Path(out)
    return atomic.write_text(out, build_report(store, run, compare, link_dir=out.resolve().parent))

