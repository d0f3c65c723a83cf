"""The report page: built from catalog SQL over a store of schema-conformant FAKE rows (a test
fixture, not pipeline output), checked as HTML, and opened in a real headless browser when one
is installed (every <img> must decode)."""

from __future__ import annotations

import base64
import re
import shutil
import subprocess

import pyarrow as pa
import pytest
from typer.testing import CliRunner

from r2lpl.pipeline import cli, report
from r2lpl.storage import catalog as catalog_lib
from r2lpl.storage import schemas
from r2lpl.storage import store as store_lib
from r2lpl.tasks import evaluate_stage as evaluate_tasks

SPLIT = "synth-hard"
REASONS = ("failure", "risk", "conflict")
BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


def fake_table(table: str, n: int, **columns) -> pa.Table:
    """``n`` rows of ``table``: the given columns, every other column a neutral value of its type."""
    schema = schemas.SCHEMAS[table]
    data = {}
    for f in schema:
        if f.name in columns:
            v = columns[f.name]
            data[f.name] = v if isinstance(v, list) else [v] * n
        elif pa.types.is_list(f.type):
            data[f.name] = [[]] * n
        elif pa.types.is_string(f.type):
            data[f.name] = ["x"] * n
        elif pa.types.is_boolean(f.type):
            data[f.name] = [False] * n
        else:
            data[f.name] = [1] * n if pa.types.is_integer(f.type) else [1.0] * n
    return schemas.conform(table, pa.table({k: pa.array(v) for k, v in data.items()}))


def write(st, cat, run, round_, stage, table, data, shard=None) -> None:
    rel = st.artifact_path(run, round_, stage, table, shard=shard)
    cat.register_artifact(run, round_, stage, shard, table, st.write_parquet(rel, data), "parquet", "fake", "test")


def fake_run(root, run: str, variant: str, gain: float, rounds: int = 3) -> None:
    """A run of ``rounds`` rounds: scores rising by ``gain``, targets, memory, mined frames, backward transfer."""
    st, cat = store_lib.Store(root), catalog_lib.Catalog(root)
    cat.register_run(run, {"preset": "demo", "scenarios": {"split": SPLIT, "seed": 0},
                           "rocl": {"variant": variant, "expert_planner": "log-replay"}})
    for r in range(rounds + 1):
        planner = f"checkpoint:/store/{run}/round={r}/train/checkpoint.pt"
        rows = []
        for protocol in ("NR", "R"):
            score = 50.0 + gain * r - (3.0 if protocol == "R" else 0.0)
            rows.append({"split": SPLIT, "protocol": protocol, "planner": planner, "role": "policy", "num_scenarios": 14,
                         "score": score, **{f"mean_{m}": score / 100 for m in schemas.METRIC_NAMES}})
            if r == 0:
                rows.append({"split": SPLIT, "protocol": protocol, "planner": "log-replay", "role": "reference",
                             "num_scenarios": 14,
                             "score": 90.0, **{f"mean_{m}": 0.9 for m in schemas.METRIC_NAMES}})
            tag = evaluate_tasks.EvalCase(planner=planner, controller="lqr", agents="log" if protocol == "NR" else "idm",
                                          batch_size=1).tag
            write(st, cat, run, r, "evaluate", "metrics",
                  fake_table("metrics", 4, scenario_id=[f"s{i}" for i in range(4)], scenario_type="stop",
                             score=[0.1 * i + 0.05 * r for i in range(4)]), shard=f"{SPLIT}.{tag}")
        write(st, cat, run, r, "evaluate", "scores", schemas.conform("scores", pa.Table.from_pylist(rows)), shard=SPLIT)
        if r == 0:
            continue
        n = 6 + r
        write(st, cat, run, r, "mine", "mined_frames",
              fake_table("mined_frames", n, scenario_id=[f"s{i % 4}" for i in range(n)],
                         primary_reason=[REASONS[i % 3] for i in range(n)]))
        write(st, cat, run, r, "retrieve", "targets",
              fake_table("targets", n, primary_reason=[REASONS[i % 3] for i in range(n)],
                         discarded=[i == 0 for i in range(n)], state_class="near"), shard="000")
        # the rollout: one scenario, 4 planned steps, the pick switching once, accel 0, 0.5, 0.5, 0.5 m/s^2
        state = lambda a: [0.0, 0.0, 0.0, 5.0, a, 0.0, 0.0]  # noqa: E731
        write(st, cat, run, r, "rollout", "rollout_steps",
              fake_table("rollout_steps", 4, scenario_id="s0", step=[0, 1, 2, 3], time_s=[0.0, 0.1, 0.2, 0.3],
                         anchor_index=[7, 7, 9, 9], anchor_probability=0.25,
                         ego_state=[state(0.0), state(0.5), state(0.5), state(0.5)]), shard="000")
        write(st, cat, run, r, "train", "train_diagnostics",
              fake_table("train_diagnostics", 1, expert_top1_before=0.4 - 0.1 * r, expert_top1_after=0.375 - 0.1 * r))
        m = 5 * r
        write(st, cat, run, r, "memory", "memory",
              fake_table("memory", m, primary_reason=[REASONS[i % 3] for i in range(m)],
                         source_round=[1 + i % r for i in range(m)]))
        bt = [{"split": SPLIT, "protocol": "NR", "planner": planner, "source_round": s, "num_scenarios": 3,
               "score": 60.0, "score_at_source": 62.5, "backward_transfer": -2.5} for s in range(1, r)]
        write(st, cat, run, r, "evaluate", "backward_transfer",
              schemas.conform("backward_transfer", pa.Table.from_pylist(bt, schema=schemas.BACKWARD_TRANSFER)),
              shard=SPLIT)
        cat.stage_started(run, r, "rollout", f"k{r}")
        cat.stage_finished(run, r, "rollout", f"k{r}", "completed")


@pytest.fixture(scope="module")
def fake_store(tmp_path_factory):
    root = tmp_path_factory.mktemp("fake-store")
    fake_run(root, "cmp-r2lpl", "r2lpl", gain=8.0)
    fake_run(root, "cmp-r2-sft", "r2-sft", gain=5.0)
    fake_run(root, "other", "r2lpl", gain=1.0, rounds=1)
    return root


def test_report_is_one_self_contained_page_of_catalog_numbers(fake_store, tmp_path) -> None:
    out = report.write_report(fake_store, "cmp-r2lpl", tmp_path / "report.html")
    page = out.read_text()
    assert "<script" not in page and not re.search(r'(src|href)="(?!data:)', page)  # nothing to fetch
    images = re.findall(r'<img src="data:image/png;base64,([^"]+)"', page)
    assert len(images) == 2  # round curve, data evolution
    assert all(base64.b64decode(i)[:8] == b"\x89PNG\r\n\x1a\n" for i in images)
    # Table II: round 3 of NR = 50 + 3 x 8, delta 24; the metric columns in percent
    assert "<td>74.00</td><td>24.00</td>" in page
    # backward transfer rows of rounds 2 and 3; variants: both runs of the prefix, not "other"
    assert page.count("<td>-2.50</td>") == 3
    assert "cmp-r2-sft" in page and "r2-sft" in page and ">other<" not in page
    assert "Pictures missing" in page or "<figure>" in page
    # round diagnostics (the round_diagnostics view): round 1's expert-state top-1 in percent, before/after
    assert "4. Round diagnostics" in page and "<td>30.00</td><td>27.50</td>" in page
    # pick consistency (the pick_consistency view): per round, 3 step pairs, 1 switch (33.33 %),
    # pick p 25 %, |jerk| 5, 0, 0 m/s^3 (mean 1.67)
    assert "<td>3</td><td>33.33</td><td>25.00</td><td>1.67</td>" in page


HOSTILE_RUN = "<script>alert('run')</script>"
HOSTILE_SCENARIO = "<script>alert(\"scenario\")</script>"


def hostile_run(root) -> None:
    """Ids and config values a user controls, as markup: a run id (the runs table takes any), a
    scenario id (it comes from the scenario files), the variant and preset (from the config)."""
    st, cat = store_lib.Store(root), catalog_lib.Catalog(root)
    config = {"preset": "<b>tiny</b>", "scenarios": {"split": SPLIT, "seed": 0},
              "rocl": {"variant": "<img src=x onerror=alert(1)>", "expert_planner": "log-replay"}}
    cat.register_run(HOSTILE_RUN, config)
    cat.register_run("evil", config)
    planner = "checkpoint:/store/evil/round=1/train/checkpoint.pt"
    tag = evaluate_tasks.EvalCase(planner=planner, controller="lqr", agents="log", batch_size=1).tag
    write(st, cat, "evil", 1, "evaluate", "metrics",
          fake_table("metrics", 2, scenario_id=[HOSTILE_SCENARIO, "s1"], scenario_type="<i>stop</i>",
                     score=[0.1, 0.2]), shard=f"{SPLIT}.{tag}")
    write(st, cat, "evil", 1, "evaluate", "scores", schemas.conform("scores", pa.Table.from_pylist(
        [{"split": SPLIT, "protocol": "NR", "planner": planner, "role": "policy", "num_scenarios": 2, "score": 15.0,
          **{f"mean_{m}": 0.15 for m in schemas.METRIC_NAMES}}])), shard=SPLIT)


def test_ids_and_config_values_come_out_escaped(tmp_path) -> None:
    hostile_run(tmp_path)
    pages = [report.build_report(tmp_path, "evil", compare=[HOSTILE_RUN]), report.build_report(tmp_path, HOSTILE_RUN)]
    for page in pages:
        assert "<script" not in page and "<img src=x" not in page and "<b>tiny" not in page and "<i>stop" not in page
    evil, by_id = pages
    assert "&lt;script&gt;alert(&quot;scenario&quot;)&lt;/script&gt;" in evil  # worst-scenarios table
    assert "runs: evil, &lt;script&gt;alert(&#x27;run&#x27;)&lt;/script&gt;" in evil  # variants note
    assert "&lt;img src=x onerror=alert(1)&gt;" in evil and "preset &lt;b&gt;tiny&lt;/b&gt;" in evil
    assert "<title>R²LPL report · &lt;script&gt;alert(&#x27;run&#x27;)&lt;/script&gt;</title>" in by_id
    assert "<h1>R²LPL run <code>&lt;script&gt;alert(&#x27;run&#x27;)&lt;/script&gt;</code></h1>" in by_id


def test_variants_come_from_compare_or_the_prefix(fake_store) -> None:
    cat = catalog_lib.Catalog(fake_store)
    assert report.compare_runs(cat, "cmp-r2lpl", None) == ["cmp-r2lpl", "cmp-r2-sft"]
    assert report.compare_runs(cat, "cmp-r2lpl", ["other"]) == ["cmp-r2lpl", "other"]
    rows, rounds = report.variants_rows(report.variant_scores(cat, ["cmp-r2lpl", "cmp-r2-sft"], SPLIT), ["cmp-r2lpl", "cmp-r2-sft"])
    assert rounds == [0, 1, 2, 3] and [r["last"] for r in rows] == [74.0, 65.0]


def test_variants_of_other_stores_join_the_table_as_run_at_store(fake_store, tmp_path) -> None:
    # variants run side by side keep a store each (one writer per catalog)
    elsewhere = tmp_path / "store-road"
    fake_run(elsewhere, "cmp-road-sft", "road-sft", gain=2.0, rounds=2)
    entry = f"cmp-road-sft@{elsewhere}"
    runs = report.compare_runs(catalog_lib.Catalog(fake_store), "cmp-r2lpl", [entry])
    rows, rounds = report.variants_rows(report.variant_scores(catalog_lib.Catalog(fake_store), runs, SPLIT), runs)
    assert [(r["run"], r["variant"], r["last"]) for r in rows] == [("cmp-r2lpl", "r2lpl", 74.0),
                                                                   (entry, "road-sft", 54.0)]
    page = report.build_report(fake_store, "cmp-r2lpl", [entry])
    assert "road-sft" in page and "<td>54.00</td>" in page
    with pytest.raises(catalog_lib.CatalogError, match="no catalog"):
        report.variant_scores(catalog_lib.Catalog(fake_store), [f"x@{tmp_path / 'nothing'}"], SPLIT)


def test_cli_report_and_an_unknown_run(fake_store, tmp_path) -> None:
    res = CliRunner().invoke(cli.app, ["report", "--run", "cmp-r2lpl", "--store", str(fake_store),
                                       "--out", str(tmp_path / "r.html"), "--compare", "other"])
    assert res.exit_code == 0, res.output
    assert "other" in (tmp_path / "r.html").read_text()
    bad = CliRunner().invoke(cli.app, ["report", "--run", "nope", "--store", str(fake_store), "--out", str(tmp_path / "x.html")])
    assert bad.exit_code == 2 and "nope" in bad.output and "Traceback" not in bad.output


_CHECK_IMAGES = """<script>
window.addEventListener("load", () => {
  const imgs = [...document.images];
  document.body.setAttribute("data-images", imgs.length);
  document.body.setAttribute("data-decoded", imgs.filter(i => i.complete && i.naturalWidth > 0).length);
});
</script>"""


def browser() -> str | None:
    return next((shutil.which(b) for b in BROWSERS if shutil.which(b)), None)


def images_in_browser(page: str, tmp_path) -> tuple[int, int]:
    """(images, decoded images) of an HTML page opened by the headless browser."""
    probe = tmp_path / "probe.html"  # the page plus a probe script (the report itself has none)
    probe.write_text(page.replace("</body>", _CHECK_IMAGES + "</body>"))
    res = subprocess.run([browser(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-extensions",
                          "--no-first-run", f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=5000",
                          "--dump-dom", probe.as_uri()], capture_output=True, text=True, timeout=90)
    assert res.returncode == 0, res.stderr[-2000:]
    found = re.search(r'data-images="(\d+)" data-decoded="(\d+)"', res.stdout)
    assert found, res.stdout[:500]
    return int(found.group(1)), int(found.group(2))


needs_browser = pytest.mark.skipif(browser() is None, reason="no headless browser on PATH (apt-get install chromium)")


@needs_browser
def test_every_image_decodes_in_a_headless_browser(fake_store, tmp_path) -> None:
    page = report.build_report(fake_store, "cmp-r2lpl")
    assert images_in_browser(page, tmp_path) == (2, 2)
    shot = tmp_path / "page.png"
    subprocess.run([browser(), "--headless", "--no-sandbox", "--disable-gpu", f"--user-data-dir={tmp_path / 'profile2'}",
                    "--window-size=1200,2400", f"--screenshot={shot}", (tmp_path / "probe.html").as_uri()],
                   capture_output=True, timeout=90, check=True)
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
