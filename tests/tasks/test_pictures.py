"""Pictures of R²: a mined state with its candidates (Fig. 5), a rollout strip (Fig. 6)."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

import r2_fixtures as fx
import test_retrieve as tr
from r2lpl.pipeline import cli
from r2lpl.model import anchors
from r2lpl.sim import format as fmt
from r2lpl.tasks import pictures, r2check, retrieve


@pytest.fixture(scope="module")
def checked(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("pictures")
    sset = fx.blocked_set(1)
    lib = tr.fan_library(10.0)
    res = r2check.r2check(sset.scenarios, fx.road_maps(sset), fx.ScriptedPolicy(lib, tr.KEEP_SPEED))
    out = r2check.write(res, tmp / "r2", lib)
    fmt.write_scenario_set(sset, tmp / "set")
    return tmp, sset, lib, res, out


def _png(path) -> bool:
    return path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000


def test_mined_state_and_rollout_strip_figures_write_pngs(checked) -> None:
    tmp, sset, lib, res, _ = checked
    sc = sset.scenarios[0]
    rm = fx.road_maps(sset)[sc.map_id]
    rows = res.targets.to_pylist()
    kept = next(r for r in rows if not r["discarded"])
    ids, q, y, _ = pictures.candidate_scores(kept, sc, rm, lib)
    top = ids[y.argmax()]
    assert top == kept["target_ids"][0] and y.max() == pytest.approx(kept["best_score"], rel=1e-6)
    assert _png(pictures.mined_state_figure(kept, sc, rm, lib, tmp / "fig5.png"))
    lost = [r for r in rows if r["discarded"]]
    if lost:
        assert _png(pictures.mined_state_figure(lost[0], sc, rm, lib, tmp / "fig5-lost.png"))
    road = dict(kept, mode="road")
    assert _png(pictures.mined_state_figure(road, sc, rm, lib, tmp / "fig5-road.png"))
    assert _png(pictures.rollout_strip_figure(res.steps, res.targets, sc, rm, tmp / "fig6.png"))


def test_render_command_draws_mined_states_and_strips(checked) -> None:
    tmp, sset, lib, res, out = checked
    runner = CliRunner()
    r = runner.invoke(cli.app, ["render", "--mined", str(out), "--scenarios", str(tmp / "set"), "--row", "1",
                                "--out", str(tmp / "cli5.png")])
    assert r.exit_code == 0, r.output
    r = runner.invoke(cli.app, ["render", "--rollout-strip", str(out), "--scenarios", str(tmp / "set"),
                                "--out", str(tmp / "cli6.png")])
    assert r.exit_code == 0, r.output
    assert _png(tmp / "cli5.png") and _png(tmp / "cli6.png")
    r = runner.invoke(cli.app, ["render", "--mined", str(out), "--scenarios", str(tmp / "set"), "--row", "9999",
                                "--out", str(tmp / "x.png")])
    assert r.exit_code == 2 and "rows" in r.output
    assert anchors.load_library(out / "anchors.npz").id == lib.id
    assert retrieve.RetrievalConfig().top_k == 256


def test_render_mined_recomputes_with_the_retrieve_config_of_the_run_that_stored_the_targets(checked, tmp_path) -> None:
    from r2lpl.storage import catalog as catalog_lib

    tmp, _, _, _, out = checked
    assert cli.stored_retrieve_config(out / "targets.parquet") == retrieve.RetrievalConfig()  # not in a store
    catalog_lib.Catalog(tmp_path).register_run("p", {"retrieve": {"plan_weight": 0.25, "classes": ["near"]}})
    inside = tmp_path / "p" / "round=1" / "retrieve"
    inside.mkdir(parents=True)
    (inside / "targets-000.parquet").write_bytes((out / "targets.parquet").read_bytes())
    cfg = cli.stored_retrieve_config(inside / "targets-000.parquet")
    assert cfg.plan_weight == 0.25 and cfg.classes == ("near",) and cfg.top_k == 256
    assert cli.stored_retrieve_config(inside) == cfg  # the folder, as --mined takes it
