"""The public API: ``import lmpc`` gives the nouns lazily and stays light; ``lmpc.plot`` draws the paper-style
figures from run tables."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

import lmpc

HEAVY = ("torch", "casadi", "osqp", "clarabel", "qpsolvers", "cvxpy", "matplotlib")
NOUNS = ("OCP", "Affine", "Param", "LinearizedMPC", "NMPC", "simulate", "run_closed_loop", "load_cycle",
         "load_scenario", "load_rnn", "load_fnn", "default_rnn", "SolveStatus", "ControlStep", "EconomicMPC",
         "AirpathMPC", "LinearModel", "CasadiModel", "SimulationResult")


def test_nouns_are_attributes_and_stay_light():
    code = ("import sys, lmpc\n"
            f"objs = [getattr(lmpc, n) for n in {NOUNS!r}] + [lmpc.plot, lmpc.examples]\n"
            f"print(','.join(m for m in {HEAVY!r} if m in sys.modules))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_nouns_are_the_library_objects():
    from lmpc.control.base import ControlStep
    from lmpc.mpc import LinearizedMPC
    from lmpc.qp.problem import SolveStatus

    assert lmpc.LinearizedMPC is LinearizedMPC
    assert lmpc.SolveStatus is SolveStatus and lmpc.ControlStep is ControlStep   # one type, re-exported
    assert str(lmpc.SolveStatus.OPTIMAL) == "optimal"
    assert set(NOUNS) <= set(dir(lmpc)) and set(NOUNS) <= set(lmpc.__all__)
    with pytest.raises(AttributeError, match="no_such_name"):
        lmpc.no_such_name  # noqa: B018


def _table(n=50, shift=0.0):
    import pandas as pd

    t = np.linspace(0.0, 5.0, n)
    return pd.DataFrame({"time_s": t, "nox_ppm": 300 + 50 * np.sin(t) + shift, "soot_pct": 2 + np.cos(t),
                         "p_im_kpa": 150 + t, "p_im_trg_kpa": 151 + t, "p_im_adj_kpa": 149 + t,
                         "chi_egr": 0.2 + 0 * t, "chi_trg": 0.21 + 0 * t, "chi_adj": 0.19 + 0 * t,
                         "w_inj_mg": 50 + t, "w_inj_trg_mg": 51 + t, "w_inj_adj_mg": 50 + t,
                         "u_egr": 20 + t, "u_egr_act": 20 + t, "u_vgt": 60 - t, "u_vgt_act": 60 - t})


def test_plot_functions_draw_and_save(tmp_path):
    pytest.importorskip("matplotlib")
    base, a, b = _table(), _table(shift=-10), _table(shift=-20)
    fig = lmpc.plot.emissions({"A": a, "B": b}, base, soot_limit=2.5, window=(1.0, 4.0),
                              path=tmp_path / "em.png")
    assert (tmp_path / "em.png").stat().st_size > 1000
    axes = fig.get_axes()
    assert len(axes) == 4                                  # 2 scenarios x (NOx, soot)
    x = axes[0].get_lines()[1].get_xdata()
    assert x.min() >= 1.0 and x.max() <= 4.0               # the window cuts the table
    assert len(lmpc.plot.setpoints(a).get_axes()) == 3
    assert len(lmpc.plot.actuators(a, base).get_axes()) == 2
    with pytest.raises(ValueError, match="runs is empty"):
        lmpc.plot.emissions({})


def test_plot_closed_loop_of_a_user_model():
    pytest.importorskip("matplotlib")
    from lmpc.mpc import ClosedLoop

    r = ClosedLoop(t=np.arange(11) * 0.1, x=np.zeros((11, 2)), u=np.ones((10, 1)), status=["optimal"] * 10,
                   fallbacks=[None] * 10, iterations=np.zeros(10, int))
    fig = lmpc.plot.closed_loop({"a": r, "b": r}, reference=np.ones(10), names=["c", "T", "Tc"])
    axes = fig.get_axes()
    assert [a.get_ylabel() for a in axes] == ["c", "T", "Tc"]
    assert len(axes[0].get_lines()) == 3                   # two runs + the reference


def test_plots_take_a_loop_result_and_older_column_names():
    """The figures read the vocabulary's names, from a SimulationResult too; older spellings still plot."""
    pytest.importorskip("matplotlib")
    from lmpc.result import SimulationResult

    t = np.linspace(0.0, 2.0, 20)
    res = SimulationResult(t=t, signals={"p_im_kpa": 150 + t, "p_im_trg_kpa": 151 + t, "p_im_ref_kpa": 149 + t,
                                         "chi_egr": 0.2 + 0 * t, "chi_ref": 0.19 + 0 * t, "w_inj_mg": 50 + t,
                                         "u_egr_cmd": 20 + t, "u_egr_act": 20 + t})
    fig = lmpc.plot.setpoints(res)
    ax = fig.get_axes()
    assert [len(a.get_lines()) for a in ax] == [3, 2, 1]
    assert ax[0].get_ylabel() == "p_im [kPa]" and ax[2].get_ylabel() == "w_inj [mg/stroke]"
    old = _table()                                 # p_im_adj_kpa, chi_adj, w_inj_adj_mg: read as *_ref*
    assert [len(a.get_lines()) for a in lmpc.plot.setpoints(old).get_axes()] == [3, 3, 3]
    assert len(lmpc.plot.actuators(res).get_axes()[0].get_lines()) == 2     # position and command
