"""The airpath MPC as a composition of two LinearizedMPC reproduces the moves of the pre-composition controller.

``tests/data/airpath_reference.npz`` holds what the airpath MPC of commit ef0a010 (its own linearize ->
update -> solve loop) saw and did on short runs (``tests/data/make_airpath_reference.py`` regenerates it):
case-study windows in the closed loop and set-point steps on the plant.  The tests feed the recorded
measurements and references into today's :class:`~lmpc.control.airpath.AirpathMPC` (call for call, resets
included) and compare every applied command and its feed-forward and feedback parts.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).with_name("data") / "airpath_reference.npz"
REF_KEYS = ("p_im_ref", "chi_ref", "n_e", "w_inj")


@pytest.fixture(scope="module")
def reference():
    with np.load(DATA) as d:
        return {k: d[k] for k in d.files}


def _make(name):
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_airpath_reference", DATA.with_name("make_airpath_reference.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    kw, run = mod.CASES[name]
    return mod.make(kw)


def replay(name, ref):
    """Replay the recorded calls of case ``name`` into a new controller; returns (u, u_ff, u_fb, status, fallback)
    per step and the recorded ones."""
    g = {k.split("/", 1)[1]: v for k, v in ref.items() if k.startswith(name + "/")}
    ctrl = _make(name)
    out = {"u": [], "u_ff": [], "u_fb": [], "status": [], "fallback": []}
    steps = []
    for i, kind in enumerate(g["kind"]):
        meas = {"x": g["x"][i]}
        if kind == 1:
            mu = g["meas_u"][i]
            if np.all(np.isfinite(mu)):
                meas.update(u_egr=mu[0], u_vgt=mu[1])
            u0 = g["u0"][i]
            ctrl.reset(meas, None, u0=None if np.any(np.isnan(u0)) else u0)
            continue
        st = ctrl.step(meas, dict(zip(REF_KEYS, (float(v) for v in g["refs"][i]))))
        steps.append(i)
        out["u"].append(st.u)
        out["u_ff"].append(st.info["u_ff"])
        out["u_fb"].append(st.info["u_fb"])
        out["status"].append(str(st.status))
        out["fallback"].append(st.fallback or "")
    rec = {k: g[k][steps] for k in out}
    return {k: np.array(v) for k, v in out.items()}, rec


@pytest.mark.parametrize("name, atol", [("default", 1e-6), ("long_horizon", 1e-6), ("unreachable", 1e-6),
                                        ("own_setpoint", 1e-6), ("daqp_condensed", 1e-4)])
def test_composition_reproduces_the_previous_moves(reference, name, atol):
    """Same OCPs, same expansion trajectories and Jacobian policy, same backends and warm starts: the moves
    agree with the pre-composition controller's to far below the actuator resolution (0.1 %).  The sparse
    QPs are the same to round-off (1e-6 %); the condensed ones are formed by the reworked condenser of
    :mod:`lmpc.qp.condensed` (one triangular solve), whose different round-off DAQP's exact solves carry
    over a transient (6e-5 % measured)."""
    new, old = replay(name, reference)
    assert len(new["u"]) >= 150
    for key in ("u", "u_ff", "u_fb"):
        np.testing.assert_allclose(new[key], old[key], rtol=0, atol=atol, err_msg=f"{name}: {key}")
    assert new["status"].tolist() == old["status"].tolist()
    assert new["fallback"].tolist() == old["fallback"].tolist()


def test_ipopt_variant_stays_close(reference):
    """The IPOPT variant (two :class:`lmpc.NMPC`): the same NLPs solved to ``tol=1e-4`` from the same warm
    starts; the converged moves agree to the NLP tolerance."""
    new, old = replay("ipopt", reference)
    np.testing.assert_allclose(new["u"], old["u"], rtol=0, atol=1e-2)
    assert new["status"].tolist() == old["status"].tolist()
