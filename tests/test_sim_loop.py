"""The multi-rate closed loop, its result object and the supervisor interface."""

from __future__ import annotations

import numpy as np
import pytest

from lmpc.control.base import ControlStep
from lmpc.control.baseline import MapFeedforward, MapSupervisor, PIAirpath
from lmpc.cycles import load_cycle
from lmpc.sim import SimulationResult, run_closed_loop


@pytest.fixture(scope="module")
def cycle():
    return load_cycle("case-study")


def test_map_supervisor_interface():
    sup = MapSupervisor()
    st = sup.step({}, {"n_e": 1200.0, "w_inj_trg": 100.0})
    p, chi = sup.maps.setpoints(1200.0, 100.0)
    np.testing.assert_allclose(st.u, [p, chi, 100.0])
    assert st.info["p_im_trg_kpa"] == pytest.approx(p)


def test_loop_with_map_feedforward_rates_and_logging(cycle, tmp_path):
    res = run_closed_loop(cycle, MapFeedforward(), t_start=4.0, duration=2.0, progress=False)
    assert res.t[0] == pytest.approx(4.0) and res.t[-1] == pytest.approx(6.0)
    assert np.allclose(np.diff(res.t), 0.02)
    for name in ("p_im_kpa", "chi_egr", "p_im_ref_kpa", "chi_ref", "p_im_trg_kpa", "u_egr_cmd", "w_inj_cmd",
                 "nox_ppm", "soot_pct"):
        assert name in res and np.all(np.isfinite(res[name])), name
    assert len(res.layers["airpath"]["t"]) == 100          # every 20 ms after t0
    assert len(res.layers["supervisor"]["t"]) == 21         # 0.1 s
    assert np.all(res["w_inj_cmd"] <= res["w_inj_limit"] + 1e-9)
    df = res.to_pandas()
    assert df.index.name == "t" and "nox_ppm" in df
    res.save(tmp_path / "run")
    back = SimulationResult.load(tmp_path / "run")
    np.testing.assert_allclose(back["p_im_kpa"], res["p_im_kpa"])
    assert back.config["cycle_hash"] == res.config["cycle_hash"]
    assert set(back.layers) == {"airpath", "supervisor"}


class _NaNController:
    N = 1

    def reset(self, measurement, references, **kw):
        self.k = 0

    def step(self, measurement, references):
        self.k += 1
        u = np.array([np.nan, 50.0]) if self.k % 5 == 0 else np.array([50.0, 40.0])
        return ControlStep(u=u, status="optimal", timings={"total": 0.0})


def test_nonfinite_output_never_reaches_plant(cycle):
    res = run_closed_loop(cycle, _NaNController(), duration=0.5, progress=False, emissions=None)
    assert np.all(np.isfinite(res["u_egr_cmd"]))
    assert len(res.events) >= 4 and res.events[0]["layer"] == "airpath"
    assert any("nonfinite" in f for f in res.layers["airpath"]["fallback"])


def test_pi_baseline_runs(cycle):
    res = run_closed_loop(cycle, PIAirpath(), t_start=4.0, duration=1.0, progress=False)
    assert np.all(np.isfinite(res["u_vgt_cmd"]))
    assert np.all((res["u_egr_cmd"] >= 0) & (res["u_egr_cmd"] <= 80))


def test_airpath_mpc_closed_loop_tip_in(cycle):
    from lmpc.control.airpath import AirpathMPC

    res = run_closed_loop(cycle, AirpathMPC(), t_start=4.0, duration=6.0, progress=False)
    st = res.layer_stats("airpath")
    assert st["fallbacks"] == 0 and set(st["statuses"]) <= {"optimal", "inaccurate"}
    e = np.abs(res["p_im_kpa"] - res["p_im_ref_kpa"])
    assert e[-1] < 3.0                                           # 5 s after the tip-in
    assert np.abs(res["chi_egr"] - res["chi_ref"])[-1] < 5e-3
    for k in ("linearize_ms", "update_ms", "solve_ms", "total_ms", "ff_status", "fb_status"):
        assert k in res.layers["airpath"]


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["qp", "ipopt"])
def test_whole_case_study_and_whtc_excerpt(variant):
    from lmpc.control.airpath import AirpathMPC
    from lmpc.bench.airpath import tracking_metrics

    for name, start, dur in (("case-study", None, None), ("whtc", 100.0, 200.0)):
        cyc = load_cycle(name)
        res = run_closed_loop(cyc, AirpathMPC(variant=variant), t_start=start, duration=dur, progress=False)
        m = tracking_metrics(res)
        assert np.isfinite(m["rmse_pim_kpa"]) and m["rmse_pim_kpa"] < 20.0
        assert res.layer_stats("airpath")["fallbacks"] < 0.01 * len(res.layers["airpath"]["t"])
