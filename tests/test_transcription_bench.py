"""Smoke test of the QP benchmark: one JSON object with the documented keys, and a qpbenchmark export."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lmpc.qp.backends import available_solvers
from lmpc.bench import qp as bench_qp

KEYS = {"problem", "backend", "update_us_p50", "solve_us_p50", "solve_us_p99", "iterations_p50",
        "agree_max_abs_err", "linearize_us_p50", "total_us_p50", "ipopt_ms_p50", "ipopt_ratio"}


@pytest.mark.skipif("osqp" not in available_solvers(), reason="osqp not installed")
def test_bench_prints_json_and_exports(tmp_path, capsys):
    out = tmp_path / "qpset"
    assert bench_qp.main(["--problems", "empc", "--backends", "osqp", "--steps", "4", "--ipopt-steps", "2",
                          "--export", str(out), "--export-every", "2", "--no-jit"]) == 0
    data = json.loads(capsys.readouterr().out)
    recs = [r for r in data["results"] if "error" not in r]
    assert len(recs) == 2 and KEYS <= set(recs[0])
    assert recs[0]["agree_max_abs_err"] < 1e-3
    files = sorted(out.glob("*.npz"))
    assert [f.name for f in files] == ["empc_0000.npz", "empc_0002.npz"]
    qpsolvers = pytest.importorskip("qpsolvers")
    prob = qpsolvers.Problem.load(str(files[0]))
    assert prob.P.shape[0] == prob.q.size and prob.G.shape[1] == prob.q.size
    sol = qpsolvers.solve_problem(prob, solver="clarabel" if "clarabel" in qpsolvers.available_solvers
                                  else qpsolvers.available_solvers[0])
    assert sol.found and np.all(np.isfinite(sol.x))
