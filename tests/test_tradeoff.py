"""The accuracy-speed trade-off (lmpc.studies.tradeoff): Pareto front by hand, the grid, a tiny sweep that resumes
without recomputing and gives the same table with the serial and the process-pool executors."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from lmpc.errors import ConfigurationError
from lmpc.studies.tradeoff import cell_label, pareto_front, run_tradeoff, tradeoff_cells, tradeoff_table


def test_pareto_front_hand_example():
    #          A    B    C    D    E    F    G(dup of B)  H(nan)
    x = [1.0, 2.0, 3.0, 2.5, 4.0, 1.0, 2.0, np.nan]
    y = [9.0, 5.0, 2.0, 6.0, 2.0, 10.0, 5.0, 0.0]
    # A (1, 9) front; B (2, 5) front; C (3, 2) front; D (2.5, 6) dominated by B; E (4, 2) dominated by C;
    # F (1, 10) dominated by A (same x, larger y); G = B, both on the front; H not finite
    mask = pareto_front(x, y)
    assert mask.tolist() == [True, True, True, False, False, False, True, False]
    assert pareto_front([], []).tolist() == []
    assert pareto_front([1.0], [1.0]).tolist() == [True]
    with pytest.raises(ConfigurationError):
        pareto_front([1.0, 2.0], [1.0])


def test_default_and_custom_grids():
    cells = tradeoff_cells()
    labels = [cell_label(c) for c in cells]
    assert len(labels) == len(set(labels))
    for v in ("lti", "rti", "sqp", "ipopt"):
        assert {c["horizon"] for c in cells if c["variant"] == v} == {5, 10, 20, 40}
    for c in cells:
        assert (c["variant"] == "sqp") == (c["sqp_iter"] is not None)
        assert (c["variant"] == "ipopt") == (c["backend"] == "ipopt")
        if c["backend"] == "clarabel":            # no warm start: its cold run would repeat the warm one
            assert c["warm_start"] is True
    assert {c["form"] for c in cells} == {"sparse", "condensed"}
    assert {c["tol"] for c in cells} == {"low", "mid", "high"}
    custom = tradeoff_cells(variants=["rti", "sqp"], horizons=[5], sqp_iters=[1, 3])
    assert sorted(cell_label(c) for c in custom) == ["rti N5 osqp mid", "sqp(k=1) N5 osqp mid", "sqp(k=3) N5 osqp mid"]
    with pytest.raises(ConfigurationError):
        tradeoff_cells(variants=["nope"])


TINY = dict(variants=["lti", "rti", "sqp", "ipopt"], horizons=[5], sqp_iters=[2], forms=["sparse"],
            window=[0.0, 3.0], plant="surrogate")


@pytest.fixture(scope="module")
def tiny_cells():
    cells = tradeoff_cells(**TINY) + tradeoff_cells(horizons=[5], forms=["condensed"], warm=[False],
                                                     window=[0.0, 3.0], plant="surrogate")
    assert len(cells) == 5
    return cells


def test_tiny_sweep_resumes_and_is_executor_independent(tmp_path, tiny_cells):
    a = run_tradeoff(tmp_path / "serial", tiny_cells, executor="serial", progress=False)
    assert a.sweep.ok and len(a.sweep.computed) == 5
    df = a.table
    for k in ("variant", "horizon", "step_ms_p50", "closed_loop_cost", "pareto", "label"):
        assert k in df.columns
    assert df["pareto"].any()
    assert (df["failures"] == 0).all()
    js = json.loads((tmp_path / "serial" / "tradeoff.json").read_text())
    assert len(js["results"]) == 5 and all("closed_loop_cost" in r and "variant" in r for r in js["results"])
    assert (tmp_path / "serial" / "pareto.png").stat().st_size > 1000
    assert "Pareto front" in (tmp_path / "serial" / "tradeoff.md").read_text()
    # resume: nothing is recomputed, same table
    again = run_tradeoff(tmp_path / "serial", tiny_cells, executor="serial", progress=False, figures=False)
    assert again.sweep.computed == [] and len(again.sweep.skipped) == 5
    assert again.table.equals(a.table)
    # another executor: the same closed-loop results
    b = run_tradeoff(tmp_path / "process", tiny_cells, executor="process:2", progress=False, figures=False)
    assert b.sweep.ok
    ta = tradeoff_table(a.sweep, timings=False)
    tb = tradeoff_table(b.sweep, timings=False)
    assert list(ta.columns) == list(tb.columns)
    # the same closed-loop results to round-off (a worker process may split BLAS work differently)
    diff = [c for c in ta.columns if c != "cell_id" and not (
        ta[c].equals(tb[c]) or (pd.api.types.is_float_dtype(ta[c]) and np.allclose(ta[c], tb[c], rtol=1e-9, atol=1e-12)))]
    assert not diff, {c: (ta[c].tolist(), tb[c].tolist()) for c in diff}
    assert (ta["cell_id"] == tb["cell_id"]).all()
    # the condensed (cold) cell reproduces the sparse warm rti cell's closed loop closely
    rti = ta[(ta["variant"] == "rti") & (ta["form"] == "sparse")]["closed_loop_cost"].iloc[0]
    cond = ta[ta["form"] == "condensed"]["closed_loop_cost"].iloc[0]
    assert cond == pytest.approx(rti, rel=1e-4)


def test_study_cli_tradeoff(tmp_path, capsys):
    from lmpc.cli import main

    rc = main(["study", "tradeoff", "--plant", "surrogate", "--variants", "rti", "--horizons", "5", "--t-start",
               "0", "--duration", "2", "--executor", "serial", "--no-progress", "--no-figures", "--out", str(tmp_path)])
    assert rc == 0
    assert "Pareto front" in capsys.readouterr().out
    js = json.loads((tmp_path / "tradeoff.json").read_text())
    assert js["results"][0]["variant"] == "rti" and js["results"][0]["horizon"] == 5
