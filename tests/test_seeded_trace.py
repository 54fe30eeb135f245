"""The seeded held-out trace: deterministic, within the plant's range, readable back as a user CSV."""

import numpy as np
import pytest

from lmpc.cycles import PLANT_N_MAX, PLANT_N_MIN, load_cycle, seeded_trace
from lmpc.errors import ConfigurationError


def test_same_seed_same_trace_and_other_seed_differs():
    a, b, c = seeded_trace(3, 120.0), seeded_trace(3, 120.0), seeded_trace(4, 120.0)
    np.testing.assert_array_equal(a.w_inj_trg, b.w_inj_trg)
    np.testing.assert_array_equal(a.n_e, b.n_e)
    assert not np.array_equal(a.n_e, c.n_e)


def test_trace_is_within_the_plant_and_has_motoring_and_load():
    cyc = seeded_trace(11, 900.0)
    assert cyc.duration == pytest.approx(900.0)
    assert PLANT_N_MIN <= cyc.n_e.min() and cyc.n_e.max() <= PLANT_N_MAX
    assert np.all(cyc.w_inj_trg[cyc.motoring] == 0.0)
    assert 0.02 < cyc.motoring.mean() < 0.3
    assert cyc.w_inj_trg.max() > 150.0          # high-load segments are present
    assert np.all(cyc.torque[cyc.motoring] < 0)


def test_named_loader_and_csv_round_trip(tmp_path):
    cyc = load_cycle("seeded-5")
    back = load_cycle(cyc.to_csv(tmp_path / "trace.csv"))
    np.testing.assert_allclose(back.w_inj_trg, cyc.w_inj_trg, rtol=1e-12)
    np.testing.assert_array_equal(back.motoring, cyc.motoring)


def test_bad_arguments_are_named():
    with pytest.raises(ConfigurationError, match="seed"):
        seeded_trace(-1)
    with pytest.raises(ConfigurationError, match="duration_s"):
        seeded_trace(1, 1e9)
