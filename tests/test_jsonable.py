"""JSON-ready values (r2lpl/jsonable.py): NaN and infinity as null; the bytes of both writers
that use it (the catalog's `r2lpl sql --json/--csv`, pretraining's report) as before."""

from __future__ import annotations

import csv
import datetime
import decimal
import io
import json
import math

import numpy as np
import pyarrow as pa

from r2lpl import jsonable
from r2lpl.model import train
from r2lpl.storage import sql as sql_lib


def _old_train_clean(x):  # model/train.py: write_report's cleaner before the helper
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _old_train_clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_old_train_clean(v) for v in x]
    return x


def _old_plain(value):  # storage/catalog.py: _plain before the helper
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    if isinstance(value, (list, tuple)):
        return [_old_plain(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _old_plain(v) for k, v in value.items()}
    if isinstance(value, (datetime.datetime, datetime.date, datetime.time)):
        return value.isoformat()
    return str(value)


FIGURES = {"val_loss": float("nan"), "lr": 5e-4, "n": 3, "ok": True, "none": None, "name": "x",
           "history": [{"epoch": 1, "val_top1": float("inf")}, {"epoch": 2, "val_top1": -float("inf")}],
           "pair": (1.0, np.float64("nan"), np.float64(0.25)), "nested": {"a": [[float("nan"), 1e-5]]}}


def test_non_finite_floats_become_null_and_the_rest_is_kept() -> None:
    out = jsonable.nan_to_null(FIGURES)
    assert out["val_loss"] is None and out["history"][0]["val_top1"] is None and out["pair"][1] is None
    assert out["pair"] == [1.0, None, 0.25] and out["nested"] == {"a": [[None, 1e-5]]}
    assert json.dumps(out, allow_nan=False)  # strict JSON


def test_the_pretraining_report_is_byte_identical_to_the_old_cleaner(tmp_path) -> None:
    path = train.write_report(FIGURES, tmp_path / "report.json")
    assert path.read_text() == json.dumps(_old_train_clean(FIGURES), indent=2, sort_keys=True) + "\n"


def test_sql_json_and_csv_are_byte_identical_to_the_old_cleaner() -> None:
    t = pa.table({
        "x": [1.5, float("nan"), float("inf"), None], "i": [1, 2, None, 4],
        "s": ["a", None, "c,d", 'e"'], "b": [True, False, None, True],
        "when": [datetime.datetime(2026, 1, 2, 3, 4, 5, tzinfo=datetime.timezone.utc), None, None, None],
        "day": [datetime.date(2026, 1, 2), None, None, None],
        "xs": [[1.0, float("nan")], [], None, [2.5]],
        "st": [{"p": float("-inf"), "q": "z"}, None, {"p": 1.0, "q": None}, {"p": 2.0, "q": "w"}],
        "m": pa.array([[("k", 1.0)], None, [], [("k", float("nan"))]], pa.map_(pa.string(), pa.float64())),
        "dec": pa.array([decimal.Decimal("1.25"), None, None, None], pa.decimal128(5, 2)),
    })
    names = t.column_names
    rows = list(zip(*(col.to_pylist() for col in t.columns)))
    assert sql_lib.to_json(t) == json.dumps([{k: _old_plain(v) for k, v in zip(names, r)} for r in rows])
    lines = sql_lib.to_csv(t).splitlines()
    assert lines[0] == ",".join(names) and len(lines) == 1 + len(rows)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(names)
    for r in rows:
        w.writerow(["" if v is None else json.dumps(_old_plain(v)) if isinstance(v, (list, dict)) else _old_plain(v)
                    for v in r])
    assert sql_lib.to_csv(t) == buf.getvalue()
