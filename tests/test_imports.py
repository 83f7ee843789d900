"""The package's import graph: no cycles, no upward imports, and ``cli/`` holds no algorithm.

Every ``import``/``from … import`` of a module counts, also those inside functions (a lazy
import is still a dependency). Layers, lowest first; a module may import its own layer or a
lower one only. The order is the data flow of docs/architecture.md.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "lffsi_jax"

# (layer, module-name prefixes relative to lffsi_jax): a module belongs to the longest prefix
LAYERS = [
    (
        0,
        (
            "_version",
            "_notice",
            "_types",
            "_devices",
            "io._atomic",
            "io._validation",
            "io.tiff",
            "io.stacks",
        ),
    ),  # no lffsi imports
    (1, ("optics",)),
    (2, ("io.camera_file", "lightfield")),
    (3, ("synth", "calib")),
    (4, ("separate", "correlate")),
    (5, ("structure", "flow")),
    (6, ("track",)),
    (7, ("fsi",)),
    (8, ("io", "viz")),
    (9, ("studies", "pipeline")),
    (10, ("cli",)),
]
TOP = ("__init__",)  # lffsi_jax/__init__.py re-exports the stages; nothing imports it back


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts) or "__init__"


def _layer(name: str) -> int | None:
    best = None
    for layer, prefixes in LAYERS:
        for p in prefixes:
            if (name == p or name.startswith(p + ".")) and (best is None or len(p) > len(best[1])):
                best = (layer, p)
    return None if best is None else best[0]


def _imports(path: Path) -> set[str]:
    """lffsi_jax modules imported anywhere in ``path`` (names relative to the package)."""
    tree = ast.parse(path.read_text(), str(path))
    me = _module_name(path)
    pkg = me if path.name == "__init__.py" else me.rpartition(".")[0]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".") if pkg else []
                base = base[: len(base) - node.level + 1]
                mod = ".".join([*base, node.module] if node.module else base)
                names = [f"lffsi_jax.{mod}" if mod else "lffsi_jax"]
            else:
                names = [node.module or ""]
            names += [f"{names[0]}.{a.name}" for a in node.names]
        else:
            continue
        for n in names:
            if n == "lffsi_jax" or n.startswith("lffsi_jax."):
                out.add(n[len("lffsi_jax.") :] if n != "lffsi_jax" else "__init__")
    return out


def _graph() -> dict[str, set[str]]:
    files = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph = {}
    for name, path in files.items():
        deps = set()
        for imp in _imports(path):
            # resolve "a.b.c" to the longest existing module ("a.b.c" or "a.b" when c is a name)
            parts = imp.split(".")
            while parts and ".".join(parts) not in files:
                parts = parts[:-1]
            if parts and ".".join(parts) != name:
                deps.add(".".join(parts))
        graph[name] = deps
    return graph


GRAPH = _graph()


def test_every_module_has_a_layer():
    missing = sorted(m for m in GRAPH if m not in TOP and _layer(m) is None)
    assert not missing, f"modules without a layer in tests/test_imports.py LAYERS: {missing}"


def test_no_upward_imports():
    bad = []
    for mod, deps in GRAPH.items():
        if mod in TOP:
            continue
        for d in deps:
            if d in TOP:
                bad.append(f"{mod} imports the top-level package")
            elif _layer(d) > _layer(mod):
                bad.append(f"{mod} (layer {_layer(mod)}) imports {d} (layer {_layer(d)})")
    assert not bad, "upward imports:\n" + "\n".join(sorted(bad))


def test_no_import_cycles():
    """Module-level cycles (a package's ``__init__`` re-exporting its own private modules is
    not a cycle unless one of them imports the package back through another module)."""
    graph = {
        m: {d for d in deps if not (d == m.rpartition(".")[0] and m.startswith(d + "."))}
        for m, deps in GRAPH.items()
    }
    # a module importing its own package's __init__ depends on all of its siblings: keep that edge
    state: dict[str, int] = {}
    cycles = []

    def visit(m, stack):
        state[m] = 1
        stack.append(m)
        for d in sorted(graph.get(m, ())):
            if state.get(d) == 1:
                cycles.append(" → ".join([*stack[stack.index(d) :], d]))
            elif d not in state:
                visit(d, stack)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [])
    assert not cycles, "import cycles:\n" + "\n".join(cycles)


ALGORITHM_IMPORTS = ("jax", "scipy", "skimage", "equinox", "optimistix")


@pytest.mark.parametrize("path", sorted((PACKAGE / "cli").glob("*.py")), ids=lambda p: p.name)
def test_cli_holds_no_algorithm(path):
    """A command parses arguments, calls a library driver and writes through ``io``: it imports
    no array/numerics library (NumPy only to hand arrays over)."""
    tree = ast.parse(path.read_text())
    used = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            used |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
            used.add(node.module.split(".")[0])
    assert not used & set(ALGORITHM_IMPORTS), (
        f"{path.name} imports {sorted(used & set(ALGORITHM_IMPORTS))}"
    )
