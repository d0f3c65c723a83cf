"""Where the real recorded logs live (../shared/data/real beside the repository)."""

import pathlib

REAL_DATA = pathlib.Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "real"
