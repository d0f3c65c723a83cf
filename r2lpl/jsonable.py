"""JSON-ready values, for every layer: JSON has no NaN or infinity, so they are written as null.

``json.dumps`` would write the non-standard tokens ``NaN`` and ``Infinity``, which strict readers
(browsers' ``JSON.parse``, DuckDB's JSON type, jq) refuse.
"""

from __future__ import annotations

import math
from typing import Any, Callable


def _same(value: Any) -> Any:
    return value


def nan_to_null(value: Any, leaf: Callable[[Any], Any] = _same) -> Any:
    """``value`` with every non-finite float replaced by None, through dicts (keys kept), lists and
    tuples (as lists); every other value goes through ``leaf`` (default: kept as it is)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: nan_to_null(v, leaf) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [nan_to_null(v, leaf) for v in value]
    return leaf(value)
