"""The package's layers: no import circles (module-level or inside functions), the bottom
modules import nothing of the package above them, every deliberate error derives from one
root class, and no function is longer than 60 lines (the CLI's argument parser excepted)."""

from __future__ import annotations

import ast
from pathlib import Path

import mcpilco
from mcpilco import errors

SRC = Path(mcpilco.__file__).parent


def _module(path: Path) -> str:
    parts = path.relative_to(SRC.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path, known: set[str]) -> set[str]:
    """Package modules ``path`` imports anywhere but under ``if TYPE_CHECKING:``."""
    tree = ast.parse(path.read_text())
    pkg = _module(path) if path.name == "__init__.py" else _module(path).rpartition(".")[0]
    typing_only = {
        id(n)
        for node in ast.walk(tree)
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)
        for stmt in node.body
        for n in ast.walk(stmt)
    }
    out = set()
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                base = ".".join([*up, base] if base else up)
            names = [base] + [f"{base}.{a.name}" for a in node.names]
        else:
            continue
        out.update(n for n in names if n in known)
    return out


def _graph() -> dict[str, set[str]]:
    files = {_module(p): p for p in SRC.rglob("*.py")}
    known = set(files)
    return {m: _imports(p, known) - {m} for m, p in files.items()}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle of ``graph``, or None (depth-first search)."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                return [*stack[stack.index(n) :], n]
            if n not in state and (found := visit(n)):
                return found
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state and (found := visit(m)):
            return found
    return None


def test_no_import_circles():
    graph = _graph()
    assert "mcpilco.config" in graph and "mcpilco.settings" in graph
    assert _cycle(graph) is None, " -> ".join(_cycle(graph) or [])


def test_the_cycle_finder_finds_one():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


# The layers of docs/architecture.md, bottom to top (a package name covers its modules).
LAYERS = [
    ["errors"],
    ["settings", "references", "spec", "numerics", "faults", "kinematics"],
    ["runs", "recovery"],
    ["gp"],
    "models policies systems costs distributions measurement layout".split(),
    ["rollout_kernel", "rollout", "optimize", "parallel", "moments"],
    ["algorithms"],
    ["config"],
    "experiments evaluate serve deploy deploy_c".split(),
    ["cli"],
]


def _layer(module: str) -> int | None:
    name = module.removeprefix("mcpilco.")
    for i, names in enumerate(LAYERS):
        if any(name == n or name.startswith(n + ".") for n in names):
            return i
    return None


def test_every_module_is_in_a_layer_and_imports_none_above_it():
    graph = _graph()
    unplaced = [m for m in graph if m != "mcpilco" and _layer(m) is None]
    assert not unplaced, f"place these in LAYERS and docs/architecture.md: {unplaced}"
    upward = [
        f"{m} -> {d}"
        for m, deps in graph.items()
        for d in deps
        if "mcpilco" not in (m, d) and _layer(d) > _layer(m)
    ]
    assert not upward, upward


def test_the_bottom_imports_nothing_of_the_package():
    assert _graph()["mcpilco.errors"] == set()
    assert _graph()["mcpilco.settings"] == {"mcpilco.errors"}


def test_the_documented_table_is_the_tested_one():
    text = (SRC.parent.parent / "docs" / "architecture.md").read_text()
    for names in LAYERS:
        for n in names:
            assert f"`{n}`" in text or f"`{n}/`" in text, n


def test_every_error_has_the_root_class_and_its_builtin_base():
    builtin = {
        errors.ConfigError: ValueError,
        errors.MeasurementError: ValueError,
        errors.DataError: ValueError,
        errors.RunExistsError: FileExistsError,
        errors.RunInUseError: FileExistsError,
        errors.WriteError: OSError,
        errors.GPNumericalError: RuntimeError,
        errors.RunFailure: RuntimeError,
        errors.ModelFitError: RuntimeError,
        errors.OptimisationError: RuntimeError,
        errors.WorkerError: RuntimeError,
    }
    defined = {v for v in vars(errors).values() if isinstance(v, type) and issubclass(v, Exception)}
    assert defined - {errors.MCPilcoError} == set(builtin)
    for cls, base in builtin.items():
        assert issubclass(cls, errors.MCPilcoError) and issubclass(cls, base), cls


def test_errors_are_the_same_classes_where_they_are_raised():
    from mcpilco import config, parallel, runs, serve
    from mcpilco.algorithms import mcpilco as algo
    from mcpilco.gp import exact

    assert config.ConfigError is errors.ConfigError
    assert runs.WriteError is errors.WriteError and runs.RunExistsError is errors.RunExistsError
    assert serve.DataError is errors.DataError
    assert parallel.WorkerError is errors.WorkerError
    assert exact.GPNumericalError is errors.GPNumericalError
    assert algo.MeasurementError is errors.MeasurementError


def test_no_function_over_60_lines_but_the_cli_parser():
    long = []
    for path in sorted(SRC.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                lines = node.end_lineno - node.lineno + 1
                if lines > 60 and (_module(path), node.name) != ("mcpilco.cli", "build_parser"):
                    long.append(f"{_module(path)}.{node.name}: {lines} lines")
    assert not long, long
