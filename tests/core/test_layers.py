"""The packages form layers: every import of production code points down, and there is no cycle.

Imports are read from the source (ast), inside functions too, with relative imports resolved and
`importlib.import_module("...")` of a literal name counted. A module belongs to the unit of the
longest prefix in LAYERS; a unit may import itself and units of strictly lower layers only, so
units of one layer (the devices and the simulator; the stages) never import each other.
docs/design.md draws the same table.

`python tests/core/test_layers.py` prints the unit graph and every edge that breaks the rule.
"""

from __future__ import annotations

import ast
import sys
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

CONTRACTS, RECORDING, DEVICES, STAGES, TOP = range(5)
LAYER_NAMES = ("contracts", "recording", "devices & sim", "stages", "cli, demo & benchmarks")
LAYERS: dict[str, int] = {
    "tdcr": CONTRACTS,                 # clocks, messages, camera, transforms, robot, loads, files
    "tdcr.recording": RECORDING,       # reading and writing sessions
    "sim": DEVICES,                    # the simulated world
    "capture.cameras": DEVICES,        # camera drivers and the fake D435
    "capture.motors": DEVICES,         # motor-controller driver and the fake controller
    "capture": STAGES,                 # the rig, the fake rig (capture.sim_rig), the daemon
    "calibration": STAGES,
    "labeling": STAGES,
    "training": STAGES,
    "viewer": STAGES,
    "tdcr_cli": TOP,                   # the `tdcr` command and the demo
    "benchmarks": TOP,
}


def packages() -> list[str]:
    """Top-level packages of the repository (folders with __init__.py), tests excluded."""
    return sorted(p.parent.name for p in ROOT.glob("*/__init__.py") if p.parent.name != "tests")


def unit_of(module: str) -> str | None:
    parts = module.split(".")
    for n in range(len(parts), 0, -1):
        name = ".".join(parts[:n])
        if name in LAYERS:
            return name
    return None


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(path: Path, module: str | None = None) -> list[tuple[int, str]]:
    """(line, imported module) of every import in a file, wherever it is in the file; `module`:
    the file's dotted name (default: from its place in the repository)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    here = (module or _module_name(path)).split(".")
    package = here if path.name == "__init__.py" else here[:-1]
    found: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[:len(package) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            found.append((node.lineno, mod))
            # `from pkg import module` imports pkg.module
            found += [(node.lineno, f"{mod}.{a.name}") for a in node.names if a.name != "*"]
        elif (isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)
              and ((isinstance(node.func, ast.Attribute) and node.func.attr == "import_module")
                   or (isinstance(node.func, ast.Name) and node.func.id in ("import_module", "__import__")))):
            found.append((node.lineno, node.args[0].value))
    return found


def unit_edges() -> dict[tuple[str, str], list[str]]:
    """(importing unit, imported unit) -> 'file:line imports module' for every edge between units."""
    ours = set(packages())
    edges: dict[tuple[str, str], list[str]] = defaultdict(list)
    for pkg in sorted(ours):
        for path in sorted((ROOT / pkg).rglob("*.py")):
            src = unit_of(_module_name(path))
            for line, mod in imports_of(path):
                if mod.split(".")[0] not in ours:
                    continue
                dst = unit_of(mod)
                if dst is None or dst == src:
                    continue
                where = f"{path.relative_to(ROOT)}:{line}"
                if not any(w.startswith(where + " ") for w in edges[(src, dst)]):
                    edges[(src, dst)].append(f"{where} imports {mod}")
    return edges


def upward_edges(edges: dict[tuple[str, str], list[str]]) -> list[str]:
    bad = []
    for (src, dst), where in sorted(edges.items()):
        if LAYERS[dst] >= LAYERS[src]:
            rel = "sideways" if LAYERS[dst] == LAYERS[src] else "upwards"
            bad += [f"{src} ({LAYER_NAMES[LAYERS[src]]}) -> {dst} ({LAYER_NAMES[LAYERS[dst]]}), {rel}: {w}"
                    for w in where]
    return bad


def find_cycle(edges) -> list[str] | None:
    graph: dict[str, set[str]] = defaultdict(set)
    for src, dst in edges:
        graph[src].add(dst)
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for m in sorted(graph[n]):
            if state.get(m) == 1:
                return stack[stack.index(m):] + [m]
            if m not in state:
                found = visit(m)
                if found:
                    return found
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state:
            found = visit(n)
            if found:
                return found
    return None


def test_every_package_has_a_layer():
    missing = [p for p in packages() if p not in LAYERS]
    assert not missing, f"packages without a layer in LAYERS (and docs/design.md): {missing}"


def test_the_package_graph_has_no_cycle():
    cycle = find_cycle(unit_edges())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_top_level_packages_have_no_cycle():
    top = {(a.split(".")[0], b.split(".")[0]): w for (a, b), w in unit_edges().items()
           if a.split(".")[0] != b.split(".")[0]}
    cycle = find_cycle(top)
    assert cycle is None, "import cycle between packages: " + " -> ".join(cycle)


def test_imports_point_down_the_layers():
    bad = upward_edges(unit_edges())
    assert not bad, "imports that do not point down the layers:\n  " + "\n  ".join(bad)


def test_the_checker_sees_imports_inside_functions_and_relative_ones(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("def f():\n    from sim.world import SimWorld\n    import importlib\n"
                 "    importlib.import_module('labeling.cli')\n")
    mods = [m for _, m in imports_of(f, "capture.cameras.m")]
    assert "sim.world" in mods and "labeling.cli" in mods
    g = tmp_path / "n.py"
    g.write_text("from ..motors import base\n")
    assert "capture.motors.base" in [m for _, m in imports_of(g, "capture.cameras.n")]
    assert upward_edges({("capture.cameras", "sim"): ["x"]})           # sideways is refused
    assert find_cycle({("a", "b"): [], ("b", "a"): []}) == ["a", "b", "a"]


if __name__ == "__main__":
    edges = unit_edges()
    for (src, dst), where in sorted(edges.items(), key=lambda kv: (LAYERS[kv[0][0]], kv[0])):
        print(f"{src} [{LAYERS[src]}] -> {dst} [{LAYERS[dst]}]: {len(where)} import(s)")
    bad = upward_edges(edges)
    cycle = find_cycle(edges)
    print("\n".join(["", f"{len(bad)} import(s) not pointing down:"] + bad))
    print("cycle: " + (" -> ".join(cycle) if cycle else "none"))
    sys.exit(1 if bad or cycle else 0)


def _exists(module: str) -> bool:
    base = ROOT.joinpath(*module.split("."))
    return base.with_suffix(".py").is_file() or (base / "__init__.py").is_file()


def test_every_import_of_our_modules_names_one_that_exists():
    """A moved module leaves no import behind, in a function body or a test either (an editable
    install of another checkout can hide it there until a clean clone runs)."""
    ours = set(packages())
    missing = []
    for path in sorted(p for pkg in [*ours, "tests"] for p in (ROOT / pkg).rglob("*.py")):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                     [node.module] if isinstance(node, ast.ImportFrom) and node.module and not node.level else [])
            for name in names:
                if name.split(".")[0] in ours and not _exists(name):
                    missing.append(f"{path.relative_to(ROOT)}:{node.lineno} imports {name}")
    assert not missing, "\n".join(missing)
