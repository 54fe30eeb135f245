"""The real-time loop on 2 cores: bookkeeping, late results, the anytime fallback, budgets, the search.

Runs are a few simulated seconds at a high speed-up with cheap controllers; the assertions are on logic
(what is applied when, what counts as a miss), never on wall-time performance.
"""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from lmpc.control.baseline import MapFeedforward, MapSupervisor
from lmpc.cycles import load_cycle
from lmpc.errors import ConfigurationError, SolverError
from lmpc.sim import SimulationResult, run_closed_loop
from lmpc.sim import realtime as rtm
from lmpc.sim.loop import LoopCore

pytestmark = pytest.mark.skipif(not hasattr(os, "fork"), reason="the real-time loop needs fork")
CORES = (0, 1) if hasattr(os, "sched_getaffinity") and {0, 1} <= os.sched_getaffinity(0) else None


@pytest.fixture(scope="module")
def whtc():
    return load_cycle("whtc")


class _CountingSupervisor:
    """Map set-points, but p_im_ref = 150 + k (k = call count) so each result is recognisable; sleeps ``delay``."""

    def __init__(self, delay: float = 0.0, raise_at: int | None = None) -> None:
        self.inner = MapSupervisor()
        self.maps = self.inner.maps
        self.delay = delay
        self.raise_at = raise_at
        self.k = 0
        self.keys: list[set] = []

    def reset(self, measurement, references):
        self.k = 0

    def step(self, measurement, references):
        s = self.inner.step(measurement, references)
        self.keys.append(set(measurement))
        if self.raise_at is not None and self.k >= self.raise_at:
            raise RuntimeError("boom")
        if self.delay:
            time.sleep(self.delay)
        s.u = np.array([150.0 + self.k, s.u[1], s.u[2]])
        self.k += 1
        return s


def test_budgets_and_validation():
    b = rtm.realtime_budgets(4.0, 0.5)
    assert b.airpath_deadline_s == pytest.approx(0.005) and b.supervisor_deadline_s == pytest.approx(0.025)
    assert b.plant_period_s == pytest.approx(0.00125)
    assert b.airpath_time_limit_s == pytest.approx(0.5 * 0.005 / 2)      # two QPs per airpath step
    assert b.supervisor_time_limit_s == pytest.approx(0.0125)
    for bad in ({"speedup": 0}, {"speedup": float("nan")}, {"budget_fraction": 0.0}, {"budget_fraction": 1.5}):
        with pytest.raises(ConfigurationError):
            rtm.realtime_budgets(**{"speedup": 1.0, "budget_fraction": 0.5, **bad})


def test_bad_cores_rejected(whtc):
    with pytest.raises(ConfigurationError, match="cores"):
        rtm.run_realtime(whtc, MapFeedforward(), MapSupervisor(), cores=(0, 4096), duration=0.1, progress=False)
    with pytest.raises(ConfigurationError, match="speedup"):
        rtm.run_realtime(whtc, MapFeedforward(), MapSupervisor(), speedup=-1, duration=0.1, progress=False)


def test_supervisor_measurement_carries_empc_keys(whtc):
    sup = _CountingSupervisor()
    run_closed_loop(whtc, MapFeedforward(), supervisor=sup, t_start=100.0, duration=0.3, progress=False)
    for k in ("nox_ppm", "soot_pct", "N_e", "w_inj_trg", "x", "p_im_kpa"):
        assert all(k in keys for keys in sup.keys), k


def test_simulated_loop_is_the_core_driven_in_sim_time(whtc):
    """run_closed_loop == driving LoopCore by hand (one implementation of the tick)."""
    a = run_closed_loop(whtc, MapFeedforward(), t_start=50.0, duration=1.0, progress=False)
    core = LoopCore(whtc, MapFeedforward(), t_start=50.0, duration=1.0)
    for i in range(core.n_steps + 1):
        if core.is_supervisor_tick(i):
            core.run_supervisor(i)
        core.tick(i)
    b = core.result(1.0)
    for k in a.signals:
        np.testing.assert_array_equal(a[k], b[k])


def test_realtime_bookkeeping_and_save(whtc, tmp_path):
    res = rtm.run_realtime(whtc, MapFeedforward(), MapSupervisor(), speedup=5.0, t_start=100.0, duration=2.0,
                           cores=CORES, progress=False, lead_s=0.1)
    rt = res.realtime
    tasks = {r["task"]: r for r in res.timing_table()}
    assert set(tasks) == set(rtm.TASKS)
    for r in tasks.values():
        for k in ("deadline_misses", "latency_ms_p50", "latency_ms_p99", "jitter_ms_p99", "cpu_use"):
            assert k in r
    n = int(round(2.0 / 0.005))
    assert tasks["plant"]["releases"] == n + 1
    assert tasks["airpath"]["releases"] == len(res.layers["airpath"]["t"]) == n // 4
    sup = tasks["supervisor"]
    assert sup["releases"] == n // 20
    assert sup["releases"] == sup["completed"] + sup["skipped_releases"] + sup["unfinished"]
    assert sup["deadline_misses"] >= sup["late_results"] + sup["skipped_releases"]
    # airpath rows: latency >= jitter >= 0 (the step starts after its release, ends after it starts)
    lay = res.layers["airpath"]
    assert np.all(lay["latency_ms"] >= lay["jitter_ms"]) and np.all(lay["jitter_ms"] >= 0)
    assert np.array_equal(lay["deadline_miss"].astype(bool), lay["latency_ms"] > tasks["airpath"]["deadline_ms"])
    assert tasks["airpath"]["deadline_misses"] == int(np.sum(lay["deadline_miss"].astype(bool)))
    # every applied supervisor result was applied at or after its release
    st = res.layers["supervisor"]
    ok = np.isfinite(st["applied_t"])
    assert np.all(st["applied_t"][ok] >= st["t"][ok] - 1e-12)
    assert rt["budgets"]["speedup"] == 5.0 and "main" in rt["cpu"]
    assert rt["no_miss"] == (tasks["airpath"]["deadline_misses"] + sup["deadline_misses"] == 0)
    res.save(tmp_path / "rt")
    back = SimulationResult.load(tmp_path / "rt")
    assert set(back.layers) == {"airpath", "supervisor", "plant"}
    assert back.realtime["tasks"]["supervisor"]["releases"] == sup["releases"]
    if CORES is not None:
        assert os.sched_getaffinity(0) == {0, 1} | os.sched_getaffinity(0)   # affinity restored


def test_late_result_is_applied_when_it_arrives(whtc):
    """A supervisor that takes twice its deadline: its results are late, applied on arrival, set-points held."""
    speedup = 10.0
    deadline = 0.1 / speedup
    sup = _CountingSupervisor(delay=2.0 * deadline)
    res = rtm.run_realtime(whtc, MapFeedforward(), sup, speedup=speedup, t_start=100.0, duration=2.0, cores=CORES,
                           progress=False, lead_s=0.1)
    rt = res.realtime["tasks"]["supervisor"]
    st = res.layers["supervisor"]
    rows = np.isfinite(st["applied_t"])
    assert rows.sum() >= 3
    assert rt["late_results"] >= 3 and rt["deadline_misses"] >= rt["late_results"]
    assert rt["skipped_releases"] >= 1                       # it overran: older requests dropped
    late = rows & (st["deadline_miss"] == 1)
    assert np.all(st["latency_ms"][late] > 1e3 * deadline)
    # each result is applied at the first plant tick that polls after it arrived: the tick that applied it
    # received it (start <= arrival <= end), after it was done; the tick before started before it was done
    pl = res.layers["plant"]
    i_app = np.rint((st["applied_t"][rows] - pl["t"][0]) / 0.005).astype(int)
    done, arr = st["done_s"][rows], st["arrived_s"][rows]
    assert np.all(arr >= done)
    assert np.all((pl["start_s"][i_app] <= arr) & (arr <= pl["end_s"][i_app]))
    assert np.all(pl["start_s"][i_app - 1] < done + 0.005)
    assert np.all(st["applied_t"][rows] > st["t"][rows])
    # the logged set-point switches to each result's value exactly at its applied time, and holds before
    t, pref = res.t, res["p_im_ref_kpa"]
    vals = st["p_im_ref_kpa"][rows]
    app = st["applied_t"][rows]
    for j in range(1, len(vals) - 1):
        between = (t >= app[j - 1] + 1e-9) & (t < app[j] - 1e-9)
        if between.any():
            assert np.allclose(pref[between], vals[j - 1])
        at = np.argmin(np.abs(t - app[j]))
        if abs(t[at] - app[j]) < 1e-9:
            assert pref[at] == pytest.approx(vals[j])


def test_supervisor_exception_is_raised(whtc):
    sup = _CountingSupervisor(raise_at=2)
    with pytest.raises(SolverError, match="boom"):
        rtm.run_realtime(whtc, MapFeedforward(), sup, speedup=10.0, t_start=100.0, duration=2.0, cores=CORES,
                         progress=False, lead_s=0.05)
    if CORES is not None:
        assert {0, 1} <= os.sched_getaffinity(0)


def test_apply_and_find_time_limits():
    from lmpc.control.airpath import AirpathMPC

    ap = AirpathMPC()
    notes = rtm.apply_time_limits(ap, 0.004)
    assert len(notes) == 2 and all("time_limit=0.004" in v for v in notes.values())
    assert set(rtm.find_time_limits(ap).values()) == {0.004}
    notes = rtm.apply_time_limits(ap, 0.01)                     # a tighter existing limit is kept
    assert all("kept" in v for v in notes.values())
    ap2 = AirpathMPC(solver_options={"time_limit": 0.002})
    assert set(rtm.find_time_limits(ap2).values()) == {0.002}


def test_solve_over_budget_triggers_anytime_fallback(whtc):
    """A budget far below the solve time: OSQP stops on its time limit and the shifted plan is applied."""
    pytest.importorskip("osqp")
    try:
        ap, sup = rtm.build_controllers("B", variant="rti", solver="osqp", speedup=1.0, budget_fraction=1e-7)
    except ConfigurationError as exc:          # no shipped RNN
        pytest.skip(str(exc))
    assert list(rtm.find_time_limits(sup).values()) == [pytest.approx(1e-8)]
    res = rtm.run_realtime(whtc, ap, sup, speedup=5.0, t_start=100.0, duration=2.0, cores=CORES, progress=False,
                           budget_fraction=1e-7, warmup=0)
    rt = res.realtime["tasks"]
    st = res.layers["supervisor"]
    timed = np.isfinite(st["applied_t"])
    hit = timed & (st["status"] == "time_limit")
    assert hit.sum() >= 1 and rt["supervisor"]["time_limit_hits"] >= 1
    assert set(st["fallback"][hit]) == {"shift"}
    assert rt["airpath"]["time_limit_hits"] >= 1
    lay = res.layers["airpath"]
    tl = (lay["ff_status"] == "time_limit") | (lay["fb_status"] == "time_limit")
    assert all(("shift" in f) for f in lay["fallback"][tl])
    assert np.all(np.isfinite(res["u_egr_cmd"])) and np.all(np.isfinite(res["p_im_ref_kpa"]))


def test_speedup_search_logic(monkeypatch):
    """Ascent by doubling, then bisection; the fake run misses above 5x."""
    calls = []

    class _Res:
        def __init__(self, s):
            miss = int(s > 5.0)
            task = {"deadline_misses": miss, "time_limit_hits": 0, "latency_ms_p99": 1.0}
            self.config = {"realtime": {"no_miss": not miss, "cpu": {"main": {"cpu_use": 0.1}},
                                        "tasks": {"airpath": task, "supervisor": dict(task, deadline_misses=0),
                                                  "plant": task}}}

    def fake(cycle, ap, sup, *, speedup, **kw):
        calls.append(speedup)
        return _Res(speedup)

    monkeypatch.setattr(rtm, "run_realtime", fake)
    out = rtm.max_speedup_no_miss(lambda s: (None, None), None, start=1.0, refine=3)
    assert out["tasks"] == ["airpath", "supervisor"]
    assert calls[:4] == [1.0, 2.0, 4.0, 8.0]
    assert 4.0 <= out["max_speedup_no_miss"] <= 5.0 < out["first_miss_speedup"] <= 8.0
    assert out["max_speedup_no_miss_no_timeout"] == out["max_speedup_no_miss"]
    calls.clear()
    out = rtm.max_speedup_no_miss(lambda s: (None, None), None, start=16.0, refine=0)
    assert calls == [16.0, 8.0, 4.0] and out["max_speedup_no_miss"] == 4.0


def test_pipe_latency_measured():
    out = rtm.pipe_latency(n=200, cores=CORES)
    assert out["oneway_ms_p50"] > 0 and out["oneway_ms_p99"] >= out["oneway_ms_p50"]


def test_speedup_search_on_one_task(monkeypatch):
    class _Res:
        def __init__(self, s):
            ap = {"deadline_misses": int(s > 1.5), "time_limit_hits": 0, "latency_ms_p99": 1.0}
            sup = {"deadline_misses": int(s > 6.0), "time_limit_hits": 0, "latency_ms_p99": 1.0}
            self.config = {"realtime": {"no_miss": s <= 1.5, "cpu": {"main": {"cpu_use": 0.1}},
                                        "tasks": {"airpath": ap, "supervisor": sup, "plant": ap}}}

    monkeypatch.setattr(rtm, "run_realtime", lambda cycle, ap, sup, *, speedup, **kw: _Res(speedup))
    out = rtm.max_speedup_no_miss(lambda s: (None, None), None, refine=0, tasks=("supervisor",))
    assert out["max_speedup_no_miss"] == 4.0 and out["first_miss_speedup"] == 8.0


def test_realtime_forwards_the_estimator_to_the_loop(whtc):
    """run_realtime(estimator=...) runs the block in the main process; both controllers read the estimate."""
    from lmpc.estimation import EstimatorBlock

    sup = _CountingSupervisor()
    block = EstimatorBlock("ekf", seed=2, x0_error=[0.1, 0.1, -0.2, -0.2, 0.1, 0, 0, 0])
    res = rtm.run_realtime(whtc, MapFeedforward(), sup, speedup=2.0, t_start=100.0, duration=1.0, cores=CORES,
                           progress=False, lead_s=0.1, emissions="em1", estimator=block)
    tab = res.layers["estimator"]
    assert len(tab["t"]) == 50 and np.all(np.isfinite(tab["total_ms"]))       # every airpath tick after t0
    assert res.config["estimator"]["sensors"]["seed"] == 2
    assert abs(tab["est_X_Oim"][0] - tab["true_X_Oim"][0]) > 0.01             # the estimate, not the plant
    assert set(res.layers) == {"airpath", "supervisor", "plant", "estimator"}


# ------------------------------------------------------------------------------------------ lmpc bench realtime
def test_bench_realtime_unknown_config_is_a_clear_error():
    from lmpc.bench.realtime import run

    with pytest.raises(ConfigurationError, match="--configs: unknown \\['rti-osqp'\\]"):
        run(configs="rti-osqp")


def test_bench_realtime_short_run_without_search(capsys):
    import json

    from lmpc.bench.realtime import main

    assert main(["--t-start", "100", "--excerpt", "1", "--no-search", "--configs", "rti+osqp", "--speedup", "2"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["benchmark"] == "realtime" and set(out["runs"]) == {"rti+osqp"}
    assert {r["task"] for r in out["rows"]} >= {"airpath", "supervisor"}
    assert all(r["config"] == "rti+osqp" and r["max_speedup_no_miss"] is None for r in out["rows"])
