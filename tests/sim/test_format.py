"""Scenario-set reading, writing and every FORMAT.md validation rule."""

from __future__ import annotations

import pathlib

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from r2lpl.sim import format as fmt
from r2lpl.sim import types

from scenes import straight_set


@pytest.fixture()
def written(tmp_path: pathlib.Path) -> pathlib.Path:
    out = tmp_path / "set"
    fmt.write_scenario_set(straight_set(), out)
    return out


def _rewrite(folder: pathlib.Path, name: str, edit) -> None:
    """Apply `edit` to one table and write it back with the format key kept."""
    path = folder / name
    table = pq.read_table(path)
    table = edit(table)
    meta = dict(table.schema.metadata or {})
    meta.setdefault(fmt.FORMAT_KEY, fmt.FORMAT_VALUE)
    pq.write_table(table.replace_schema_metadata(meta), path)


def _set_column(table: pa.Table, name: str, values) -> pa.Table:
    i = table.column_names.index(name)
    return table.set_column(i, pa.field(name, table.schema.field(name).type), pa.array(values, table.schema.field(name).type))


def test_round_trip_reproduces_every_array(written: pathlib.Path) -> None:
    original = straight_set()
    back, skipped = fmt.read_scenario_set(written)
    assert skipped == []
    assert [s.scenario_id for s in back.scenarios] == [s.scenario_id for s in original.scenarios]
    for a, b in zip(original.scenarios, back.scenarios):
        assert b.track_ids == a.track_ids and b.route_lane_ids == a.route_lane_ids
        np.testing.assert_array_equal(b.categories, a.categories)
        for f in ("x", "y", "heading", "vx", "vy", "length", "width", "valid"):
            np.testing.assert_array_equal(getattr(b.tracks, f), getattr(a.tracks, f))
        assert b.metadata == a.metadata and b.seed == a.seed
        assert sorted(b.traffic_lights) == sorted(a.traffic_lights)
        for k in a.traffic_lights:
            np.testing.assert_array_equal(b.traffic_lights[k], a.traffic_lights[k])
    lanes = {l.lane_id: l for l in back.maps["straight"].lanes}
    np.testing.assert_array_equal(lanes["lane0"].centerline,
                                  original.maps["straight"].lanes[0].centerline)
    assert lanes["lane0"].left_neighbor == "lane1"


def test_writing_twice_gives_byte_identical_files(tmp_path: pathlib.Path) -> None:
    fmt.write_scenario_set(straight_set(), tmp_path / "a")
    fmt.write_scenario_set(straight_set(), tmp_path / "b")
    for name in fmt.FILES:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name


def test_every_file_carries_the_format_key(written: pathlib.Path) -> None:
    for name in fmt.FILES:
        assert pq.read_schema(written / name).metadata[fmt.FORMAT_KEY] == b"scenario-set/1"


def test_missing_file_is_refused_naming_it(written: pathlib.Path) -> None:
    (written / "tracks.parquet").unlink()
    with pytest.raises(fmt.ScenarioFormatError, match=r"tracks\.parquet.*missing file"):
        fmt.read_scenario_set(written)


def test_traffic_lights_file_is_optional(written: pathlib.Path) -> None:
    (written / "traffic_lights.parquet").unlink()
    back, _ = fmt.read_scenario_set(written)
    assert all(not s.traffic_lights for s in back.scenarios)


def test_missing_column_is_refused_naming_it(written: pathlib.Path) -> None:
    _rewrite(written, "tracks.parquet", lambda t: t.drop(["heading"]))
    with pytest.raises(fmt.ScenarioFormatError, match=r"tracks\.parquet: field 'heading': missing column"):
        fmt.read_scenario_set(written)


def test_wrong_column_type_is_refused(written: pathlib.Path) -> None:
    _rewrite(written, "scenarios.parquet",
             lambda t: t.set_column(t.column_names.index("dt"), "dt",
                                    pa.array(["0.1"] * t.num_rows)))
    with pytest.raises(fmt.ScenarioFormatError, match=r"scenarios\.parquet: field 'dt': wrong type"):
        fmt.read_scenario_set(written)


def test_duplicate_scenario_ids_are_refused(written: pathlib.Path) -> None:
    _rewrite(written, "scenarios.parquet", lambda t: _set_column(t, "scenario_id", ["s0", "s0"]))
    with pytest.raises(fmt.ScenarioFormatError, match=r"scenario 's0': field 'scenario_id': duplicate"):
        fmt.read_scenario_set(written)


def test_duplicate_lane_ids_are_refused(written: pathlib.Path) -> None:
    _rewrite(written, "lanes.parquet", lambda t: _set_column(t, "lane_id", ["lane0"] * t.num_rows))
    with pytest.raises(fmt.ScenarioFormatError, match=r"lanes\.parquet: field 'lane_id': duplicate id"):
        fmt.read_scenario_set(written)


def test_nan_coordinate_is_refused_naming_scenario_and_track(written: pathlib.Path) -> None:
    def edit(t: pa.Table) -> pa.Table:
        x = t.column("x").to_numpy().copy()
        rows = np.flatnonzero((t.column("scenario_id").to_numpy(zero_copy_only=False) == "s1")
                              & (t.column("track_id").to_numpy(zero_copy_only=False) == "obj1"))
        x[rows[5]] = np.nan
        return _set_column(t, "x", x)
    _rewrite(written, "tracks.parquet", edit)
    with pytest.raises(fmt.ScenarioFormatError,
                       match=r"tracks\.parquet: scenario 's1': field 'x': track 'obj1': NaN"):
        fmt.read_scenario_set(written)


def test_infinite_lane_coordinate_is_refused(written: pathlib.Path) -> None:
    def edit(t: pa.Table) -> pa.Table:
        rows = t.to_pylist()
        rows[0]["centerline"][1]["y"] = float("inf")
        return pa.Table.from_pylist(rows, schema=t.schema)
    _rewrite(written, "lanes.parquet", edit)
    with pytest.raises(fmt.ScenarioFormatError, match=r"field 'centerline'.*infinite"):
        fmt.read_scenario_set(written)


def test_ego_not_valid_at_every_step_is_refused(written: pathlib.Path) -> None:
    def edit(t: pa.Table) -> pa.Table:
        keep = ~((t.column("scenario_id").to_numpy(zero_copy_only=False) == "s0")
                 & (t.column("track_id").to_numpy(zero_copy_only=False) == "ego")
                 & (t.column("step").to_numpy() == 42))
        return t.filter(pa.array(keep))
    _rewrite(written, "tracks.parquet", edit)
    with pytest.raises(fmt.ScenarioFormatError,
                       match=r"scenario 's0': field 'valid': ego track 'ego' is not valid at step 42"):
        fmt.read_scenario_set(written)


def test_route_lane_missing_from_map_is_refused(written: pathlib.Path) -> None:
    _rewrite(written, "scenarios.parquet",
             lambda t: _set_column(t, "route_lane_ids", [["lane0", "nowhere"], ["lane0"]]))
    with pytest.raises(fmt.ScenarioFormatError,
                       match=r"scenario 's0': field 'route_lane_ids': lane 'nowhere' is not in map"):
        fmt.read_scenario_set(written)


@pytest.mark.parametrize("current", [-1, 170, 500])
def test_current_step_outside_the_scenario_is_refused(written: pathlib.Path, current: int) -> None:
    _rewrite(written, "scenarios.parquet", lambda t: _set_column(t, "current_step", [current, 20]))
    with pytest.raises(fmt.ScenarioFormatError, match=r"scenario 's0': field 'current_step'"):
        fmt.read_scenario_set(written)


def test_higher_major_format_version_is_refused(written: pathlib.Path) -> None:
    path = written / "lanes.parquet"
    t = pq.read_table(path)
    pq.write_table(t.replace_schema_metadata({fmt.FORMAT_KEY: b"scenario-set/2"}), path)
    with pytest.raises(fmt.ScenarioFormatError, match=r"version 2 is newer"):
        fmt.read_scenario_set(written)


def test_unknown_extra_columns_are_kept_and_ignored(written: pathlib.Path) -> None:
    _rewrite(written, "scenarios.parquet",
             lambda t: t.append_column("weather", pa.array(["rain", "sun"])))
    back, _ = fmt.read_scenario_set(written)
    assert back.by_id("s0").extra == {"weather": "rain"}


def test_skip_invalid_skips_with_a_reason_and_keeps_the_rest(written: pathlib.Path) -> None:
    _rewrite(written, "scenarios.parquet",
             lambda t: _set_column(t, "route_lane_ids", [["lane0"], ["ghost"]]))
    back, skipped = fmt.read_scenario_set(written, skip_invalid=True)
    assert [s.scenario_id for s in back.scenarios] == ["s0"]
    assert len(skipped) == 1 and "'s1'" in skipped[0] and "ghost" in skipped[0]


def test_unknown_category_is_refused(written: pathlib.Path) -> None:
    def edit(t: pa.Table) -> pa.Table:
        c = t.column("category").to_numpy(zero_copy_only=False).copy()
        c[c == "vehicle"] = "spaceship"
        return _set_column(t, "category", c.tolist())
    _rewrite(written, "tracks.parquet", edit)
    with pytest.raises(fmt.ScenarioFormatError, match=r"field 'category'.*'spaceship'"):
        fmt.read_scenario_set(written)


def test_invalid_track_rows_are_ignored(written: pathlib.Path) -> None:
    def edit(t: pa.Table) -> pa.Table:
        v = t.column("valid").to_numpy().copy()
        x = t.column("x").to_numpy().copy()
        obj = t.column("track_id").to_numpy(zero_copy_only=False) == "obj1"
        v[obj] = False
        x[obj] = np.nan  # ignored: the row is not valid
        return _set_column(_set_column(t, "valid", v), "x", x)
    _rewrite(written, "tracks.parquet", edit)
    back, _ = fmt.read_scenario_set(written)
    assert back.by_id("s0").track_ids == ["ego"]
    assert types.ObjectCategory(back.by_id("s0").categories[0]) == types.ObjectCategory.EGO
