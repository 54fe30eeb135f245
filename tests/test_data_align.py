"""Time alignment of the analyser channels (lmpc.data.align): known answers, segments, errors."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from lmpc.data.align import DEFAULT_ALIGNMENT, Alignment, align_channel, align_emissions
from lmpc.engine.emissions import NOX_SENSOR, SensorChannel, SensorDynamics
from lmpc.errors import ConfigurationError, DataError


def _measure(t, u, channel):
    sd = SensorDynamics(channels={"nox_ppm": channel})
    return sd.apply(t, {"nox_ppm": u})["nox_ppm_meas"]


def test_ramp_through_the_analyser_is_recovered_exactly():
    # a first-order lag turns a ramp a t into a (t - d - tau) after its transient; the Savitzky-Golay fit of a
    # line is exact, so shift + compensation return the ramp itself
    t = np.arange(0.0, 30.0001, 0.1)
    u = 100.0 + 20.0 * t
    y = _measure(t, u, NOX_SENSOR)
    assert np.abs(y - u)[100:].max() > 15.0                          # the raw analyser is 0.9 s late
    al = align_channel(y, 0.1, Alignment(NOX_SENSOR.delay_s, NOX_SENSOR.tau_s, 11, 2))
    np.testing.assert_allclose(al[100:290], u[100:290], rtol=0, atol=1e-6)


def test_smooth_signal_is_aligned_better_than_shifted():
    t = np.arange(0.0, 60.0001, 0.1)
    u = 300.0 + 150.0 * np.sin(2 * np.pi * t / 8.0) + 80.0 * np.sin(2 * np.pi * t / 3.1)
    y = _measure(t, u, NOX_SENSOR)
    shift_only = align_channel(y, 0.1, Alignment(0.2, 0.0))
    full = align_channel(y, 0.1, DEFAULT_ALIGNMENT["nox_ppm"])
    err_raw, err_shift, err_full = (np.abs(v - u)[20:-20].mean() for v in (y, shift_only, full))
    assert err_full < 0.15 * err_shift and err_shift < err_raw


def test_clipping_and_zero_lag():
    y = np.array([0.0, 0.0, 0.0, 100.0, 100.0, 100.0, 100.0, 100.0, 100.0, 100.0])
    out = align_channel(y, 0.1, Alignment(0.1, 0.0, 3, 1))
    np.testing.assert_array_equal(out, np.r_[y[1:], y[-1]])          # tau = 0: the shift only
    out = align_channel(y, 0.1, Alignment(0.0, 0.5, 3, 1, max_value=100.0))
    assert out.min() >= 0.0 and out.max() <= 100.0


def test_errors_name_the_problem():
    with pytest.raises(ConfigurationError, match="multiple of dt"):
        align_channel(np.ones(20), 0.1, Alignment(0.15, 0.7))
    with pytest.raises(ConfigurationError, match="window"):
        align_channel(np.ones(20), 0.1, Alignment(0.2, 0.7, window=6))
    with pytest.raises(ConfigurationError, match="polyorder"):
        Alignment(0.2, 0.7, window=5, polyorder=5).validate()
    with pytest.raises(ConfigurationError, match="delay_s"):
        Alignment(-0.1, 0.7).validate()
    with pytest.raises(DataError, match="NaN"):
        align_channel(np.array([1.0, np.nan, 2.0]), 0.1, Alignment(0.2, 0.7))


def test_align_emissions_per_segment_keeps_the_raw_columns():
    t = np.arange(0.0, 20.0001, 0.1)
    u = 200.0 + 100.0 * np.sin(t)
    y = _measure(t, u, SensorChannel(0.2, 0.7))
    df = pd.DataFrame({"time_s": np.r_[t, t], "kind": "transient", "segment": np.r_[np.ones(t.size), 2 * np.ones(t.size)],
                       "nox_ppm": np.r_[y, y[::-1]]})
    out = align_emissions(df.copy(), 0.1, {"nox_ppm": DEFAULT_ALIGNMENT["nox_ppm"]})
    np.testing.assert_allclose(out["nox_ppm_analyser"], df["nox_ppm"])
    a = align_channel(y, 0.1, DEFAULT_ALIGNMENT["nox_ppm"])
    b = align_channel(y[::-1], 0.1, DEFAULT_ALIGNMENT["nox_ppm"])
    np.testing.assert_allclose(out["nox_ppm"].to_numpy(), np.r_[a, b])     # no leakage across the segments
    out2 = align_emissions(df.copy(), 0.1, keep_raw_suffix=None)           # default channels; soot absent
    assert "nox_ppm_analyser" not in out2.columns and "soot_pct" not in out2.columns
