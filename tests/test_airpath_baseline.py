"""PIAirpath: the one PI airpath controller (the closed-loop baseline and the generated data's nominal controller)."""

from __future__ import annotations

import numpy as np
import pytest

from lmpc.control.baseline import PIAirpath
from lmpc.errors import ConfigurationError


def _nominal_reference(seq, kp_v, ki_v, kp_e, ki_e, i_max, dt):
    """The scalar PI law of the data generator's former NominalController (commit ef0a010), written out."""
    i_vgt = i_egr = 0.0
    out = []
    for e_ff, v_ff, e_p, e_c in seq:
        v_raw = v_ff - kp_v * e_p - i_vgt
        g_raw = e_ff + kp_e * e_c + i_egr
        v = min(max(v_raw, 20.0), 100.0)
        g = min(max(g_raw, 0.0), 80.0)
        dv = ki_v * e_p * dt
        if not ((v_raw <= 20.0 and dv > 0) or (v_raw >= 100.0 and dv < 0)):
            i_vgt = float(np.clip(i_vgt + dv, -i_max, i_max))
        de = ki_e * e_c * dt
        if not ((g_raw >= 80.0 and de > 0) or (g_raw <= 0.0 and de < 0)):
            i_egr = float(np.clip(i_egr + de, -i_max, i_max))
        out.append((g, v))
    return np.array(out)


@pytest.mark.parametrize("gains", [(0.0, 0.0, 30.0, 60.0), (0.4, 2.0, 30.0, 60.0)])
def test_control_law_is_the_data_generators_nominal_controller(gains):
    """Bit for bit the generator's former PI law (VGT loop off, the default, and on), saturation included."""
    rng = np.random.default_rng(4)
    n = 400
    seq = np.column_stack([rng.uniform(-5, 85, n), rng.uniform(15, 105, n), rng.normal(0, 20, n),
                           rng.normal(0, 0.1, n)])
    kp_v, ki_v, kp_e, ki_e = gains
    ref = _nominal_reference(seq, kp_v, ki_v, kp_e, ki_e, 30.0, 0.02)
    pi = PIAirpath(None, kp_egr=kp_e, ki_egr=ki_e, kp_vgt=kp_v, ki_vgt=ki_v, dt=0.02, rate_limit=None, i_max=30.0)
    got = np.array([pi.control((a, b), e_c, e_p) for a, b, e_p, e_c in seq])
    assert np.array_equal(got, ref)
    assert np.any(got[:, 0] == 80.0) and np.any(got[:, 1] == 20.0)          # the bounds were reached


def test_conditional_integration_and_rate_limit():
    pi = PIAirpath(None, kp_egr=0.0, ki_egr=100.0, kp_vgt=0.0, ki_vgt=0.0, dt=0.02, rate_limit=(5.0, 5.0))
    pi.reset(u0=(78.0, 50.0))
    u = pi.control((79.0, 50.0), 0.5, 0.0)                     # integrates: +1 % per sample on EGR
    np.testing.assert_allclose(u, [79.0, 50.0])
    np.testing.assert_allclose(pi.integ, [1.0, 0.0])
    for _ in range(3):
        u = pi.control((79.0, 50.0), 0.5, 0.0)
    assert u[0] == 80.0 and pi.integ[0] == pytest.approx(1.0)   # at the bound: the integrator holds
    u = pi.control((79.0, 50.0), -0.5, 0.0)                     # the error reverses: integrates down again
    assert pi.integ[0] == pytest.approx(0.0)
    pi.reset(u0=(10.0, 50.0))
    u = pi.control((40.0, 50.0), 0.0, 0.0)                      # the rate limit: 5 % per sample
    np.testing.assert_allclose(u, [15.0, 50.0])


@pytest.mark.parametrize("kw, match", [({"ki_egr": -1.0}, "gains"), ({"dt": 0.0}, "dt"),
                                       ({"rate_limit": (0.0, 1.0)}, "rate_limit"), ({"i_max": 0.0}, "i_max"),
                                       ({"u_lower": (90.0, 20.0)}, "u_lower")])
def test_bad_settings_raise(kw, match):
    with pytest.raises(ConfigurationError, match=match):
        PIAirpath(None, **kw)
