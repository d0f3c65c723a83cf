"""What every real-data importer shares (FORMAT.md): the 10 Hz grid, ``SourceError`` (a bad
source: one line naming the file, the record and the field), ids and categories, and
`run_importer` (every unit under each source, one "PATH: reason" per rejected one).

The importers' geometry is in two modules beside this one: `lanes` (a source map's lanes:
polylines, lane graph and neighbours, the ego's route) and `tracks` (tracks on the grid and
the scenario they make). Units: metres, seconds, radians.
"""

from __future__ import annotations

import pathlib
import re
from typing import Callable, Iterable

import numpy as np

from r2lpl.sim import types

DT_S = 0.1  # [s] every scenario we make is on this grid


class SourceError(ValueError):
    """A source file that cannot be imported: names the file, the record and the field."""

    def __init__(self, path: pathlib.Path | str, problem: str, record: str | None = None,
                 field: str | None = None):
        parts = [str(path)]
        if record is not None:
            parts.append(str(record))
        if field is not None:
            parts.append(f"field {field!r}")
        super().__init__(": ".join(parts + [problem]))


# ------------------------------------------------------------------ ids and categories
_ID_BAD_CHARS = re.compile(r"[^A-Za-z0-9._\-]+")


def sanitize_id(raw: object) -> str:
    """A stable id made only of ``[A-Za-z0-9._-]`` (other runs become ``_``)."""
    out = _ID_BAD_CHARS.sub("_", str(raw).strip()).strip("_")
    return out or "unnamed"


def map_category(raw: str, table: dict[str, types.ObjectCategory]) -> types.ObjectCategory:
    """Look ``raw`` up case-insensitively; unknown kinds are generic (static) objects."""
    return table.get(str(raw).upper(), types.ObjectCategory.GENERIC_OBJECT)


def require_finite(path, values: np.ndarray, record_of: Callable[[int], str], field: str) -> None:
    """Raise a SourceError naming the first row of ``values`` (K, ...) that is NaN/inf."""
    bad = ~np.isfinite(np.asarray(values, dtype=np.float64).reshape(len(values), -1)).all(axis=1)
    if bad.any():
        raise SourceError(path, "NaN or infinite value", record_of(int(np.argmax(bad))), field)


def run_importer(sources: Iterable[pathlib.Path], find_units: Callable[[pathlib.Path], list[pathlib.Path]],
                 import_unit: Callable[[pathlib.Path], tuple[types.Scenario, types.MapData]],
                 what: str) -> tuple[types.ScenarioSet, list[str]]:
    """Import every unit found under each source; one "PATH: reason" per rejected unit."""
    scenarios, maps, rejected = [], {}, []
    for src in map(pathlib.Path, sources):
        if not src.exists():
            rejected.append(f"{src}: does not exist")
            continue
        units = find_units(src)
        if not units:
            rejected.append(f"{src}: no {what} found here")
        for unit in units:
            try:
                scenario, map_data = import_unit(unit)
            except SourceError as exc:
                rejected.append(str(exc))
                continue
            except (OSError, ValueError, KeyError, TypeError, IndexError, AttributeError) as exc:
                rejected.append(f"{unit}: cannot be read ({type(exc).__name__}: {exc})")
                continue
            if any(s.scenario_id == scenario.scenario_id for s in scenarios):
                rejected.append(f"{unit}: scenario {scenario.scenario_id!r} was already imported "
                                "from another source")
                continue
            scenarios.append(scenario)
            maps[map_data.map_id] = map_data
    return types.ScenarioSet(scenarios=scenarios, maps=maps), rejected
