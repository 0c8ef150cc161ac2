"""The layering of docs/architecture.md, checked on the source: imports point down, no cycles.

Layers, bottom to top (a module may import from its own layer and the ones below)::

    errors < games < config < sim < log < report < session < study < gui < serve < bench < cli

``errors`` (the exception hierarchy, standard library only) is below everything, ``games``
included: its shape checks raise :class:`~hitl_app.errors.ShapeError`. ``report`` draws sim
runs (it reads ``sim/``; ``session/logged_run`` calls it to write the figures), so it sits
between ``sim`` and ``session``; ``bench`` times every layer (its ``gui`` group runs the
whole app), so it sits just below ``cli``. The imports are read with ``ast`` from every
module under ``hitl_app/`` (``import`` and ``from`` forms, relative ones, inside functions
and under ``TYPE_CHECKING`` too), so a new package such as ``serve/`` is covered as soon as
it exists.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import hitl_app

ROOT = Path(hitl_app.__file__).parent

#: Bottom to top; the key is the first part of the module's name below ``hitl_app``.
LAYERS = {
    "errors": 0,
    "files": 0.5,  # bounded reads of regular files only (standard library and errors)
    "games": 1,
    "config": 2,
    "sim": 3,
    "log": 3.5,  # the session log: layout, writer, reader, exports (the Foxglove scene reads sim)
    "report": 4,
    "session": 5,
    "study": 6,
    "sweep": 6.5,  # parameter sweeps over simulate / replay on Dask; beside gui, below cli
    "gui": 7,
    "serve": 8,
    "bench": 9,
    "cli": 10,
    "__main__": 10,
}


def _modules() -> dict[str, Path]:
    out = {}
    for path in ROOT.rglob("*.py"):
        parts = path.relative_to(ROOT.parent).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


MODULES = _modules()


def _imports(name: str, path: Path) -> set[str]:
    """The hitl_app modules ``name`` imports: the most specific module each import names."""
    is_package = path.name == "__init__.py"
    package = name if is_package else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            # ``from pkg import sub`` imports the module pkg.sub when there is one
            targets = [
                f"{module}.{a.name}" if f"{module}.{a.name}" in MODULES else module
                for a in node.names
            ]
        else:
            continue
        for target in targets:
            while target and target not in MODULES:  # import a.b.c of a name: module a.b
                target = target.rpartition(".")[0]
            if target.startswith("hitl_app") and target != name:
                found.add(target)
    return found


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


def _layer(name: str) -> int | None:
    parts = name.split(".")
    # the package itself is a facade for notebooks (``hitl_app.read_session``), above all
    return LAYERS["cli"] if len(parts) == 1 else LAYERS.get(parts[1])


def test_the_import_reader_sees_every_form(tmp_path: Path) -> None:
    # relative, from-package-import-module, function-level and plain imports
    g = GRAPH
    assert "hitl_app.sim.metrics" in g["hitl_app.sim.run"]  # from hitl_app.sim import metrics
    assert "hitl_app.bench.gui" in g["hitl_app.bench"]
    assert "hitl_app.bench" in g["hitl_app.cli"]  # inside cmd_bench
    assert "hitl_app.report" in g["hitl_app.session.logged_run"]  # inside a function
    src = tmp_path / "mod.py"
    src.write_text("def f():\n    from .. import config\n    from .metrics import rmse\n")
    MODULES["hitl_app.sim._probe"] = src
    try:
        assert _imports("hitl_app.sim._probe", src) == {"hitl_app.config", "hitl_app.sim.metrics"}
    finally:
        del MODULES["hitl_app.sim._probe"]


def test_every_module_has_a_layer() -> None:
    unplaced = sorted(n for n in MODULES if _layer(n) is None)
    assert not unplaced, f"place these in LAYERS: {unplaced}"


def test_no_module_imports_from_a_layer_above_its_own() -> None:
    upward = sorted(
        f"{a} -> {b}" for a, targets in GRAPH.items() for b in targets if _layer(b) > _layer(a)
    )
    assert not upward, "imports pointing up:\n" + "\n".join(upward)


def test_the_import_graph_has_no_cycle() -> None:
    state: dict[str, int] = {}  # 1: on the stack, 2: done
    stack: list[str] = []
    cycles: list[str] = []

    def visit(n: str) -> None:
        state[n] = 1
        stack.append(n)
        for m in sorted(GRAPH[n]):
            if state.get(m) == 1:
                cycles.append(" -> ".join(stack[stack.index(m) :] + [m]))
            elif m not in state:
                visit(m)
        stack.pop()
        state[n] = 2

    for n in sorted(GRAPH):
        if n not in state:
            visit(n)
    assert not cycles, "import cycles:\n" + "\n".join(cycles)


def test_games_imports_no_framework() -> None:
    """games/ is a small library on its own: numpy, scipy, osqp and nothing of the app."""
    code = (
        "import json, sys; import hitl_app.games; "
        "print(json.dumps(sorted(m for m in ('viser', 'mcap', 'pydantic', 'asyncio',"
        " 'matplotlib', 'hitl_app.config', 'hitl_app.sim') if m in sys.modules)))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    )
    assert json.loads(out.stdout) == []


#: Issue 13: no class holds more than about 300 lines or 20 methods.
MAX_CLASS_LINES = 300
MAX_CLASS_METHODS = 20


def _only_fields(node: ast.ClassDef) -> bool:
    """The class body declares fields only (a docstring, annotated names, plain assignments):
    a config model's list of settings with their descriptions."""
    return all(
        isinstance(b, ast.AnnAssign | ast.Assign)
        or isinstance(b, ast.Expr)
        and isinstance(b.value, ast.Constant)
        for b in node.body
    )


def _class_sizes() -> list[tuple[str, int, int]]:
    """(module.Class, lines from ``class`` to its last line, methods defined in its body)."""
    out = []
    for name, path in MODULES.items():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ClassDef):
                methods = sum(
                    isinstance(b, ast.FunctionDef | ast.AsyncFunctionDef) for b in node.body
                )
                if _only_fields(node):  # a settings schema is a list, not logic: not counted
                    continue
                lines = node.end_lineno - node.lineno + 1
                out.append((f"{name}.{node.name}", lines, methods))
    return out


def test_no_class_is_too_big() -> None:
    sizes = _class_sizes()
    assert any(n.endswith("session.loop.FixedRateLoop") for n, _, _ in sizes)  # it sees them
    over = sorted(
        (n, lines, methods)
        for n, lines, methods in sizes
        if lines > MAX_CLASS_LINES or methods > MAX_CLASS_METHODS
    )
    assert not over, f"classes over {MAX_CLASS_LINES} lines or {MAX_CLASS_METHODS} methods:\n" + (
        "\n".join(f"{n}: {lines} lines, {methods} methods" for n, lines, methods in over)
    )
