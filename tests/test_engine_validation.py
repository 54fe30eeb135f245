"""Spec section 5 targets (equations, 15 steady states, step responses, DC map) and the CLI."""

import json

import numpy as np
import pytest

from lmpc.engine.steady import dc_gain, steady_state, steady_states
from lmpc.engine.validation import GROUPS, validate
from lmpc.errors import ConfigurationError


@pytest.mark.parametrize("group", GROUPS)
def test_validation_group_passes(group):
    rows = validate([group])
    failed = [r for r in rows if not r.passed]
    assert rows and not failed, failed[:5]


def test_unknown_group_is_an_error():
    with pytest.raises(ConfigurationError, match="groups"):
        validate(["nope"])


def test_steady_state_residual_and_warm_start():
    ss = steady_state(1500, 110, 80, 75)
    assert ss.converged and ss.residual < 1e-9
    assert ss.x[5] == ss.x[6] == 80 and ss.x[7] == 75
    warm = steady_state(1500, 112, 80, 75, x0=ss.x)
    assert warm.info["method"] == "newton" and warm.settle_s == 0.0
    cold = steady_state(1500, 112, 80, 75)
    np.testing.assert_allclose(warm.x, cold.x, rtol=1e-8)
    batch = steady_states([(1500, 110, e, 60) for e in (0, 20, 40)])
    assert all(s.converged for s in batch) and batch[0]["x_egr"] == 0.0


def test_dc_gain_matches_finite_difference():
    g = dc_gain(steady_state(1500, 110, 40, 30), "W_c", "u_vgt")
    fd = (steady_state(1500, 110, 40, 30.5)["W_c"] - steady_state(1500, 110, 40, 29.5)["W_c"])
    assert g * 1e3 == pytest.approx(1.46, abs=0.02) and g == pytest.approx(fd, rel=1e-3)
    with pytest.raises(ConfigurationError):
        dc_gain(steady_state(1500, 110, 40, 30), "nope", "u_vgt")


def test_cli_validate_and_steady(capsys):
    from lmpc.cli import main

    assert main(["plant", "validate", "--json", "--group", "equations"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["passed"] and d["n_failed"] == 0
    assert main(["plant", "steady", "--speed", "1200", "--fuel", "150", "--egr", "30", "--vgt", "50",
                 "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["outputs"]["M_e"] == pytest.approx(1209.9, rel=3e-3)


def test_bench_plant_short(capsys):
    from lmpc.bench.plant import main

    assert main(["--duration", "20"]) == 0
    d = json.loads(capsys.readouterr().out)
    for k in ("realtime_factor", "wall_s", "peak_rss_mb", "integrator", "dt_s", "n_steps"):
        assert k in d
    assert d["n_steps"] == 4000 and d["check"]["finite"]


@pytest.mark.parametrize("spec", ["no_such_module_xyz:trace", "lmpc.bench.plant:nope", "lmpc.bench.plant:DT_X",
                                  "justaname"])
def test_bench_plant_bad_source_is_a_clear_error(spec):
    from lmpc.bench.plant import main
    from lmpc.errors import ConfigurationError

    with pytest.raises(ConfigurationError, match="--source"):
        main(["--duration", "1", "--source", spec, "--cpu", "-1"])


def test_bench_plant_synthetic_trace_is_seeded():
    from lmpc.bench.plant import synthetic_trace

    a, b, c = synthetic_trace(20.0, seed=1), synthetic_trace(20.0, seed=1), synthetic_trace(20.0, seed=2)
    assert all(np.array_equal(x, y) for x, y in zip(a, b)) and not np.array_equal(a[1], c[1])
    assert 600.0 - 1e-9 <= a[1].min() and a[1].max() <= 1900.0 + 1e-9 and a[2].min() >= 5.0 - 1e-9
