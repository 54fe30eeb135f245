"""Install hints name what really installs the missing package (from anywhere, and lmpc's extra if it has it);
atomic writes are flushed to disk."""

import pytest

from lmpc.errors import SolverNotFound
from lmpc.qp.backends.base import extra_requirements, import_solver, install_hint


def test_extras_come_from_the_package_metadata():
    ex = extra_requirements()
    assert "daqp" in ex["solvers"] and "cvxpy" in ex["cvxpy"] and "gurobipy" not in ex.get("solvers", set())


def test_hint_names_the_extra_only_when_it_contains_the_package():
    assert install_hint("daqp", "solvers").startswith("pip install daqp ")
    assert '-e ".[solvers]"' in install_hint("daqp", "solvers")
    assert install_hint("gurobipy", "solvers") == "pip install gurobipy"


def test_missing_module_names_its_pip_name():
    with pytest.raises(SolverNotFound, match=r"pip install lmpc_no_such_solver_pkg$"):
        import_solver("lmpc_no_such_solver_pkg", "solvers", "nosuch")


def test_qpsolvers_solver_outside_the_extra():
    pytest.importorskip("qpsolvers")
    from lmpc.qp.backends import make_solver

    with pytest.raises(SolverNotFound) as e:
        make_solver("qpsolvers:gurobi")
    msg = str(e.value)
    assert 'pip install "qpsolvers[gurobi]"' in msg and "[solvers]" not in msg


def test_atomic_write_is_fsynced(tmp_path, monkeypatch):
    import os

    from lmpc.io import write_text_atomic

    calls = []
    real = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (calls.append(fd), real(fd)))
    p = write_text_atomic(tmp_path / "a.txt", "hello")
    assert p.read_text() == "hello" and len(calls) == 2          # the file, then its folder
    assert not [f for f in tmp_path.iterdir() if f.name.startswith(".a.txt")]
