"""Test-wide setup: make tests/<package>/ helper modules importable by plain name."""

import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parent
for sub in ("sim", "model", "storage", "tasks", "pipeline", ""):
    sys.path.insert(0, str(ROOT / sub))

from real_data import REAL_DATA  # noqa: E402,F401  (kept for old imports)
