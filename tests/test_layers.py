"""The architecture as a test: imports point down the floors of docs/ARCHITECTURE.md, and no module imports
itself back through others (no cycles).

Every ``import`` / ``from ... import`` of an lmpc module anywhere in a file counts (module level, inside
functions and under ``TYPE_CHECKING`` alike): a lazy import is still an arrow.  A new top-level module or
package must be given a floor here and in docs/ARCHITECTURE.md.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "lmpc"

#: floor -> top-level modules/packages of lmpc (docs/ARCHITECTURE.md, "Layers"); a module may import its own
#: floor and the floors below
FLOORS: dict[int, tuple[str, ...]] = {
    0: ("errors", "status", "io", "signals", "result", "paths", "resources"),
    1: ("engine", "models", "nn"),
    2: ("cycles", "ocp", "linearize"),
    3: ("qp",),
    4: ("mpc", "nmpc"),
    5: ("estimation", "control"),
    6: ("sim", "data"),
    7: ("training",),
    8: ("studies", "bench", "examples", "plot", "case", "cases"),
    9: ("cli", "__main__"),
}
FLOOR_OF = {name: f for f, names in FLOORS.items() for name in names}


def _modules() -> dict[str, Path]:
    out = {}
    for p in sorted(PKG.rglob("*.py")):
        parts = p.relative_to(PKG.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = p
    return out


MODULES = _modules()


def _imports(name: str, path: Path) -> list[tuple[str, int]]:
    """``(imported lmpc module, line)`` of every import in the file, resolved to an existing module."""
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            # "from pkg import name" may import a submodule
            targets = [f"{mod}.{a.name}" for a in node.names] + [mod]
        elif isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        else:
            continue
        for t in targets:
            if not (t == "lmpc" or t.startswith("lmpc.")):
                continue
            while t not in MODULES and "." in t:
                t = t.rsplit(".", 1)[0]
            if t in MODULES and t != name:
                found.append((t, node.lineno))
                break
    return found


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


def _unit(name: str) -> str | None:
    parts = name.split(".")
    return parts[1] if len(parts) > 1 else None


def test_every_module_has_a_floor():
    units = {_unit(m) for m in MODULES} - {None}
    missing = sorted(u for u in units if u not in FLOOR_OF)
    assert not missing, (f"lmpc modules without a floor: {missing}; add them to FLOORS in tests/test_layers.py "
                         "and to the layer table of docs/ARCHITECTURE.md")


def test_imports_point_down():
    up = []
    for name, deps in GRAPH.items():
        ua = _unit(name)
        for dep, line in deps:
            ub = _unit(dep)
            if ua is None or ub is None or ua == ub or ua not in FLOOR_OF or ub not in FLOOR_OF:
                continue
            if FLOOR_OF[ub] > FLOOR_OF[ua]:
                up.append(f"{MODULES[name].relative_to(PKG.parent)}:{line} {name} (floor {FLOOR_OF[ua]}) imports "
                          f"{dep} (floor {FLOOR_OF[ub]})")
    assert not up, "imports pointing up:\n" + "\n".join(up)


def _cycles() -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    comps: list[list[str]] = []
    counter = 0
    succ = {n: sorted({d for d, _ in deps}) for n, deps in GRAPH.items()}
    for root in sorted(succ):
        if root in index:
            continue
        work = [(root, iter(succ[root]))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(succ[w])))
                    break
                if w in on:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        comps.append(sorted(comp))
    return comps


def test_no_import_cycles():
    cycles = _cycles()
    assert not cycles, "modules importing each other (directly or through others):\n" + "\n".join(
        " <-> ".join(c) for c in cycles)


@pytest.mark.parametrize("pair", [("lmpc.engine.steady", "lmpc.engine.plant"),
                                  ("lmpc.sim.realtime", "lmpc.studies.reproduce"),
                                  ("lmpc.ocp", "lmpc.qp.problem")])
def test_the_cycles_named_in_the_issue_are_gone(pair):
    a, b = pair
    assert b not in {d for d, _ in GRAPH[a]}, f"{a} imports {b}"


def test_the_checker_sees_lazy_and_relative_imports():
    """The parser must not miss what it is there to catch (a check of the check)."""
    deps = {d for d, _ in GRAPH["lmpc.engine.plant"]}
    assert "lmpc.engine.steady" in deps                 # the lazy import inside EnginePlant.reset (downward)
    assert "lmpc.engine.kernels" in deps
    assert "lmpc.qp.transcription" in {d for d, _ in GRAPH["lmpc.mpc"]}     # inside LinearizedMPC.__init__
