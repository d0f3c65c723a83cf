"""Declared dependencies (pyproject.toml) against what the code imports, both ways: every
third-party module that r2lpl/, bench/ or tests/ imports belongs to a distribution declared for
it (r2lpl/: the dependencies; bench/: those and the `bench` extra; tests/: those and the `test`
extra), and every declared distribution is imported there. A dependency that only arrives with
another package breaks a fresh install the day that package stops bringing it."""

from __future__ import annotations

import ast
import importlib.metadata
import pathlib
import re
import sys
import tomllib

ROOT = pathlib.Path(__file__).resolve().parents[1]
FIRST_PARTY = {"r2lpl"}


def _name(requirement: str) -> str:
    """The normalised distribution name of a requirement string (PEP 503)."""
    return re.sub(r"[-_.]+", "-", re.match(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)", requirement).group(1)).lower()


def _declared() -> tuple[set[str], dict[str, set[str]]]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    extras = {k: {_name(r) for r in v} for k, v in project.get("optional-dependencies", {}).items()}
    return {_name(r) for r in project["dependencies"]}, extras


def _imports(folder: str) -> dict[str, str]:
    """Top-level module of every absolute import under ``folder`` -> one file importing it; the
    folder's own modules (bench/_common, tests' fixtures) and the standard library left out."""
    files = sorted((ROOT / folder).rglob("*.py"))
    # bench scripts and tests import their neighbours by bare name (their folder is on sys.path)
    local = set() if folder in FIRST_PARTY else {p.stem for p in files}
    found: dict[str, str] = {}
    for path in files:
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                modules = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                modules = [node.module]
            else:
                continue
            for m in modules:
                top = m.split(".")[0]
                if top not in sys.stdlib_module_names and top not in FIRST_PARTY | local:
                    found.setdefault(top, str(path.relative_to(ROOT)))
    return found


def _distributions(module: str) -> set[str]:
    return {_name(d) for d in importlib.metadata.packages_distributions().get(module, [])}


def test_every_third_party_import_is_declared_and_every_declared_dependency_is_imported() -> None:
    core, extras = _declared()
    allowed = {"r2lpl": core, "bench": core | extras.get("bench", set()), "tests": core | extras.get("test", set())}
    own = {"r2lpl": core, "bench": extras.get("bench", set()), "tests": extras.get("test", set())}
    undeclared, used = [], set()
    for folder, declared in allowed.items():
        for module, where in sorted(_imports(folder).items()):
            dists = _distributions(module)
            if not dists & declared:
                undeclared.append(f"{where} imports {module} (distribution {', '.join(sorted(dists)) or 'not installed'})"
                                  f", which pyproject.toml does not declare for {folder}/")
            used |= dists & own[folder]
    assert not undeclared, "\n".join(undeclared)
    unused = {f"{d} ({folder})" for folder, declared in own.items() for d in declared - used}
    assert not unused, f"declared in pyproject.toml but imported nowhere: {', '.join(sorted(unused))}"
