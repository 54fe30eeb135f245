"""The notebooks in ``notebooks/``: committed without outputs, public API only, and each one runs.

Every notebook is executed with nbclient in quick mode (``LMPC_NOTEBOOK_QUICK=1``, short settings) in a
temporary copy of the ``notebooks/`` folder, so nothing is written back to the repository.  A failing
cell fails the test with the cell's source and its error.

Environment:

* ``LMPC_NOTEBOOK_TIMEOUT`` -- per-cell timeout in seconds (default 300);
* ``LMPC_NOTEBOOK_BUDGET`` -- per-notebook wall-time budget in seconds (default 180; generous against
  the ~60 s target because the CI machine is shared);
* ``LMPC_NOTEBOOK_OUT`` -- a folder: each executed notebook is written there with its outputs (``.ci/run``
  sets it to ``docs/notebooks`` so the docs site renders the notebooks as executed in CI, once).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NB_DIR = ROOT / "notebooks"
NOTEBOOKS = sorted(NB_DIR.glob("[0-9][0-9]_*.ipynb"))
EXPECTED = ("01_plant_and_cycles", "02_emission_models", "03_anatomy_of_an_empc_step",
            "04_closed_loop_scenarios", "05_solver_comparison", "06_accuracy_speed_tradeoff", "07_real_time",
            "08_your_own_ocp", "09_state_estimation")

CELL_TIMEOUT = int(os.environ.get("LMPC_NOTEBOOK_TIMEOUT", "300"))
BUDGET_S = float(os.environ.get("LMPC_NOTEBOOK_BUDGET", "180"))

# a private lmpc name: ``lmpc._x`` / ``from lmpc._x import`` / ``from lmpc.a._b import`` /
# ``from lmpc.a import _b`` / an attribute ``._name`` of an lmpc object is checked separately below
PRIVATE_MODULE = re.compile(r"\blmpc(?:\.[A-Za-z0-9_]+)*\._[A-Za-z0-9_]")
PRIVATE_IMPORT = re.compile(r"^\s*from\s+lmpc(?:\.[A-Za-z0-9_]+)*\s+import\s+(.+)$", re.M)
PRIVATE_ATTR = re.compile(r"(?<![A-Za-z0-9_])[A-Za-z][A-Za-z0-9_]*\._[A-Za-z][A-Za-z0-9_]*")
PY_DUNDER_OK = re.compile(r"\.__[A-Za-z0-9_]+__")


def _load(path: Path) -> dict:
    return json.loads(path.read_text(encoding="utf-8"))


def _code_cells(nb: dict) -> list[str]:
    return ["".join(c["source"]) if isinstance(c["source"], list) else c["source"]
            for c in nb["cells"] if c["cell_type"] == "code"]


def test_all_notebooks_present():
    names = [p.stem for p in NOTEBOOKS]
    assert names == list(EXPECTED), f"notebooks/ holds {names}, expected {list(EXPECTED)}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_committed_without_outputs(path: Path):
    nb = _load(path)
    bad = []
    for i, c in enumerate(nb["cells"]):
        if c["cell_type"] != "code":
            continue
        if c.get("outputs") or c.get("execution_count") is not None:
            bad.append(i)
    assert not bad, (f"{path.name}: cells {bad} have outputs or execution counts; run "
                     f"`python notebooks/strip_outputs.py {path.relative_to(ROOT)}`")


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_public_api_only(path: Path):
    cells = _code_cells(_load(path))
    problems = []
    for i, src in enumerate(cells):
        for m in PRIVATE_MODULE.finditer(src):
            problems.append(f"code cell {i}: private module {m.group(0)!r}")
        for m in PRIVATE_IMPORT.finditer(src):
            names = [n.strip().split(" as ")[0].strip("() ") for n in m.group(1).split(",")]
            for n in names:
                if n == "*":
                    problems.append(f"code cell {i}: star import {m.group(0).strip()!r}")
                elif n.startswith("_"):
                    problems.append(f"code cell {i}: private name {n!r} in {m.group(0).strip()!r}")
        for m in PRIVATE_ATTR.finditer(PY_DUNDER_OK.sub("", src)):
            problems.append(f"code cell {i}: private attribute {m.group(0)!r}")
        if re.search(r"\bsys\.path\b", src):
            problems.append(f"code cell {i}: sys.path manipulation")
        if re.search(r"^\s*(from\s+\S+\s+)?import\s+\*", src, re.M):
            problems.append(f"code cell {i}: star import")
    assert not problems, f"{path.name}:\n" + "\n".join(problems)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_quick_switch_in_first_code_cell(path: Path):
    cells = _code_cells(_load(path))
    assert cells, f"{path.name} has no code cell"
    assert 'LMPC_NOTEBOOK_QUICK' in cells[0] and "QUICK" in cells[0], (
        f"{path.name}: the first code cell must define QUICK from LMPC_NOTEBOOK_QUICK")


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs_in_quick_mode(path: Path, tmp_path: Path, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    pytest.importorskip("matplotlib")
    from nbclient.exceptions import CellExecutionError, CellTimeoutError

    work = tmp_path / "notebooks"
    shutil.copytree(NB_DIR, work, ignore=shutil.ignore_patterns("*.ipynb_checkpoints", "__pycache__"))
    monkeypatch.setenv("LMPC_NOTEBOOK_QUICK", "1")
    monkeypatch.delenv("MPLBACKEND", raising=False)   # the kernel's inline backend (headless)
    monkeypatch.setenv("PYDEVD_DISABLE_FILE_VALIDATION", "1")
    nb = nbformat.read(str(work / path.name), as_version=4)
    client = nbclient.NotebookClient(nb, timeout=CELL_TIMEOUT, kernel_name="python3",
                                     resources={"metadata": {"path": str(work)}}, allow_errors=False)
    t0 = time.perf_counter()
    try:
        client.execute()
    except CellTimeoutError as exc:
        pytest.fail(f"{path.name}: a cell ran longer than {CELL_TIMEOUT} s\n{exc}", pytrace=False)
    except CellExecutionError as exc:
        pytest.fail(f"{path.name}: a cell failed\n{exc}", pytrace=False)
    wall = time.perf_counter() - t0
    print(f"{path.name}: {wall:.1f} s in quick mode")
    assert wall < BUDGET_S, f"{path.name} took {wall:.0f} s in quick mode (budget {BUDGET_S:.0f} s)"
    # the source notebook is untouched (nothing written back)
    assert not any(c.get("outputs") for c in _load(path)["cells"] if c["cell_type"] == "code")
    out = os.environ.get("LMPC_NOTEBOOK_OUT")
    if out:
        Path(out).mkdir(parents=True, exist_ok=True)
        nbformat.write(nb, str(Path(out) / path.name))
