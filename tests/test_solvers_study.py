"""The closed-loop solver comparison (lmpc.studies.solvers, bench_solvers): statistics by hand, consistent tables
on a tiny trace, the exported qpbenchmark set reloads and solves to its recorded solution, condensing."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from lmpc.errors import ConfigurationError
from lmpc.studies.qpset import load_qp_set
from lmpc.studies.solvers import (
    METRIC_KEYS,
    closed_loop_cost,
    compare_solvers,
    longest_failure_run,
    run_empc,
    shifted_geomean,
    time_stats,
    tolerance_mapping,
    write_outputs,
)


@pytest.fixture(scope="module")
def tiny_cycle():
    from lmpc.cycles import load_cycle

    return load_cycle("case-study").excerpt(0.0, 4.0)


# ------------------------------------------------------------------------------------------------ statistics
def test_failures_in_series_on_a_synthetic_status_list():
    s = ["optimal", "inaccurate", "max_iterations", "optimal", "numerical_error", "numerical_error",
         "numerical_error", "optimal", "infeasible"]
    assert longest_failure_run(s) == 3
    assert longest_failure_run(["optimal"] * 5) == 0
    assert longest_failure_run([]) == 0
    assert longest_failure_run(["x"] * 4) == 4
    assert longest_failure_run(s, ok=("optimal", "inaccurate")) == 3
    assert longest_failure_run(["optimal", "inaccurate", "inaccurate", "optimal"], ok=("optimal", "inaccurate")) == 0


def test_shifted_geometric_mean_by_hand():
    t = [1e-5, 1e-4, 1e-3]          # 10 us, 100 us, 1 ms
    s = 1e-5
    hand = (2e-5 * 1.1e-4 * 1.01e-3) ** (1.0 / 3.0) - 1e-5
    assert shifted_geomean(t, s) == pytest.approx(hand, rel=1e-12)
    assert shifted_geomean([0.0, 0.0]) == pytest.approx(0.0, abs=1e-18)
    assert shifted_geomean([2.0, 2.0, 2.0], 1.0) == pytest.approx(2.0)
    assert math.isnan(shifted_geomean([np.nan]))
    with pytest.raises(ConfigurationError):
        shifted_geomean([1.0], 0.0)
    st = time_stats(t, "step")
    assert st["step_ms_max"] == pytest.approx(1.0)
    assert st["step_ms_p50"] == pytest.approx(0.1)
    assert st["step_ms_sgm"] == pytest.approx(hand * 1e3)


def test_tolerance_mapping_names_each_backends_options():
    assert "eps_abs=eps_rel=1e-06" in tolerance_mapping("osqp", "mid")
    assert "tol_feas=1e-06" in tolerance_mapping("clarabel", "mid")
    assert "primal_tol=0.001" in tolerance_mapping("qpsolvers:daqp", "low")
    assert "no tolerance" in tolerance_mapping("qpsolvers:quadprog")
    assert tolerance_mapping("ipopt", "high").startswith("tol=1e-09")


# ------------------------------------------------------------------------------------------------ comparison
@pytest.fixture(scope="module")
def comparison(tiny_cycle, tmp_path_factory):
    import warnings


    tmp = tmp_path_factory.mktemp("solvers")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cmp = compare_solvers(["osqp", "clarabel"], cycles=(tiny_cycle,), whtc_window=None, plant="surrogate",
                              export_dir=tmp / "qpset", export_every=7, progress=False, save_steps=tmp / "steps")
    return cmp, tmp


def test_comparison_tables_are_consistent(comparison):
    cmp, tmp = comparison
    rows = {(r["backend"], r["warm_start"]): r for r in cmp.rows}
    # ipopt warm + cold, osqp warm + cold, clarabel once (no warm start)
    assert set(rows) == {("ipopt", True), ("ipopt", False), ("osqp", True), ("osqp", False), ("clarabel", True)}
    assert rows[("clarabel", True)]["warm_start_supported"] is False
    ref = rows[("ipopt", True)]
    assert ref["metric_delta_vs_ipopt_pct"] == {k: 0.0 for k in METRIC_KEYS}
    for r in cmp.rows:
        assert "error" not in r, r.get("error")
        for k in ("backend", "step_ms_p50", "step_ms_p99", "failures", "metric_delta_vs_ipopt_pct"):
            assert k in r
        assert r["step_ms_p50"] <= r["step_ms_p95"] <= r["step_ms_p99"] <= r["step_ms_max"]
        assert sum(r["statuses"].values()) == r["steps"]
        assert 0 <= r["failures"] <= r["non_optimal"] <= r["steps"]
        # the recorded per-step table gives the same numbers
        run = cmp.runs[(r["backend"], r["warm_start"], r["cycle"])]
        assert longest_failure_run(run.steps["status"]) == r["failures"]
        assert r["step_ms_p50"] == pytest.approx(np.percentile(run.steps["total_s"].iloc[1:], 50) * 1e3)
        # same-tolerance QP backends agree with each other closely on the closed-loop metrics
    a, b = rows[("osqp", True)]["metrics"], rows[("clarabel", True)]["metrics"]
    assert a["cum_nox_g"] == pytest.approx(b["cum_nox_g"], rel=1e-3)
    df = cmp.to_pandas()
    assert {"backend", "step_ms_p50", "delta_cum_nox_g"} <= set(df.columns)
    paths = write_outputs(cmp, tmp / "out")
    js = json.loads(paths["json"].read_text())
    assert js["results"][0]["backend"] == "ipopt" and "versions" in js and js["sgm_shift_ms"] == pytest.approx(0.01)
    md = paths["markdown"].read_text()
    assert "Tolerance mapping" in md and "| osqp |" in md
    for name in ("step_time_ecdf", "step_time_box", "metric_delta", "warm_vs_cold"):
        assert paths[name].is_file() and paths[name].stat().st_size > 1000


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_exported_qp_set_loads_and_solves_to_the_recorded_solution(comparison):
    import qpsolvers

    cmp, tmp = comparison
    man = json.loads((tmp / "qpset" / "manifest.json").read_text())
    assert man["problems"] and man["origin"]["every"] == 7 and "qpsolvers" in man["versions"]
    probs = load_qp_set(tmp / "qpset")
    assert len(probs) == len(man["problems"])
    for (_name, prob, x_ref), meta in zip(probs, man["problems"]):
        assert isinstance(prob, qpsolvers.Problem)
        prob.check_constraints()
        sol = qpsolvers.solve_problem(prob, solver="clarabel", tol_gap_abs=1e-9, tol_gap_rel=1e-9, tol_feas=1e-9)
        assert sol.found
        obj = 0.5 * sol.x @ prob.P @ sol.x + prob.q @ sol.x
        assert obj == pytest.approx(meta["reference_objective"], rel=1e-6, abs=1e-8)
        assert np.max(np.abs(sol.x - x_ref)) < 1e-4
        # the loop's own (mid-tolerance) solution is close too
        x_loop = np.load(tmp / "qpset" / meta["solution"])["x_loop"]
        assert np.max(np.abs(x_loop - x_ref)) < 1e-2


def test_closed_loop_cost_matches_the_paper_cost_by_hand(tiny_cycle):
    from lmpc.sim.scenarios import load_scenario

    r = run_empc(tiny_cycle, backend="osqp", plant="surrogate")
    df = r.steps
    cfg = load_scenario("B").empc_config()
    J = 0.0
    up = np.array([df["p_im_trg_kpa"][0], df["chi_trg"][0], df["w_trg_mg"][0]])
    for k in range(len(df) - 1):
        u = np.array([df["u_p_im_kpa"][k], df["u_chi"][k], df["u_w_inj_mg"][k]])
        du = u - up
        J += cfg.alpha * (df["p_im_trg_kpa"][k] - u[0]) ** 2 + cfg.beta * (df["chi_trg"][k] - u[1]) ** 2
        J += cfg.gamma * abs(df["w_trg_mg"][k] - u[2]) + float(du @ np.diag(cfg.R) @ du)
        J += cfg.eta * abs(df["nox_ppm"][k + 1])
        up = u
    assert closed_loop_cost(df, cfg) == pytest.approx(J, rel=1e-12)
    assert r.summary["closed_loop_cost"] == pytest.approx(J, rel=1e-12)


@pytest.mark.parametrize("backend", ["osqp", "qpsolvers:daqp"])
def test_condensed_form_gives_the_sparse_closed_loop(tiny_cycle, backend):
    a = run_empc(tiny_cycle, backend=backend, form="sparse", tol="high", plant="surrogate")
    b = run_empc(tiny_cycle, backend=backend, form="condensed", tol="high", plant="surrogate")
    assert b.summary["statuses"] == {"optimal": len(b.steps)}
    np.testing.assert_allclose(b.steps["u_p_im_kpa"], a.steps["u_p_im_kpa"], rtol=1e-5, atol=1e-4)
    assert b.summary["closed_loop_cost"] == pytest.approx(a.summary["closed_loop_cost"], rel=1e-5)


def test_the_empc_qp_condenses_to_the_formulas(tiny_cycle):
    """The one condenser on the EMPC's scaled velocity-form QPs (what CondensingSolver hands the backend)."""
    from test_condensed import _reference

    from lmpc.qp.condensed import condense

    r = run_empc(tiny_cycle, backend="osqp", plant="surrogate", record_qps_every=10)
    assert len(r.qp_records) >= 2
    for rec in r.qp_records[:2]:
        c = condense(rec["qp"])
        ref = _reference(rec["qp"])
        for k in ("H", "h", "G", "l", "u"):
            np.testing.assert_allclose(getattr(c, k), ref[k], rtol=1e-10, atol=1e-10)
        assert c.constant == pytest.approx(ref["constant"], rel=1e-10, abs=1e-10)


def test_bench_solvers_cli_smoke(tmp_path, capsys):
    from lmpc.cli import main

    rc = main(["study", "solvers", "--plant", "surrogate", "--backends", "osqp", "--cycles", "case-study",
               "--no-cold", "--export-every", "0", "--no-figures", "--cpu", "-1", "--no-progress", "--out",
               str(tmp_path)])
    assert rc == 0
    js = json.loads((tmp_path / "solvers.json").read_text())
    assert [r["backend"] for r in js["results"]] == ["ipopt", "osqp"]
    assert "failures" in capsys.readouterr().out
