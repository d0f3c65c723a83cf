"""Test-wide setup: make tests/<package>/ helper modules importable by plain name."""

import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parent
for sub in ("sim", "pipeline", ""):
    sys.path.insert(0, str(ROOT / sub))

REAL_DATA = ROOT.parent.parent / "shared" / "data" / "real"
