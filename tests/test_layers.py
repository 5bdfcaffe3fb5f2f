"""The package's layers import one way (README, "Package layout"): ``core/`` and ``envs/`` (what runs in the
compiled program) never import ``host/`` or ``reporting/``, ``envs/`` never imports ``core/``, ``reporting/``
never imports ``host/``; no module imports, at its top, one that imports it back; no module imports another
module's private names. Read from the source with ``ast`` (nothing is imported)."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "gedisc_jax"


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(path: Path, top_level_only: bool = False):
    """(imported module, imported names) of every ``import``/``from … import`` in ``path``, relative ones
    resolved; with ``top_level_only`` those executed at import time (not inside functions)."""
    tree = ast.parse(path.read_text())
    package = module_name(path) if path.name == "__init__.py" else module_name(path).rpartition(".")[0]
    nodes = tree.body if top_level_only else ast.walk(tree)
    for node in nodes:
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, []
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[:len(package.split(".")) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module
            names = [a.name for a in node.names]
            if module == "gedisc_jax" or (node.level and not node.module):  # from gedisc_jax import faults
                for name in names:
                    yield f"{module}.{name}", []
            else:
                yield module, names


MODULES = {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}
FORBIDDEN = {  # layer -> layers it must not import
    "gedisc_jax.envs": ("gedisc_jax.core", "gedisc_jax.host", "gedisc_jax.reporting"),
    "gedisc_jax.core": ("gedisc_jax.host", "gedisc_jax.reporting"),
    "gedisc_jax.reporting": ("gedisc_jax.host",),
}


@pytest.mark.parametrize("layer", sorted(FORBIDDEN))
def test_layers_import_one_way(layer):
    bad = [(name, module) for name, path in MODULES.items() if name.startswith(layer + ".") or name == layer
           for module, _ in imports(path) if module.startswith(FORBIDDEN[layer])]
    assert not bad, f"{layer} imports a layer above it: {bad}"


def test_no_import_cycle():
    graph = {name: {m for m, _ in imports(path, top_level_only=True) if m in MODULES and m != name}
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
