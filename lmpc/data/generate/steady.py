r"""The steady-state mapping set of the generated dyno data (**ASSUMED** stand-in for the paper's OEM data).

**Steady-state mapping set** (:func:`generate_steady`, 3000 points; the paper's set has 306).  Operating
points (n_e, u_delta) by Latin-hypercube sampling inside the envelope, in three groups, as an engine mapping
would:

* ``calibrated`` (20 %) -- actuators at the feedforward maps (:mod:`lmpc.engine.calibration`) plus small
  perturbations;
* ``sweep`` (65 %) -- at each operating point ``sweep_per_point`` (10) EGR/VGT settings, as a mapping sweeps
  the actuators at a fixed speed and fuel: half a Latin hypercube near the maps (EGR map -40 ... +15 %,
  VGT map -15 ... +45 %), half over the whole box (u_egr 0-90 %, u_vgt 20-100 %), so that the FNN learns
  the actuators' effect at every speed and fuel;
* ``smoke`` (15 %) -- high fuel (55-100 % of the full-load limit, no smoke limiter) with actuator settings
  searched (random candidates, best kept) for :math:`\lambda_O` in 1.1-1.3: the open-loop high-soot
  points that the merge rule later removes.

Half of all points (``perturb_fraction``) carry rail-pressure and SOI offsets around their maps
(:class:`lmpc.engine.fuelpath.FuelPath`, uniform in +-``dp_rail_bar`` / +-``dsoi_deg``).  Each point is the
steady state (:func:`lmpc.engine.steady.steady_state`, warm-started from the previous point); emissions
are EM-1; the recorded value is the stabilised-window average with measurement noise
(:class:`NoiseModel`, ``steady_scale``).  Non-converged points are redrawn.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ...errors import ConfigurationError, DataError
from ..schema import FNN_INPUTS, validate_dyno
from .common import STREAMS, NoiseModel, default_calibration, scalar

__all__ = ["SteadyConfig", "generate_steady"]


@dataclass
class SteadyConfig:
    """Design of the steady-state mapping set (see the module docstring)."""

    n_points: int = 3000
    fractions: tuple[float, float, float] = (0.20, 0.65, 0.15)      # calibrated, sweep, smoke
    speed_range: tuple[float, float] = (550.0, 1950.0)
    fuel_min_mg: float = 8.0
    calibrated_perturb_pct: float = 4.0
    egr_range: tuple[float, float] = (0.0, 90.0)
    vgt_range: tuple[float, float] = (20.0, 100.0)
    #: actuator settings per operating point of the sweep group (one speed/fuel point, many EGR/VGT positions)
    sweep_per_point: int = 10
    #: fraction of a point's sweep settings drawn near the maps (the rest over the whole actuator box)
    sweep_near_fraction: float = 0.5
    #: the near-map box: EGR map + (lo, hi) %, VGT map + (lo, hi) % (clipped to the actuator ranges)
    sweep_near_egr_pct: tuple[float, float] = (-40.0, 15.0)
    sweep_near_vgt_pct: tuple[float, float] = (-15.0, 45.0)
    smoke_fuel_fraction: tuple[float, float] = (0.55, 1.0)
    smoke_lambda: tuple[float, float] = (1.1, 1.3)
    smoke_candidates: int = 8
    perturb_fraction: float = 0.5
    dp_rail_bar: float = 350.0
    dsoi_deg: float = 4.0
    max_redraws: int = 200

    def validate(self) -> None:
        """Raise :class:`~lmpc.errors.ConfigurationError` naming the first field out of range."""
        if int(self.n_points) < 1:
            raise ConfigurationError(f"SteadyConfig.n_points: expected >= 1, got {self.n_points}")
        if len(self.fractions) != 3 or min(self.fractions) < 0 or abs(sum(self.fractions) - 1) > 1e-9:
            raise ConfigurationError(f"SteadyConfig.fractions: expected 3 non-negative fractions summing to 1, "
                                     f"got {self.fractions}")
        if int(self.sweep_per_point) < 1:
            raise ConfigurationError(f"SteadyConfig.sweep_per_point: expected >= 1, got {self.sweep_per_point}")
        if not 0.0 <= self.sweep_near_fraction <= 1.0:
            raise ConfigurationError(f"SteadyConfig.sweep_near_fraction: expected a fraction in [0, 1], "
                                     f"got {self.sweep_near_fraction}")
        for name in ("egr_range", "vgt_range", "sweep_near_egr_pct", "sweep_near_vgt_pct"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise ConfigurationError(f"SteadyConfig.{name}: expected (low, high) with low < high, got {(lo, hi)}")


def _lhs(rng: np.random.Generator, n: int, d: int) -> np.ndarray:
    """Latin hypercube in [0, 1)^d."""
    if n == 0:
        return np.empty((0, d))
    out = np.empty((n, d))
    for j in range(d):
        out[:, j] = (rng.permutation(n) + rng.random(n)) / n
    return out


def _steady_row(ss, fp, em1) -> dict[str, Any]:
    from ...engine.hifi import fnn_input_matrix

    o = ss.outputs
    V = fnn_input_matrix(o, fp)[0]
    row = dict(zip(FNN_INPUTS, V.tolist()))
    p_rail, soi = row["p_rail_bar"], row["soi_deg"]
    e = em1({**{k: np.asarray(o[k]) for k in ("W_f", "W_eo", "u_delta", "n_e", "X_Oim", "lambda_O", "T_im", "M_e")},
             "p_rail_bar": np.asarray(p_rail), "soi_deg": np.asarray(soi)})
    row.update(nox_ppm=scalar(e["nox_ppm"]), soot_pct=scalar(e["soot_pct"]), chi_egr=float(o["chi_egr"]),
               w_inj_mg=float(o["u_delta"]), lambda_o=float(o["lambda_O"]),
               dp_rail_bar=float(fp.dp_rail_bar), dsoi_deg=float(fp.dsoi_deg))
    return row


def generate_steady(config: SteadyConfig | None = None, seed: int = 0, *, maps=None, envelope=None,
                    noise: NoiseModel | None = None, progress: bool = False):
    """Generate the steady-state mapping set (see the module docstring); a DataFrame, ``kind = steady``.

    Extra columns: ``group`` (calibrated / sweep / smoke), ``lambda_o``, ``dp_rail_bar``, ``dsoi_deg``,
    ``nox_ppm_true``, ``soot_pct_true`` (before noise).
    """
    import pandas as pd
    from tqdm.auto import tqdm

    from ...engine.emissions import EM1
    from ...engine.envelope import full_load_fuel_limit
    from ...engine.fuelpath import FuelPath
    from ...engine.steady import steady_state

    cfg = config or SteadyConfig()
    cfg.validate()
    maps, envelope = default_calibration(maps, envelope)
    noise = noise if noise is not None else NoiseModel()
    rng = np.random.default_rng([int(seed), STREAMS["steady_design"]])
    N = int(cfg.n_points)
    counts = np.floor(np.asarray(cfg.fractions) * N).astype(int)
    counts[1] += N - counts.sum()
    em1 = EM1()
    n_lo, n_hi = cfg.speed_range

    def draw(group: str, u: np.ndarray):
        n = n_lo + (n_hi - n_lo) * u[0]
        if group == "smoke":
            a, b = cfg.smoke_fuel_fraction
            w = scalar(full_load_fuel_limit(n)) * (a + (b - a) * u[1])
        else:
            w_fl = scalar(envelope.full_load_fuel(n))
            w = cfg.fuel_min_mg + (w_fl - cfg.fuel_min_mg) * u[1]
        if rng.random() < cfg.perturb_fraction:
            fp = FuelPath(float(rng.uniform(-cfg.dp_rail_bar, cfg.dp_rail_bar)),
                          float(rng.uniform(-cfg.dsoi_deg, cfg.dsoi_deg)))
        else:
            fp = FuelPath()
        return float(n), float(w), fp

    def actuators(group: str, n: float, w: float, ua=None) -> tuple[float, float]:
        if group == "calibrated":
            e_ff, v_ff = maps.actuators(n, w)
            d = cfg.calibrated_perturb_pct
            return (float(np.clip(scalar(e_ff) + rng.uniform(-d, d), *cfg.egr_range)),
                    float(np.clip(scalar(v_ff) + rng.uniform(-d, d), *cfg.vgt_range)))
        if group == "sweep" and ua is not None:
            near, a, b = ua
            if near:                                  # around the maps at this speed/fuel point
                e_ff, v_ff = (scalar(x) for x in maps.actuators(n, w))
                elo = max(cfg.egr_range[0], e_ff + cfg.sweep_near_egr_pct[0])
                ehi = min(cfg.egr_range[1], e_ff + cfg.sweep_near_egr_pct[1])
                vlo = max(cfg.vgt_range[0], v_ff + cfg.sweep_near_vgt_pct[0])
                vhi = min(cfg.vgt_range[1], v_ff + cfg.sweep_near_vgt_pct[1])
            else:                                     # the whole actuator box
                (elo, ehi), (vlo, vhi) = cfg.egr_range, cfg.vgt_range
            return float(elo + (ehi - elo) * a), float(vlo + (vhi - vlo) * b)
        return float(rng.uniform(*cfg.egr_range)), float(rng.uniform(*cfg.vgt_range))

    def sweep_block(k: int) -> list[tuple[bool, float, float]]:
        """``k`` actuator settings of one operating point: a Latin hypercube near the maps and one over the box."""
        k_near = int(round(cfg.sweep_near_fraction * k))
        out = [(True, float(a), float(b)) for a, b in _lhs(rng, k_near, 2)]
        out += [(False, float(a), float(b)) for a, b in _lhs(rng, k - k_near, 2)]
        return out

    # designs: LHS per group, ordered by speed and fuel for warm starts; the sweep group is a LHS of
    # operating points, each with ``sweep_per_point`` EGR/VGT settings (as engine mapping sweeps them)
    designs: list[tuple[str, Any, Any]] = []
    for g, c in zip(("calibrated", "sweep", "smoke"), counts):
        c = int(c)
        if g == "sweep" and c:
            per = int(cfg.sweep_per_point)
            n_ops = -(-c // per)
            left = c
            for u in sorted(_lhs(rng, n_ops, 2), key=lambda r: (r[0], r[1])):
                k = min(per, left)
                left -= k
                for ua in sweep_block(k):
                    designs.append((g, u, ua))
            continue
        for u in sorted(_lhs(rng, c, 2), key=lambda r: (r[0], r[1])):
            designs.append((g, u, None))
    rows = []
    prev_x: Any = None
    redraws = 0
    lam_lo, lam_hi = cfg.smoke_lambda
    lam_mid = 0.5 * (lam_lo + lam_hi)
    bar = tqdm(total=N, desc="steady-state mapping", disable=not progress, leave=False)
    i = 0
    while i < len(designs):
        g, u, ua = designs[i]
        n, w, fp = draw(g, u)
        best = None
        tries = cfg.smoke_candidates if g == "smoke" else 1
        for _ in range(tries):
            ue, uv = actuators(g if g != "smoke" else "sweep", n, w, ua if g == "sweep" else None)
            if g == "smoke":                      # high EGR / open VGT pushes lambda down
                ue = float(rng.uniform(max(20.0, cfg.egr_range[0]), cfg.egr_range[1]))
            ss = steady_state(n, w, ue, uv, x0=prev_x, raise_on_failure=False)
            if not ss.converged:
                continue
            lam = ss.outputs["lambda_O"]
            score = abs(lam - lam_mid) if g == "smoke" else 0.0
            if best is None or score < best[0]:
                best = (score, ss)
            if g != "smoke" or lam_lo <= lam <= lam_hi:
                break
        if best is None:
            redraws += 1
            if redraws > cfg.max_redraws:
                raise DataError(f"steady-state mapping: more than {cfg.max_redraws} operating points did not "
                                "converge; check the plant and the design ranges")
            designs[i] = (g, rng.random(2), None if ua is None else (ua[0], *rng.random(2)))  # redraw
            continue
        ss = best[1]
        prev_x = ss.x
        row = _steady_row(ss, fp, em1)
        row["group"] = g
        rows.append(row)
        i += 1
        bar.update(1)
    bar.close()
    df = pd.DataFrame(rows)
    df["nox_ppm_true"] = df["nox_ppm"].to_numpy()
    df["soot_pct_true"] = df["soot_pct"].to_numpy()
    noise.apply(df, np.random.default_rng([int(seed), STREAMS["steady_noise"]]), scale=noise.steady_scale)
    df["w_inj_mg"] = df["u_delta_mg"].to_numpy()
    df.insert(0, "time_s", np.arange(len(df), dtype=float))
    df.insert(1, "kind", "steady")
    df["segment"] = 0
    df.attrs["redraws"] = redraws
    return validate_dyno(df, source="generate_steady", require="all")
