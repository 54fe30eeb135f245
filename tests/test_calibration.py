"""Baseline calibration maps (lmpc.engine.calibration): round trip, bounds, smoothness, regeneration, files."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from lmpc.engine import calibration as cal
from lmpc.errors import ConfigurationError, ModelLoadError

# tolerances of the round trip: at grid points the set-points ARE steady states at the stored actuators
# (solver accuracy); off grid the spline of the set-points is compared with the steady state at the
# spline of the actuators (interpolation error)
GRID_TOL = {"p_im_kpa": 0.05, "chi_egr": 1e-3}
OFFGRID_TOL = {"p_im_kpa": 6.0, "chi_egr": 0.03}


@pytest.fixture(scope="module")
def maps():
    return cal.default_maps()


def _ss(n, w, ue, uv, x0=None):
    from lmpc.engine.steady import steady_state

    return steady_state(float(n), float(w), float(ue), float(uv), x0=x0)


def test_default_maps_cached_and_shapes(maps):
    assert cal.default_maps() is maps
    assert maps.n_grid[0] == 500 and maps.n_grid[-1] == 2000
    assert maps.w_grid[0] <= 1 and maps.w_grid[-1] >= 250
    p, chi = maps.setpoints(np.array([800.0, 1500.0]), np.array([50.0, 110.0]))
    ue, uv = maps.actuators(1500.0, np.array([[50.0], [100.0]]))
    assert p.shape == chi.shape == (2,)
    assert ue.shape == uv.shape == (2, 1)
    assert np.isscalar(maps.evaluate("u_egr", 1500.0, 100.0)) or np.ndim(maps.evaluate("u_egr", 1500.0, 100.0)) == 0


def test_round_trip_at_grid_points(maps):
    """Steady states warm-started along each fuel row, as the generator does: the plant has a second
    equilibrium at a few low-load points (w = 30 mg, 1400-1900 rpm: a cold start settles 1-4 kPa higher),
    see docs/calibration.md."""
    N, W = maps.n_grid, maps.w_grid
    for i in (0, 4, 7, 10, 15):
        x0 = None
        for j in range(W.size):
            ue, uv = maps.actuators(N[i], W[j])
            p, chi = maps.setpoints(N[i], W[j])
            ss = _ss(N[i], W[j], ue, uv, x0=x0)
            x0 = ss.x
            o = ss.outputs
            assert abs(o["p_im"] / 1e3 - p) < GRID_TOL["p_im_kpa"], (N[i], W[j])
            assert abs(o["x_egr"] - chi) < GRID_TOL["chi_egr"], (N[i], W[j])


@pytest.mark.parametrize("n, w", [(750.0, 40.0), (1150.0, 90.0), (1450.0, 160.0), (1850.0, 65.0),
                                  (1650.0, 215.0)])
def test_round_trip_off_grid(maps, n, w):
    ue, uv = maps.actuators(n, w)
    p, chi = maps.setpoints(n, w)
    o = _ss(n, w, ue, uv).outputs
    assert abs(o["p_im"] / 1e3 - p) < OFFGRID_TOL["p_im_kpa"]
    assert abs(o["x_egr"] - chi) < OFFGRID_TOL["chi_egr"]


def test_bounds_and_lambda(maps):
    d = maps.data
    assert np.all((d["u_egr"] >= 0) & (d["u_egr"] <= 80))
    assert np.all((d["u_vgt"] >= 20) & (d["u_vgt"] <= 100))
    assert np.all((d["chi_egr"] >= 0) & (d["chi_egr"] <= 0.5))
    cfg = cal.CalibrationConfig(**{k: tuple(v) if isinstance(v, list) else v
                                   for k, v in maps.manifest["config"].items()})
    ok = d["mode"] == 0
    assert ok.sum() > 0.8 * ok.size
    assert np.all(d["lambda_O"][ok] >= cfg.lambda_min - 0.02)
    ei_trg = cfg.nox_target(d["w_grid"])[None, :] * np.ones(ok.shape)
    assert np.all(d["ei_nox_gkg"][ok] <= 1.02 * ei_trg[ok])
    # dense queries stay within the bounds (clipped), also outside the grid
    n = np.linspace(300, 2300, 41)[:, None]
    w = np.linspace(-10, 300, 33)[None, :]
    for name, (lo, hi) in cal.MAP_BOUNDS.items():
        v = maps.evaluate(name, n, w)
        assert np.all((v >= lo) & (v <= hi)) and np.all(np.isfinite(v))


def test_clipping_outside_grid(maps):
    a = maps.setpoints(2500.0, 400.0)
    b = maps.setpoints(2000.0, maps.w_grid[-1])
    assert np.allclose(a, b)
    dn, dw = maps.gradient("p_im_kpa", 2500.0, 100.0)
    assert dn == 0.0 and dw != 0.0


def test_smoothness(maps):
    """Second differences on a fine grid are bounded (no kinks, no ringing) and the gradient is continuous."""
    n = np.linspace(500, 2000, 301)
    # above 20 mg; below it the maps change steeply by design (fuel cut-off: VGT open, little EGR)
    w = np.linspace(20.0, 250, 231)
    limits = {"p_im_kpa": 0.5, "chi_egr": 0.004, "u_egr": 1.5, "u_vgt": 1.5}  # per (5 rpm or 1 mg)^2 step
    for name, lim in limits.items():
        Z = maps.evaluate(name, n[:, None], w[None, :])
        d2n = np.abs(np.diff(Z, 2, axis=0)).max()
        d2w = np.abs(np.diff(Z, 2, axis=1)).max()
        assert d2n < lim and d2w < lim, (name, d2n, d2w)
    # gradient of a C2 spline is continuous: analytic gradient matches central differences
    for name in cal.MAP_NAMES:
        for n0, w0 in ((1234.0, 77.0), (1666.0, 190.0), (900.0, 130.0)):
            dn, dw = maps.gradient(name, n0, w0)
            fd_n = (maps.evaluate(name, n0 + 0.01, w0) - maps.evaluate(name, n0 - 0.01, w0)) / 0.02
            fd_w = (maps.evaluate(name, n0, w0 + 0.001) - maps.evaluate(name, n0, w0 - 0.001)) / 0.002
            assert dn == pytest.approx(fd_n, rel=1e-3, abs=1e-6)
            assert dw == pytest.approx(fd_w, rel=1e-3, abs=1e-6)


def test_optimiser_reproduces_stored_point(maps):
    i, j = 10, 8  # 1500 rpm, 100 mg
    n, w = maps.n_grid[i], maps.w_grid[j]
    cfg = cal.CalibrationConfig(**{k: tuple(v) if isinstance(v, list) else v
                                   for k, v in maps.manifest["config"].items()})
    r = cal.optimise_point(n, w, cfg)
    assert r.mode == maps.data["mode"][i, j] == 0
    assert r.u_egr == pytest.approx(maps.data["u_egr_opt"][i, j], abs=0.5)
    assert r.u_vgt == pytest.approx(maps.data["u_vgt_opt"][i, j], abs=0.5)
    assert r.outputs["lambda_O"] >= cfg.lambda_min - 1e-6
    assert r.outputs["ei_nox_gkg"] <= cfg.nox_target(w) * (1 + 1e-5)


def test_whittaker_smoother_properties():
    rng = np.random.default_rng(1)
    Z = rng.normal(size=(8, 7))
    assert np.allclose(cal.whittaker_smooth_2d(Z, 0.0), Z)
    plane = np.add.outer(np.arange(8.0), 2 * np.arange(7.0))
    assert np.allclose(cal.whittaker_smooth_2d(plane, 10.0), plane)  # planes are not penalised
    S = cal.whittaker_smooth_2d(Z, 5.0)
    assert np.abs(np.diff(S, 2, axis=0)).sum() < np.abs(np.diff(Z, 2, axis=0)).sum()


def test_config_validation():
    with pytest.raises(ConfigurationError, match="lambda_min"):
        cal.CalibrationConfig(lambda_min=0.5)
    with pytest.raises(ConfigurationError, match="w_grid"):
        cal.CalibrationConfig(w_grid=(1.0, 2.0))
    with pytest.raises(ConfigurationError, match="map name"):
        cal.default_maps().evaluate("nox", 1000.0, 50.0)


def test_missing_and_corrupt_files(tmp_path):
    with pytest.raises(ModelLoadError, match="missing"):
        cal.load_maps(tmp_path)
    for f in (cal.DATA_FILE, cal.MANIFEST_FILE):
        shutil.copy(cal.MAPS_DIR / f, tmp_path / f)
    cal.load_maps(tmp_path)  # a faithful copy loads
    raw = bytearray((tmp_path / cal.DATA_FILE).read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    (tmp_path / cal.DATA_FILE).write_bytes(bytes(raw))
    with pytest.raises(ModelLoadError, match="does not match its manifest"):
        cal.load_maps(tmp_path)
    (tmp_path / cal.MANIFEST_FILE).write_text("{not json", encoding="utf-8")
    with pytest.raises(ModelLoadError, match="not valid JSON"):
        cal.load_maps(tmp_path)


def test_manifest_contents():
    m = json.loads((cal.MAPS_DIR / cal.MANIFEST_FILE).read_text(encoding="utf-8"))
    for key in ("method", "config", "summary", "versions", "files", "assumption", "envelope"):
        assert key in m
    assert m["config"]["lambda_min"] == 1.5


def test_plot_maps(tmp_path, maps):
    pytest.importorskip("matplotlib")
    out = tmp_path / "maps.png"
    fig = maps.plot(out)
    assert out.is_file() and out.stat().st_size > 10_000
    import matplotlib.pyplot as plt

    plt.close(fig)


def test_import_is_light():
    import subprocess
    import sys

    code = ("import sys, lmpc.engine, lmpc.engine.calibration, lmpc.engine.envelope; "
            "bad = [m for m in ('casadi', 'matplotlib') if m in sys.modules]; print(bad); sys.exit(bool(bad))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
