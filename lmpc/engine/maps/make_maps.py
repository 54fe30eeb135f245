"""Generate the baseline calibration maps and the engine envelope tables (run once, ~5 min on 1 core).

Usage::

    python -m lmpc.engine.maps.make_maps [--out DIR] [--plot FILE.png]

Writes ``calibration.npz`` (all arrays: the four maps, the raw pointwise optima, diagnostics and the
``env_*`` envelope tables) and the manifest ``calibration.json`` (method, grid, constraints, summary,
package versions, SHA-256 of the npz) atomically into DIR (default: this folder).  The method is
documented in :mod:`lmpc.engine.calibration` and :mod:`lmpc.engine.envelope` and in docs/calibration.md.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from lmpc.engine import calibration as cal
from lmpc.engine import envelope as envm
from lmpc.io import package_versions, sha256_file, write_atomic, write_json_atomic


def _summary(data: dict[str, np.ndarray], cfg: cal.CalibrationConfig) -> dict:
    mode = data["mode"]
    lam = data["lambda_O"]
    ei = data["ei_nox_gkg"]
    W = data["w_grid"][None, :]
    ei_trg = cfg.nox_target(W) * np.ones_like(ei)
    ok = mode == 0
    gk = data["nox_gkwh"]
    mid = (W >= 60) & np.isfinite(gk)
    return {
        "points": int(mode.size),
        "mode_counts": {"optimal": int(np.sum(mode == 0)), "nox_unreachable": int(np.sum(mode == 1)),
                        "lambda_unreachable": int(np.sum(mode == 2))},
        "refined_points": int(np.sum(data["refined"])),
        "max_smoothing_change_pct": {"u_egr": float(np.max(np.abs(data["u_egr"] - data["u_egr_opt"]))),
                                     "u_vgt": float(np.max(np.abs(data["u_vgt"] - data["u_vgt_opt"])))},
        "lambda_O_min_at_mode0_points": float(lam[ok].min()),
        "lambda_O_min_overall": float(lam.min()),
        "ei_nox_over_target_max_at_mode0_points": float(np.max(ei[ok] / ei_trg[ok])),
        "nox_gkwh_range_w_ge_60mg": [float(np.nanmin(gk[mid])), float(np.nanmax(gk[mid]))],
        "chi_egr_range": [float(data["chi_egr"].min()), float(data["chi_egr"].max())],
        "p_im_kpa_range": [float(data["p_im_kpa"].min()), float(data["p_im_kpa"].max())],
    }


def main(argv: list[str] | None = None) -> int:
    """Calibrate the maps, write them to ``--out`` (optionally plot them); return the exit code 0."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=cal.MAPS_DIR, help="output folder (default: %(default)s)")
    ap.add_argument("--plot", type=Path, default=None, help="also save the contour plots to this PNG")
    args = ap.parse_args(argv)
    import logging

    logging.basicConfig(level=logging.INFO, format="  %(message)s")   # the calibration's progress messages

    cfg = cal.CalibrationConfig()
    t0 = time.perf_counter()
    print("calibration grid:", len(cfg.n_grid), "speeds x", len(cfg.w_grid), "fuel values", flush=True)
    data = cal.generate_calibration(cfg, progress=True)
    t_cal = time.perf_counter() - t0
    maps = cal.CalibrationMaps(data)
    t1 = time.perf_counter()
    env = envm.generate_envelope(maps)
    t_env = time.perf_counter() - t1
    data.update(env)

    out = Path(args.out)
    npz = out / cal.DATA_FILE
    write_atomic(npz, lambda p: np.savez_compressed(p, **data))  # type: ignore[arg-type]  # numpy's stubs check **kwds against allow_pickle: bool; these are array names
    speeds = dict(zip(envm.SPEED_NAMES, env["env_speeds"].tolist()))
    manifest: dict[str, Any] = {
        "name": "lmpc baseline calibration and engine envelope",
        "format_version": cal.FORMAT_VERSION,
        "assumption": [cal.ASSUMPTION, envm.ASSUMPTION],
        "generator": "lmpc/engine/maps/make_maps.py",
        "method": {
            "calibration": ("per grid point: min (p_em - p_im)/kPa + r_egr (u_egr - u_egr_ref)^2 over u_egr in "
                            "u_egr_bounds, u_vgt in u_vgt_bounds, s.t. lambda_O >= lambda_min and EM-1 EI_NOx <= "
                            "ei_nox_hi + ei_nox_lo exp(-w/ei_nox_w0) [g/kg]; fallback mode 1 = lowest NOx with "
                            "lambda_O >= lambda_min, mode 2 = highest lambda_O; coarse exhaustive search on "
                            "coarse_egr x coarse_vgt then SLSQP with forward differences; smooth_sweeps Gauss-Seidel sweeps of "
                            "the same SLSQP with the neighbour term smooth_beta mean |(u - u_nbr)/10%|^2 (hard "
                            "constraints kept); optional 2-D Whittaker "
                            "smoothing (second differences, weight smooth_alpha) of the actuator maps, clipped; "
                            "set-point maps = steady state at the smoothed actuators"),
            "interpolation": "RectBivariateSpline kx=ky=3 s=0; queries clipped to the grid; values to bounds",
            "envelope": ("full-load fuel = min(250 mg to 1500 rpm then linear to 215 mg at 2000 rpm, smoke limit "
                         "lambda_O >= env_lambda_smoke) at steady state on the calibrated airpath; torque table "
                         "M_e(n, s), u = 1 + s (u_fl(n) - 1); spline cubic in s, linear in n; characteristic "
                         "speeds per lmpc/resources/cycles/PROVENANCE.md 1.4"),
        },
        "config": cfg.to_dict(),
        "envelope": {"lambda_smoke": float(env["env_lambda_smoke"]), "n_grid_step_rpm": 25.0,
                     "s_points": int(env["env_s"].size), "speeds_rpm": speeds,
                     "capped_at_2000rpm": [c for c in str(env["env_capped"]).split(",") if c],
                     "thesis_speeds_rpm": {"n_idle": 500, "n_lo": 749, "n_pref": 1225, "n_hi": 1922},
                     "smoke_limited_speeds_rpm": env["env_n"][env["env_smoke_active"]].tolist()},
        "summary": _summary(data, cfg),
        "arrays": sorted(data),
        "generation_s": {"calibration": round(t_cal, 1), "envelope": round(t_env, 1)},
        "versions": package_versions(),
        "files": {cal.DATA_FILE: {"sha256": sha256_file(npz)}},
    }
    write_json_atomic(out / cal.MANIFEST_FILE, manifest)
    print(f"wrote {npz} and {out / cal.MANIFEST_FILE} (calibration {t_cal:.1f} s, envelope {t_env:.1f} s)")
    print("speeds:", {k: round(v) for k, v in speeds.items()}, "capped:", manifest["envelope"]["capped_at_2000rpm"])
    print("summary:", manifest["summary"])
    if args.plot is not None:
        cal.plot_maps(maps, args.plot, extra=("lambda_O", "nox_gkwh"))
        print("plot:", args.plot)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
