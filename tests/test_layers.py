"""The package's floors, read from the source (ast, every import of every module, those inside
functions and ``TYPE_CHECKING`` blocks and ``importlib.import_module("r2lpl....")`` included):
no import runs from a lower layer to a higher one, and no two files import each other, however
long the way round (DESIGN.md: ``pipeline → tasks → {model, sim, storage}``, ``model → sim``)."""

from __future__ import annotations

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGE = "r2lpl"
# What each layer may import of ours; the top-level modules (r2lpl.atomic, r2lpl.configs, ...)
# are the ground floor every layer stands on.
BASE = "base"
MAY_IMPORT = {
    BASE: {BASE},
    "storage": {BASE, "storage"},
    "sim": {BASE, "sim", "storage"},
    "model": {BASE, "sim", "storage", "model"},
    "tasks": {BASE, "sim", "storage", "model", "tasks"},
    "pipeline": {BASE, "sim", "storage", "model", "tasks", "pipeline"},
}


def _modules(root: pathlib.Path = ROOT) -> dict[str, pathlib.Path]:
    out = {}
    for path in sorted((root / PACKAGE).rglob("*.py")):
        parts = path.relative_to(root).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def _imported(name: str, path: pathlib.Path, modules: dict[str, pathlib.Path]) -> set[str]:
    """The modules of ours that module ``name`` imports (a name imported from a package counts as
    its submodule when there is one, else as the package)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    targets: list[str] = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[:len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([base] if base else []))
            targets += [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
        elif (isinstance(node, ast.Call) and getattr(node.func, "attr", None) == "import_module" and node.args
              and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            targets.append(node.args[0].value)
    out = set()
    for t in targets:
        while t and t not in modules:
            t = t.rpartition(".")[0]
        if t and t != name and (t == PACKAGE or t.startswith(PACKAGE + ".")):
            out.add(t)
    return out


def import_graph(root: pathlib.Path = ROOT) -> dict[str, set[str]]:
    """Module -> the modules of ours it imports, for every module of the package."""
    modules = _modules(root)
    return {name: _imported(name, path, modules) for name, path in modules.items()}


def layer(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 2 or (len(parts) == 2 and parts[1] in MAY_IMPORT) else BASE


def upward_imports(graph: dict[str, set[str]]) -> list[str]:
    return sorted(f"{a} ({layer(a)}) imports {b} ({layer(b)})" for a, outs in graph.items() for b in outs
                  if layer(a) in MAY_IMPORT and layer(b) not in MAY_IMPORT[layer(a)])


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(found)


def test_no_module_imports_from_a_layer_above_its_own() -> None:
    graph = import_graph()
    assert {layer(m) for m in graph} == set(MAY_IMPORT)  # every floor is seen, so none is skipped
    assert upward_imports(graph) == []


def test_no_import_cycle_between_files() -> None:
    assert cycles(import_graph()) == []


def test_the_checks_see_an_upward_import_a_lazy_import_and_a_cycle(tmp_path) -> None:
    # a tiny package of the same shape: sim imports model inside a function, and by name at run
    # time; tasks.a and tasks.b import each other through a third module
    files = {
        "r2lpl/__init__.py": "", "r2lpl/configs.py": "",
        "r2lpl/sim/__init__.py": "", "r2lpl/model/__init__.py": "", "r2lpl/tasks/__init__.py": "",
        "r2lpl/sim/planners.py": "import importlib\ndef f():\n    from r2lpl.model import policy\n"
                                 "    importlib.import_module('r2lpl.model.policy')\n",
        "r2lpl/model/policy.py": "from r2lpl.sim import planners\nfrom r2lpl import configs\n",
        "r2lpl/tasks/a.py": "from r2lpl.tasks import b\n", "r2lpl/tasks/b.py": "from . import c\n",
        "r2lpl/tasks/c.py": "from r2lpl.tasks.a import thing\n",
    }
    for rel, text in files.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    graph = import_graph(tmp_path)
    assert graph["r2lpl.sim.planners"] == {"r2lpl.model.policy"}
    assert graph["r2lpl.model.policy"] == {"r2lpl.sim.planners", "r2lpl.configs"}
    assert upward_imports(graph) == ["r2lpl.sim.planners (sim) imports r2lpl.model.policy (model)"]
    assert cycles(graph) == [["r2lpl.model.policy", "r2lpl.sim.planners"],
                             ["r2lpl.tasks.a", "r2lpl.tasks.b", "r2lpl.tasks.c"]]


def test_the_run_config_loads_without_prefect() -> None:
    # the demo and the CLI resolve the config, then choose the Prefect server (PREFECT_API_URL)
    # before Prefect is first imported: a config module that imported it would send the flow to
    # a temporary server of Prefect's own
    import subprocess
    import sys

    code = ("import sys; from r2lpl.pipeline import config; config.load_config(preset='demo'); "
            "print('prefect' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True,
                         env={**__import__("os").environ, "PYTHONPATH": str(ROOT)})
    assert out.stdout.strip() == "False"
