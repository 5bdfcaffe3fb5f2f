"""The package's layers import one way (docs/ARCHITECTURE.md, "Layers"): ``core/`` and ``envs/`` (what runs in the
compiled program) never import ``host/``, ``reporting/`` or the configuration above them (``gedisc_jax.config``),
``envs/`` never imports ``core/``, ``reporting/`` never imports ``host/``, nothing imports the command line
(``cli/``) but the entry points, ``core/config.py`` imports nothing else of the project; only ``cli/`` ends the
process (``SystemExit``, ``sys.exit``, ``os._exit``); no module imports one that imports it back, at its top or inside a function; no module imports
another module's private names; no function is longer than 60 lines. Read from the source with ``ast`` (nothing is imported): every ``import``,
``from … import`` and ``importlib.import_module("…")`` with a literal name, wherever it stands."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "gedisc_jax"


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(path: Path):
    """(imported module, imported names) of every ``import``/``from … import`` in ``path`` (at its top and inside
    functions), relative ones resolved, and of every ``importlib.import_module``/``__import__`` of a literal."""
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant) \
                and isinstance(node.args[0].value, str) and _is_dynamic_import(node.func):
            yield node.args[0].value, []
        elif isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, []
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                package = module_name(path) if path.name == "__init__.py" else module_name(path).rpartition(".")[0]
                base = package.split(".")[:len(package.split(".")) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module
            names = [a.name for a in node.names]
            submodules = [n for n in names if f"{module}.{n}" in MODULES]  # from gedisc_jax.host import runner
            for name in submodules:
                yield f"{module}.{name}", []
            if len(submodules) < len(names):
                yield module, [n for n in names if n not in submodules]


def _is_dynamic_import(func) -> bool:
    """``importlib.import_module``, ``import_module`` or ``__import__``."""
    name = func.attr if isinstance(func, ast.Attribute) else func.id if isinstance(func, ast.Name) else ""
    return name in ("import_module", "__import__")


MODULES = {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}
FORBIDDEN = {  # layer -> layers it must not import
    "gedisc_jax.envs": ("gedisc_jax.core", "gedisc_jax.config", "gedisc_jax.host", "gedisc_jax.reporting",
                        "gedisc_jax.cli"),
    "gedisc_jax.core": ("gedisc_jax.config", "gedisc_jax.host", "gedisc_jax.reporting", "gedisc_jax.cli"),
    "gedisc_jax.config": ("gedisc_jax.host", "gedisc_jax.reporting", "gedisc_jax.cli"),
    "gedisc_jax.faults": ("gedisc_jax.host", "gedisc_jax.cli"),
    "gedisc_jax.reporting": ("gedisc_jax.host", "gedisc_jax.cli"),
    "gedisc_jax.host": ("gedisc_jax.cli",),
}
COMMAND_LINE = "gedisc_jax.cli"  # the one package that ends the process
ENTRY_POINTS = sorted((PACKAGE.parent / "experiments").glob("*.py"))


@pytest.mark.parametrize("layer", sorted(FORBIDDEN))
def test_layers_import_one_way(layer):
    bad = [(name, module) for name, path in MODULES.items() if name.startswith(layer + ".") or name == layer
           for module, _ in imports(path) if module.startswith(FORBIDDEN[layer])]
    assert not bad, f"{layer} imports a layer above it: {bad}"


def test_the_structures_core_runs_on_import_nothing_of_the_project():
    assert [m for m, _ in imports(MODULES["gedisc_jax.core.config"]) if m.startswith("gedisc_jax")] == []


def test_the_reader_sees_function_level_and_dynamic_imports(tmp_path):
    source = tmp_path / "probe.py"
    source.write_text("import importlib\n\ndef f():\n    from gedisc_jax.host import runner\n"
                      "    return importlib.import_module('gedisc_jax.core.acer')\n")
    assert {m for m, _ in imports(source)} == {"importlib", "gedisc_jax.host.runner", "gedisc_jax.core.acer"}


def test_no_import_cycle():
    graph = {name: {m for m, _ in imports(path) if m in MODULES and m != name}
             for name, path in MODULES.items() if not path.name == "__init__.py"}
    done, stack = set(), []

    def visit(node):
        if node in stack:
            raise AssertionError(f"import cycle: {' -> '.join(stack[stack.index(node):] + [node])}")
        if node in done or node not in graph:
            return
        stack.append(node)
        for nxt in sorted(graph[node]):
            visit(nxt)
        stack.pop()
        done.add(node)

    for node in sorted(graph):
        visit(node)


def test_no_private_names_across_modules():
    bad = [(name, module, n) for name, path in MODULES.items() for module, names in imports(path)
           if module in MODULES and module != name for n in names if n.startswith("_")]
    assert not bad, f"private names imported from another module: {bad}"


def process_exits(path: Path) -> list[str]:
    """Where ``path`` ends the process: ``raise SystemExit``, ``SystemExit(…)``, ``sys.exit``, ``os._exit``, ``exit``,
    ``quit`` (read from the source with ``ast``)."""
    found = []
    for node in sorted(ast.walk(ast.parse(path.read_text())), key=lambda n: getattr(n, "lineno", 0)):
        if isinstance(node, ast.Name) and node.id == "SystemExit":
            found.append(f"{path.name}:{node.lineno} SystemExit")
        elif isinstance(node, ast.Call):
            f = node.func
            name = (f"{f.value.id}.{f.attr}" if isinstance(f, ast.Attribute) and isinstance(f.value, ast.Name)
                    else f.id if isinstance(f, ast.Name) else "")
            if name in ("sys.exit", "os._exit", "exit", "quit"):
                found.append(f"{path.name}:{node.lineno} {name}()")
    return found


def test_only_the_command_line_package_exits_the_process():
    outside = [(name, where) for name, path in MODULES.items()
               if not (name == COMMAND_LINE or name.startswith(COMMAND_LINE + ".")) for where in process_exits(path)]
    outside += [(f"experiments.{p.stem}", where) for p in ENTRY_POINTS for where in process_exits(p)]
    assert not outside, f"modules outside {COMMAND_LINE} that end the process: {outside}"
    assert process_exits(MODULES["gedisc_jax.cli.process"])  # the reader sees them where they are


def test_the_exit_reader_sees_every_form(tmp_path):
    source = tmp_path / "probe.py"
    source.write_text("import os, sys\n\ndef f(e):\n    if e:\n        raise SystemExit(2)\n    sys.exit(1)\n"
                      "    os._exit(3)\n    except_ = SystemExit\n")
    assert process_exits(source) == ["probe.py:5 SystemExit", "probe.py:6 sys.exit()", "probe.py:7 os._exit()",
                                     "probe.py:8 SystemExit"]


MAX_FUNCTION_LINES = 60  # a function longer than this is split along its steps into named functions


def function_lengths(path: Path) -> list[tuple[int, str]]:
    """(lines from ``def`` to the last line, ``file:line name``) of every function and method in ``path``, nested
    ones too (read from the source with ``ast``)."""
    return [(node.end_lineno - node.lineno + 1, f"{path.name}:{node.lineno} {node.name}")
            for node in ast.walk(ast.parse(path.read_text()))
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))]


def test_no_function_is_longer_than_the_limit():
    long = sorted((n, where) for path in MODULES.values() for n, where in function_lengths(path)
                  if n > MAX_FUNCTION_LINES)
    assert not long, f"functions over {MAX_FUNCTION_LINES} lines (split them along their steps): {long}"


def test_the_length_reader_counts_def_to_last_line(tmp_path):
    source = tmp_path / "probe.py"
    source.write_text("def f():\n    def g():\n        return 1\n\n    return g\n\n\nclass C:\n"
                      "    async def h(self):\n        pass\n")
    assert sorted(function_lengths(source)) == [(2, "probe.py:2 g"), (2, "probe.py:9 h"), (5, "probe.py:1 f")]
