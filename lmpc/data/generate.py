r"""Generated dynamometer data from the open plant (stand-in for the paper's OEM dyno data; **ASSUMED**).

Two data sets in the schema of ``docs/data-format.md`` (:mod:`lmpc.data.schema`), as in paper §II-A,
plus the RNN identification traces of paper §II-B:

**Steady-state mapping set** (:func:`generate_steady`, 1000 points; the paper's set has 306).  Operating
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

**Transient set** (:func:`generate_transient`, 1200 s at 10 Hz = 12001 samples).  A seeded schedule of
random speed/load steps and ramps (:func:`transient_schedule`; speed rate-limited as a dynamometer,
torque demand -> fuel through the envelope) -- not the WHTC, which is kept for validation and control.
The nominal non-MPC controller (:class:`NominalController`, every 20 ms): feedforward from the actuator
maps, PI on chi_egr via the EGR valve and (optional, off by default because the VGT -> p_im gain changes
sign over the calibrated region, plant spec 5.6) PI on p_im via the VGT, with conditional-integration
anti-windup and actuator bounds, fuel limited by the envelope's full-load limit -- **no dynamic smoke
limiter** by default (``smoke_limiter=False``): the baseline of every closed-loop scenario runs without one
(:func:`lmpc.sim.loop.run_closed_loop`), and the dyno recording uses the same baseline controller, so the
FNN sees the rich tip-ins the closed loop runs through.  Plant at 5 ms; emissions EM-1 at 20 ms through
the sensor lags (:class:`lmpc.engine.emissions.SensorDynamics`), logged at 10 Hz with noise, then **time
aligned** to the engine signals (:func:`lmpc.data.align.align_emissions`: dead-time shift and first-order
lag compensation) as a dyno pipeline does before fitting a static model; the raw analyser values are kept
as ``nox_ppm_analyser`` / ``soot_pct_analyser``, the true (unlagged, noise-free) emissions as
``nox_ppm_true`` / ``soot_pct_true``.

**RNN traces** (:func:`generate_rnn_traces`): the high-fidelity plant (:class:`lmpc.engine.hifi.
HighFidelityPlant` with the FNN head) driven over the WHTC (and the FTP when ``lmpc/resources/cycles/ftp_hd.csv``
exists) plus seeded extra transient schedules, logged at 0.1 s, in one of three modes (``RNNDataConfig.mode``):

* ``"actuator_excited"`` (default): EGR and VGT from the actuator maps plus a seeded open-loop excitation
  around them (:class:`ActuatorExcitationConfig`, :func:`actuator_excitation_schedule`: EGR -30 ... +15 %,
  VGT -15 ... +35 %, fuel factor 0.85-1.0, each held 0.5-5 s, 20 % of the segments at zero) and **no airpath
  controller** (paper Fig. "RNN SID", :func:`simulate_map_driven`): p_im and chi_egr move independently of
  speed and fuel, without depending on an airpath controller;
* ``"map_driven"``: the maps only.  p_im and chi_egr are then functions of speed, fuel and their own
  dynamics: the set-point directions the EMPC moves are not excited.
* ``"closed_loop"``: the hierarchical loop (:class:`lmpc.sim.loop.LoopCore`) with the airpath MPC
  (:class:`lmpc.control.airpath.AirpathMPC`, QP, OSQP) tracking the map set-points plus a seeded
  piecewise-constant excitation in the EMPC's decision space (:class:`ExcitationConfig`,
  :func:`excitation_schedule`, :class:`ExcitedMapSupervisor`): p_im set-point +-30 kPa, chi_egr set-point +-0.1
  (inside [0, 0.6]), fuel factor 0.9-1.0, each held 0.5-4 s, a quarter of the segments at zero
  (:func:`simulate_closed_loop`).  Same columns as the map-driven traces (RNN inputs = the *measured* p_im and
  chi_egr) plus ``p_im_ref_kpa``, ``chi_ref``, ``fuel_factor``, ``w_inj_trg_mg``.

Measurement noise (:class:`NoiseModel`, **ASSUMED** typical test-bed levels): Gaussian, standard
deviation ``abs + rel * |value|`` per channel; steady-state points are window averages, their noise is
``steady_scale`` (0.5) times the transient level (point-to-point repeatability dominates).  Defaults:

=================  =========  ======  ==========================================
channel            abs        rel     instrument (assumed)
=================  =========  ======  ==========================================
``p_rail_bar``     5 bar      0.3 %   rail pressure sensor
``soi_deg``        0.05 deg   --      ECU timing (logged command)
``u_delta_mg``     0.3 mg     0.5 %   ECU fuel quantity / fuel balance
``torque_nm``      3 N m      0.5 %   dyno torque flange
``speed_rpm``      1 rpm      --      dyno encoder
``p_im_kpa``       0.3 kPa    0.3 %   MAP sensor
``p_em_kpa``       0.5 kPa    0.5 %   exhaust pressure sensor
``maf_kgh``        2 kg/h     1 %     hot-film air-mass meter
``egr_pos_pct``    0.2 %      --      valve position sensor
``vgt_pos_pct``    0.2 %      --      vane position sensor
``chi_egr``        0.002      --      CO2-based EGR-rate estimate
``nox_ppm``        2 ppm      1.5 %   CLD analyser / NOx sensor
``soot_pct``       0.03 %     2 %     opacimeter
=================  =========  ======  ==========================================

All randomness comes from ``numpy.random.default_rng([seed, stream])`` with a fixed stream per purpose:
the same seed gives identical frames.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigurationError, DataError
from .merge import SOOT_MAX_STEADY, MergeInfo, merge_dyno, plot_soot_histogram
from .schema import FNN_INPUTS, validate_dyno

__all__ = [
    "ASSUMPTIONS", "NoiseModel", "SteadyConfig", "TransientConfig", "DynoConfig", "DynoDataSet",
    "NominalController", "transient_schedule", "generate_steady", "generate_transient", "generate_dyno",
    "RNNDataConfig", "ExcitationConfig", "RNN_DATA_MODES", "excitation_schedule", "ExcitedMapSupervisor",
    "ActuatorExcitationConfig", "actuator_excitation_schedule",
    "simulate_map_driven", "simulate_closed_loop", "generate_rnn_traces", "save_traces", "load_traces",
    "default_calibration", "STREAMS",
]

ASSUMPTIONS: tuple[str, ...] = (
    "dynamometer data are GENERATED from the open Wahlstrom-Eriksson plant, not measured (ASSUMED stand-in for "
    "the paper's proprietary OEM data)",
    "emissions are EM-1 (ASSUMED semi-empirical correlations, plant spec 7.2)",
    "fuel-path maps (rail pressure, SOI) and their mapping offsets are ASSUMED (plant spec 6)",
    "measurement noise levels are ASSUMED typical test-bed values (lmpc.data.generate.NoiseModel)",
    "sensor lags: NOx 0.2 s + 0.7 s, opacimeter 0.2 s + 0.15 s (ASSUMED typical, lmpc.engine.emissions)",
    "the nominal transient controller (map feedforward + PI, no smoke limiter) is lmpc's own, not the OEM's",
    "analyser channels are time-aligned (dead-time shift + lag compensation, lmpc.data.align) before training",
    "calibration maps and envelope are lmpc's (lmpc.engine.calibration / envelope, ASSUMED)",
)

#: random streams: ``default_rng([seed, STREAMS[name]])``
STREAMS = {"steady_design": 1, "steady_noise": 2, "schedule": 3, "transient_noise": 4, "rnn_extra": 10, "rnn_excitation": 30,
           "rnn_actuators": 50}

_DEFAULT_NOISE: dict[str, tuple[float, float]] = {
    "p_rail_bar": (5.0, 0.003), "soi_deg": (0.05, 0.0), "u_delta_mg": (0.3, 0.005),
    "torque_nm": (3.0, 0.005), "speed_rpm": (1.0, 0.0), "p_im_kpa": (0.3, 0.003), "p_em_kpa": (0.5, 0.005),
    "maf_kgh": (2.0, 0.01), "egr_pos_pct": (0.2, 0.0), "vgt_pos_pct": (0.2, 0.0), "chi_egr": (0.002, 0.0),
    "nox_ppm": (2.0, 0.015), "soot_pct": (0.03, 0.02),
}
#: physical clipping after the noise (a sensor does not read below 0 etc.)
_CLIP: dict[str, tuple[float, float]] = {
    "p_rail_bar": (0.0, 3000.0), "u_delta_mg": (0.0, 400.0), "speed_rpm": (0.0, 4000.0),
    "p_im_kpa": (30.0, 1000.0), "p_em_kpa": (30.0, 2000.0), "maf_kgh": (0.0, 5000.0),
    "egr_pos_pct": (0.0, 100.0), "vgt_pos_pct": (0.0, 100.0), "chi_egr": (0.0, 1.0),
    "nox_ppm": (0.0, 5000.0), "soot_pct": (0.0, 100.0),
}


# ===================================================================================================
# configuration
# ===================================================================================================
@dataclass
class NoiseModel:
    """Gaussian measurement noise, standard deviation ``abs + rel * |value|`` per channel (**ASSUMED**).

    Attributes
    ----------
    levels : dict name -> (abs, rel)
        Per-channel levels (defaults: the module table).
    steady_scale : float
        Factor on the levels for steady-state (window-averaged) points.
    enabled : bool
        ``False`` gives noise-free data.
    """

    levels: dict[str, tuple[float, float]] = field(default_factory=lambda: dict(_DEFAULT_NOISE))
    steady_scale: float = 0.5
    enabled: bool = True

    def apply(self, df, rng: np.random.Generator, scale: float = 1.0) -> None:
        """Add noise in place to the channels of ``df`` that have a level (fixed channel order)."""
        if not self.enabled:
            return
        n = len(df)
        for name in sorted(self.levels):
            if name not in df.columns:
                continue
            a, r = self.levels[name]
            v = df[name].to_numpy(dtype=float)
            v = v + scale * (a + r * np.abs(v)) * rng.standard_normal(n)
            lo, hi = _CLIP.get(name, (-np.inf, np.inf))
            df[name] = np.clip(v, lo, hi)


@dataclass
class SteadyConfig:
    """Design of the steady-state mapping set (see the module docstring)."""

    n_points: int = 1000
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


@dataclass
class TransientConfig:
    """The transient recording: schedule, nominal controller and logging (see the module docstring)."""

    duration_s: float = 1200.0
    dt_log: float = 0.1
    dt_ctrl: float = 0.02
    dt_plant: float = 0.005
    speed_range: tuple[float, float] = (600.0, 1900.0)
    speed_rate_rpm_s: float = 250.0
    hold_s: tuple[float, float] = (2.0, 12.0)
    ramp_s: tuple[float, float] = (0.5, 8.0)
    p_step: float = 0.5                         # probability that a change is a step (else a ramp)
    p_speed_change: float = 0.6
    p_motoring: float = 0.08
    load_range: tuple[float, float] = (0.05, 1.0)
    # nominal controller (PI gains on the map errors, anti-windup).  The VGT -> p_im gain changes sign
    # over the calibrated (high-EGR, nearly closed VGT) region (plant spec 5.6): a fixed-sign PI on the
    # VGT made both p_im and chi_egr tracking worse in every tuning tried (mean |e_chi| 0.05-0.11 against
    # 0.02 with the VGT on feedforward), so the VGT loop is off by default (gains configurable).
    kp_vgt: float = 0.0                         # % per kPa
    ki_vgt: float = 0.0                         # % per kPa s
    kp_egr: float = 30.0                        # % per unit chi_egr
    ki_egr: float = 60.0                        # % per unit chi_egr s
    i_max_pct: float = 30.0
    # no dynamic smoke limiter: the baseline ECU of every closed-loop scenario runs without one
    # (lmpc.sim.loop.run_closed_loop(smoke_limiter=False)), and the transient data are recorded with the
    # same baseline controller so that the FNN sees the rich tip-ins the closed loop runs through
    smoke_limiter: bool = False
    #: align the analyser channels to the engine signals (dead-time shift + lag compensation,
    #: :func:`lmpc.data.align.align_emissions`); the raw analyser values are kept as ``*_analyser``
    align_emissions: bool = True

    def validate(self) -> None:
        for name in ("duration_s", "dt_log", "dt_ctrl", "dt_plant"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigurationError(f"TransientConfig.{name}: expected > 0, got {v!r}")
        r1 = self.dt_ctrl / self.dt_plant
        r2 = self.dt_log / self.dt_ctrl
        if abs(r1 - round(r1)) > 1e-9 or abs(r2 - round(r2)) > 1e-9:
            raise ConfigurationError(f"TransientConfig: dt_ctrl ({self.dt_ctrl}) must be a multiple of dt_plant "
                                     f"({self.dt_plant}) and dt_log ({self.dt_log}) of dt_ctrl")


@dataclass
class DynoConfig:
    """Everything :func:`generate_dyno` needs; ``DynoConfig.tiny()`` for tests."""

    seed: int = 0
    steady: SteadyConfig = field(default_factory=SteadyConfig)
    transient: TransientConfig = field(default_factory=TransientConfig)
    noise: NoiseModel = field(default_factory=NoiseModel)
    soot_max_steady: float | None = SOOT_MAX_STEADY
    progress: bool = True

    @classmethod
    def tiny(cls, **kw) -> DynoConfig:
        """A small, fast set: 30 steady points and 60 s of transient data (601 samples)."""
        base = dict(steady=SteadyConfig(n_points=30, smoke_candidates=3),
                    transient=TransientConfig(duration_s=60.0), progress=False)
        base.update(kw)
        return cls(**base)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# ===================================================================================================
# calibration / envelope access
# ===================================================================================================
def default_calibration():
    """``(maps, envelope)``: the shipped calibration maps and engine envelope."""
    from ..engine.calibration import default_maps
    from ..engine.envelope import default_envelope

    return default_maps(), default_envelope()


def _scalar(v) -> float:
    return float(np.asarray(v, dtype=float).reshape(-1)[0])


# ===================================================================================================
# steady-state mapping set
# ===================================================================================================
def _lhs(rng: np.random.Generator, n: int, d: int) -> np.ndarray:
    """Latin hypercube in [0, 1)^d."""
    if n == 0:
        return np.empty((0, d))
    out = np.empty((n, d))
    for j in range(d):
        out[:, j] = (rng.permutation(n) + rng.random(n)) / n
    return out


def _steady_row(ss, fp, em1) -> dict[str, float]:
    from ..engine.hifi import fnn_input_matrix

    o = ss.outputs
    V = fnn_input_matrix(o, fp)[0]
    row = dict(zip(FNN_INPUTS, V.tolist()))
    p_rail, soi = row["p_rail_bar"], row["soi_deg"]
    e = em1({**{k: np.asarray(o[k]) for k in ("W_f", "W_eo", "u_delta", "n_e", "X_Oim", "lambda_O", "T_im", "M_e")},
             "p_rail_bar": np.asarray(p_rail), "soi_deg": np.asarray(soi)})
    row.update(nox_ppm=_scalar(e["nox_ppm"]), soot_pct=_scalar(e["soot_pct"]), chi_egr=float(o["chi_egr"]),
               w_inj_mg=float(o["u_delta"]), lambda_o=float(o["lambda_O"]),
               dp_rail_bar=float(fp.dp_rail_bar), dsoi_deg=float(fp.dsoi_deg))
    return row


def generate_steady(config: SteadyConfig | None = None, seed: int = 0, *, maps=None, envelope=None,
                    noise: NoiseModel | None = None, progress: bool = False):
    """The steady-state mapping set (see the module docstring); returns a DataFrame, ``kind = steady``.

    Extra columns: ``group`` (calibrated / sweep / smoke), ``lambda_o``, ``dp_rail_bar``, ``dsoi_deg``,
    ``nox_ppm_true``, ``soot_pct_true`` (before noise).
    """
    import pandas as pd
    from tqdm.auto import tqdm

    from ..engine.emissions import EM1
    from ..engine.envelope import full_load_fuel_limit
    from ..engine.fuelpath import FuelPath
    from ..engine.steady import steady_state

    cfg = config or SteadyConfig()
    cfg.validate()
    if maps is None or envelope is None:
        m, e = default_calibration()
        maps = maps if maps is not None else m
        envelope = envelope if envelope is not None else e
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
            w = _scalar(full_load_fuel_limit(n)) * (a + (b - a) * u[1])
        else:
            w_fl = _scalar(envelope.full_load_fuel(n))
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
            return (float(np.clip(_scalar(e_ff) + rng.uniform(-d, d), *cfg.egr_range)),
                    float(np.clip(_scalar(v_ff) + rng.uniform(-d, d), *cfg.vgt_range)))
        if group == "sweep" and ua is not None:
            near, a, b = ua
            if near:                                  # around the maps at this speed/fuel point
                e_ff, v_ff = (_scalar(x) for x in maps.actuators(n, w))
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
    designs = []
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
    prev_x = None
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


# ===================================================================================================
# transient set
# ===================================================================================================
def transient_schedule(duration_s: float, dt: float, seed: int, envelope=None,
                       config: TransientConfig | None = None, stream: int = STREAMS["schedule"]):
    """A seeded schedule of random speed/load steps and ramps inside the envelope (not the WHTC).

    Segments: a change (step with probability ``p_step``, else a ramp of ``ramp_s`` seconds) to a new
    speed (with probability ``p_speed_change``, uniform in ``speed_range``; the dynamometer moves the
    speed at most ``speed_rate_rpm_s``) and a new load (motoring with probability ``p_motoring``, else a
    fraction uniform in ``load_range`` of the full-load torque), then a hold of ``hold_s`` seconds.

    Returns
    -------
    (t, n_e, w_dem, torque) : arrays on the grid ``k dt``, ``k = 0 .. round(duration/dt)``; the fuel
        demand [mg/stroke] is the envelope's fuel for the torque demand [N m] (1 mg when motoring).
    """
    cfg = config or TransientConfig()
    if envelope is None:
        _, envelope = default_calibration()
    rng = np.random.default_rng([int(seed), int(stream)])
    K = int(round(duration_s / dt))
    t = dt * np.arange(K + 1)
    # knots of (time, speed, load) with linear interpolation between them
    tk, nk, lk = [0.0], [float(rng.uniform(*cfg.speed_range))], [float(rng.uniform(0.1, 0.5))]
    while tk[-1] < duration_s:
        hold = float(rng.uniform(*cfg.hold_s))
        tk.append(tk[-1] + hold)
        nk.append(nk[-1])
        lk.append(lk[-1])
        n_new = float(rng.uniform(*cfg.speed_range)) if rng.random() < cfg.p_speed_change else nk[-1]
        l_new = -1.0 if rng.random() < cfg.p_motoring else float(rng.uniform(*cfg.load_range))
        ramp = 0.0 if rng.random() < cfg.p_step else float(rng.uniform(*cfg.ramp_s))
        ramp = max(ramp, abs(n_new - nk[-1]) / cfg.speed_rate_rpm_s, dt)
        tk.append(tk[-1] + ramp)
        nk.append(n_new)
        lk.append(l_new)
    tk_a, nk_a, lk_a = np.asarray(tk), np.asarray(nk), np.asarray(lk)
    n_e = np.interp(t, tk_a, nk_a)
    load = np.interp(t, tk_a, lk_a)
    m_max = np.asarray(envelope.max_torque(n_e), dtype=float)
    m_mot = np.asarray(envelope.motoring_torque(n_e), dtype=float)
    torque = np.where(load >= 0, load * m_max, -load * m_mot)      # load -1 -> motoring torque
    w = np.asarray(envelope.fuel_for_torque(n_e, torque), dtype=float)
    w = np.where(load <= 0, 1.0, w)
    return t, n_e, np.clip(w, 1.0, 250.0), torque


class NominalController:
    r"""The nominal (non-MPC) airpath controller of the transient recording, one step per ``dt``.

    .. math::

        u_{vgt} = u_{vgt,ff}(N_e, w) - K_{p,v} e_p - I_v,\qquad
        u_{egr} = u_{egr,ff}(N_e, w) + K_{p,e} e_\chi + I_e,\qquad
        e_p = p_{im,trg} - p_{im},\ e_\chi = \chi_{egr,trg} - \chi_{egr}

    (closing the VGT raises p_im; opening the EGR valve raises chi_egr), with
    :math:`\dot I_v = K_{i,v} e_p`, :math:`\dot I_e = K_{i,e} e_\chi` integrated only while the actuator
    is not saturated in the direction of the error (conditional integration), integrators clipped to
    +-``i_max_pct``, commands clipped to the actuator ranges.  Fuel: ``min(demand, envelope.fuel_limit(n_e,
    W_ei, X_Oim))`` -- the full-load limit and the dynamic smoke limiter from the current plant signals.
    """

    def __init__(self, maps, envelope, config: TransientConfig | None = None, dt: float = 0.02) -> None:
        self.maps = maps
        self.envelope = envelope
        self.cfg = config or TransientConfig()
        self.dt = float(dt)
        self.reset()

    def reset(self) -> None:
        self.i_vgt = 0.0
        self.i_egr = 0.0

    def step(self, n_e: float, w_dem: float, y: Mapping[str, float]) -> tuple[float, float, float, dict]:
        """Commands ``(u_delta, u_egr, u_vgt)`` for the measured plant signals ``y`` (plant output names)."""
        c = self.cfg
        w = float(w_dem)
        if c.smoke_limiter:
            lim = _scalar(self.envelope.fuel_limit(n_e, y["W_ei"], y["X_Oim"]))
        else:
            lim = _scalar(self.envelope.fuel_limit(n_e))
        w = float(np.clip(min(w, lim), 1.0, 250.0))
        p_trg, chi_trg = self.maps.setpoints(n_e, w)
        e_ff, v_ff = self.maps.actuators(n_e, w)
        p_trg, chi_trg, e_ff, v_ff = _scalar(p_trg), _scalar(chi_trg), _scalar(e_ff), _scalar(v_ff)
        e_p = p_trg - y["p_im"] / 1e3
        e_c = chi_trg - y["chi_egr"]
        v_raw = v_ff - c.kp_vgt * e_p - self.i_vgt
        g_raw = e_ff + c.kp_egr * e_c + self.i_egr
        v = min(max(v_raw, 20.0), 100.0)
        g = min(max(g_raw, 0.0), 80.0)
        # conditional integration (anti-windup): integrate unless it pushes further into saturation
        dv = c.ki_vgt * e_p * self.dt            # increases i_vgt -> decreases u_vgt
        if not ((v_raw <= 20.0 and dv > 0) or (v_raw >= 100.0 and dv < 0)):
            self.i_vgt = float(np.clip(self.i_vgt + dv, -c.i_max_pct, c.i_max_pct))
        de = c.ki_egr * e_c * self.dt
        if not ((g_raw >= 80.0 and de > 0) or (g_raw <= 0.0 and de < 0)):
            self.i_egr = float(np.clip(self.i_egr + de, -c.i_max_pct, c.i_max_pct))
        return w, g, v, {"p_im_trg_kpa": p_trg, "chi_egr_trg": chi_trg, "w_dem": float(w_dem)}


def _frame_from_outputs(Y: np.ndarray, names: Sequence[str], fp=None) -> dict[str, np.ndarray]:
    from ..engine.hifi import fnn_input_matrix

    sig = {n: Y[:, i] for i, n in enumerate(names)}
    V = fnn_input_matrix(sig, fp)
    out = {c: V[:, j] for j, c in enumerate(FNN_INPUTS)}
    out["chi_egr"] = sig["chi_egr"].copy()
    return out


def generate_transient(config: TransientConfig | None = None, seed: int = 0, *, maps=None, envelope=None,
                       noise: NoiseModel | None = None, progress: bool = False):
    """The transient set recorded with :class:`NominalController` (see the module docstring).

    Returns a DataFrame at ``dt_log`` (``kind = transient``, ``segment = 1``) with the schema columns and
    the extras ``nox_ppm_true``, ``soot_pct_true`` (EM-1 before the sensors and noise),
    ``p_im_trg_kpa``, ``chi_egr_trg``, ``w_dem_mg`` (fuel demand before limiting), ``lambda_o``.
    """
    import pandas as pd
    from tqdm.auto import tqdm

    from ..engine.emissions import EM1, NOX_SENSOR, OPACIMETER, SensorDynamics
    from ..engine.hifi import evaluate_head
    from ..engine.model import OUTPUT_INDEX, OUTPUT_NAMES
    from ..engine.plant import EnginePlant

    cfg = config or TransientConfig()
    cfg.validate()
    if maps is None or envelope is None:
        m, e = default_calibration()
        maps = maps if maps is not None else m
        envelope = envelope if envelope is not None else e
    noise = noise if noise is not None else NoiseModel()
    t, n_sched, w_sched, _ = transient_schedule(cfg.duration_s, cfg.dt_ctrl, seed, envelope, cfg)
    sub = int(round(cfg.dt_ctrl / cfg.dt_plant))
    every = int(round(cfg.dt_log / cfg.dt_ctrl))
    K = t.size - 1
    plant = EnginePlant(dt=cfg.dt_plant)
    ctrl = NominalController(maps, envelope, cfg, dt=cfg.dt_ctrl)
    w0 = float(min(w_sched[0], _scalar(envelope.fuel_limit(n_sched[0]))))
    e0, v0 = (_scalar(a) for a in maps.actuators(n_sched[0], w0))
    plant.reset(u0=(w0, e0, v0, float(n_sched[0])), steady=True)
    Y = np.empty((K + 1, len(OUTPUT_NAMES)))
    extra = np.empty((K + 1, 3))
    idx = {k: OUTPUT_INDEX[k] for k in ("p_im", "chi_egr", "W_ei", "X_Oim")}
    bar = tqdm(total=K, desc="transient recording", disable=not progress, leave=False)
    for k in range(K + 1):
        y = plant.output_vector()
        Y[k] = y
        ym = {name: float(y[i]) for name, i in idx.items()}
        w, g, v, info = ctrl.step(float(n_sched[k]), float(w_sched[k]), ym)
        extra[k] = (info["p_im_trg_kpa"], info["chi_egr_trg"], info["w_dem"])
        if k < K:
            plant.step(w, g, v, float(n_sched[k]), sub)
            if k % 500 == 0:
                bar.update(min(500, K - k))
    bar.close()
    sig = {n: Y[:, i] for i, n in enumerate(OUTPUT_NAMES)}
    truth = evaluate_head(EM1(), sig)
    sensors = SensorDynamics(channels={"nox_ppm": NOX_SENSOR, "soot_pct": OPACIMETER})
    meas = sensors.apply(t, truth)
    keep = np.arange(0, K + 1, every)
    cols = _frame_from_outputs(Y[keep], OUTPUT_NAMES)
    df = pd.DataFrame({"time_s": np.round(t[keep], 9), "kind": "transient", **cols})
    df["nox_ppm"] = meas["nox_ppm_meas"][keep]
    df["soot_pct"] = meas["soot_pct_meas"][keep]
    df["nox_ppm_true"] = truth["nox_ppm"][keep]
    df["soot_pct_true"] = truth["soot_pct"][keep]
    df["p_im_trg_kpa"] = extra[keep, 0]
    df["chi_egr_trg"] = extra[keep, 1]
    df["w_dem_mg"] = extra[keep, 2]
    df["lambda_o"] = sig["lambda_O"][keep]
    noise.apply(df, np.random.default_rng([int(seed), STREAMS["transient_noise"]]), scale=1.0)
    df["w_inj_mg"] = df["u_delta_mg"].to_numpy()
    df["segment"] = 1
    if cfg.align_emissions:
        from .align import align_emissions

        align_emissions(df, cfg.dt_log)
    return validate_dyno(df, source="generate_transient", require="all")


# ===================================================================================================
# the data set
# ===================================================================================================
@dataclass
class DynoDataSet:
    """The generated steady-state and transient sets, the merged FNN training table and the manifest."""

    steady: Any
    transient: Any
    merged: Any
    merge_info: MergeInfo
    manifest: dict[str, Any]

    def save(self, directory: str | os.PathLike, *, csv: bool = False, figure: bool = True) -> Path:
        """Write ``steady``, ``transient`` and ``dyno`` (merged) as Parquet (and CSV), the soot histogram
        and ``manifest.json`` (seed, configuration, sha256 of every file, versions, ASSUMED labels)."""
        from ..io import sha256_file, write_json_atomic
        from .schema import save_dyno

        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        files: dict[str, str] = {}
        for name, df in (("steady", self.steady), ("transient", self.transient), ("dyno", self.merged)):
            for ext in (("parquet", "csv") if csv else ("parquet",)):
                p = save_dyno(df, d / f"{name}.{ext}", require="fnn")
                files[p.name] = sha256_file(p)
        if figure:
            p = plot_soot_histogram(self.steady, self.transient, d / "soot_histogram.png",
                                    self.merge_info.soot_max_steady)
            files[p.name] = sha256_file(p)
        man = dict(self.manifest)
        man["files"] = files
        write_json_atomic(d / "manifest.json", man)
        return d


def frame_hash(df) -> str:
    """sha256 of the schema columns of a table (independent of the file format)."""
    import hashlib

    h = hashlib.sha256()
    h.update(str(len(df)).encode())
    for c in df.columns:
        s = df[c]
        h.update(str(c).encode())
        if s.dtype.kind in "fiub":
            h.update(np.ascontiguousarray(s.to_numpy(dtype="<f8")).tobytes())
        else:
            h.update("\x00".join(map(str, s.tolist())).encode())
    return h.hexdigest()


def generate_dyno(config: DynoConfig | None = None, *, maps=None, envelope=None) -> DynoDataSet:
    """Generate both dyno sets and merge them with the paper's rule (see the module docstring)."""
    from ..io import package_versions

    cfg = config or DynoConfig()
    if maps is None or envelope is None:
        m, e = default_calibration()
        maps = maps if maps is not None else m
        envelope = envelope if envelope is not None else e
    t0 = time.perf_counter()
    steady = generate_steady(cfg.steady, cfg.seed, maps=maps, envelope=envelope, noise=cfg.noise,
                             progress=cfg.progress)
    t1 = time.perf_counter()
    transient = generate_transient(cfg.transient, cfg.seed, maps=maps, envelope=envelope, noise=cfg.noise,
                                   progress=cfg.progress)
    t2 = time.perf_counter()
    merged, info = merge_dyno(steady, transient, cfg.soot_max_steady)
    s = steady["soot_pct"].to_numpy()
    tr = transient["soot_pct"].to_numpy()
    manifest = {
        "format": "lmpc-dyno-dataset",
        "format_version": 1,
        "generated": True,
        "assumptions": list(ASSUMPTIONS),
        "label": "GENERATED / ASSUMED: synthetic dynamometer data from the open plant with EM-1 emissions",
        "seed": cfg.seed,
        "config": cfg.to_dict(),
        "rows": {"steady": len(steady), "transient": len(transient), "merged": len(merged)},
        "merge": info.to_dict(),
        "soot_pct": {"steady": {"min": float(s.min()), "median": float(np.median(s)), "max": float(s.max()),
                                "above_cutoff": int(np.sum(s > (cfg.soot_max_steady or np.inf)))},
                     "transient": {"min": float(tr.min()), "median": float(np.median(tr)),
                                   "max": float(tr.max())}},
        "frame_sha256": {"steady": frame_hash(steady), "transient": frame_hash(transient),
                         "dyno": frame_hash(merged)},
        "calibration": getattr(maps, "manifest", {}).get("data_sha256") if hasattr(maps, "manifest") else None,
        "timing_s": {"steady": t1 - t0, "transient": t2 - t1},
        "versions": package_versions(),
    }
    return DynoDataSet(steady, transient, merged, info, manifest)


# ===================================================================================================
# RNN identification traces (paper Fig. "RNN SID")
# ===================================================================================================
RNN_DATA_MODES = ("map_driven", "closed_loop", "actuator_excited")


@dataclass
class ExcitationConfig:
    """Seeded set-point excitation of the closed-loop RNN traces (``RNNDataConfig(mode="closed_loop")``).

    Three independent piecewise-constant signals on the EMPC's decision space, one segment sequence per
    lever: an offset on the p_im set-point, uniform in +-``dp_im_kpa``; an offset on the chi_egr set-point,
    uniform in +-``dchi``; a fuel factor uniform in ``fuel_factor`` (applied to the cycle's fuel target).
    Each segment lasts uniform ``hold_s`` seconds; with probability ``p_zero`` a segment carries no
    excitation (offset 0, factor 1).  The excited set-points are clipped as the EMPC's inputs are:
    p_im to ``[max(p_im_range[0], min(p_trg, p_im_floor_kpa)), p_im_range[1]]`` and chi_egr to
    ``chi_range``.
    """

    dp_im_kpa: float = 30.0
    dchi: float = 0.1
    fuel_factor: tuple[float, float] = (0.9, 1.0)
    hold_s: tuple[float, float] = (0.5, 4.0)
    p_zero: float = 0.25
    p_im_range_kpa: tuple[float, float] = (100.0, 350.0)
    p_im_floor_kpa: float = 110.0
    chi_range: tuple[float, float] = (0.0, 0.6)

    def validate(self) -> None:
        if not (self.dp_im_kpa >= 0 and self.dchi >= 0 and 0.0 <= self.p_zero <= 1.0):
            raise ConfigurationError(f"ExcitationConfig: amplitudes must be >= 0 and p_zero in [0, 1], got {self}")
        lo, hi = self.hold_s
        if not (0 < lo <= hi):
            raise ConfigurationError(f"ExcitationConfig.hold_s: expected 0 < min <= max, got {self.hold_s}")
        f0, f1 = self.fuel_factor
        if not (0 < f0 <= f1):
            raise ConfigurationError(f"ExcitationConfig.fuel_factor: expected 0 < min <= max, got {self.fuel_factor}")


@dataclass
class ActuatorExcitationConfig:
    """Seeded open-loop excitation of the actuators around the maps (``RNNDataConfig(mode="actuator_excited")``).

    Three independent piecewise-constant signals, one segment sequence each: an EGR offset uniform in
    ``degr_pct`` [%], a VGT offset uniform in ``dvgt_pct`` [%] (added to the map actuators, clipped to the
    actuator ranges) and a fuel factor uniform in ``fuel_factor``; segments last uniform ``hold_s`` seconds
    (long enough for the turbo to respond, 1-4 s), each without offset with probability ``p_zero``.  p_im and
    chi_egr then move independently of speed and fuel; no airpath controller is involved.
    """

    degr_pct: tuple[float, float] = (-30.0, 15.0)
    dvgt_pct: tuple[float, float] = (-15.0, 35.0)
    fuel_factor: tuple[float, float] = (0.85, 1.0)
    hold_s: tuple[float, float] = (0.5, 5.0)
    p_zero: float = 0.2

    def validate(self) -> None:
        for name in ("degr_pct", "dvgt_pct", "fuel_factor", "hold_s"):
            lo, hi = getattr(self, name)
            if not lo <= hi:
                raise ConfigurationError(f"ActuatorExcitationConfig.{name}: expected (low, high) with low <= high, "
                                         f"got {(lo, hi)}")
        if not 0 < self.hold_s[0]:
            raise ConfigurationError(f"ActuatorExcitationConfig.hold_s: expected > 0 s, got {self.hold_s}")
        if not 0 < self.fuel_factor[0]:
            raise ConfigurationError(f"ActuatorExcitationConfig.fuel_factor: expected > 0, got {self.fuel_factor}")
        if not 0.0 <= self.p_zero <= 1.0:
            raise ConfigurationError(f"ActuatorExcitationConfig.p_zero: expected in [0, 1], got {self.p_zero}")


@dataclass
class RNNDataConfig:
    """Traces for the RNN: cycles, seeded extra schedules, logging (see the module docstring).

    ``mode``: ``"actuator_excited"`` (default: the map actuators plus the seeded open-loop offsets of
    ``actuator_excitation``, no airpath controller: :func:`simulate_map_driven` with
    :func:`actuator_excitation_schedule`), ``"map_driven"`` (EGR/VGT from the actuator maps only) or
    ``"closed_loop"`` (the airpath MPC tracking the map set-points plus the seeded ``excitation``:
    :func:`simulate_closed_loop`).
    """

    cycles: tuple[str, ...] = ("whtc", "ftp")   # "ftp" is used only if its table file exists
    ftp_path: str | None = None
    n_extra: int = 2
    extra_duration_s: float = 600.0
    dt: float = 0.1
    dt_ctrl: float = 0.02
    dt_plant: float = 0.005
    smoke_limiter: bool = False
    max_duration_s: float | None = None        # truncate every cycle (tiny configurations)
    seed: int = 0
    mode: str = "actuator_excited"
    excitation: ExcitationConfig = field(default_factory=ExcitationConfig)
    actuator_excitation: ActuatorExcitationConfig = field(default_factory=ActuatorExcitationConfig)

    def __post_init__(self) -> None:
        if isinstance(self.excitation, Mapping):
            self.excitation = ExcitationConfig(**dict(self.excitation))
        if isinstance(self.actuator_excitation, Mapping):
            self.actuator_excitation = ActuatorExcitationConfig(**dict(self.actuator_excitation))

    def validate(self) -> None:
        if self.mode not in RNN_DATA_MODES:
            raise ConfigurationError(f"RNNDataConfig.mode: expected one of {RNN_DATA_MODES}, got {self.mode!r}")
        self.excitation.validate()
        self.actuator_excitation.validate()

    @classmethod
    def closed_loop(cls, **kw) -> RNNDataConfig:
        """The closed-loop identification set: ``mode="closed_loop"``, the default excitation, 4 extra schedules."""
        base: dict[str, Any] = dict(mode="closed_loop", n_extra=4)
        base.update(kw)
        return cls(**base)

    @classmethod
    def tiny(cls, **kw) -> RNNDataConfig:
        base = dict(cycles=("whtc",), n_extra=1, extra_duration_s=60.0, max_duration_s=120.0)
        base.update(kw)
        return cls(**base)


def simulate_map_driven(plant, t, n_e, w_inj, maps, *, dt_log: float = 0.1, dt_ctrl: float = 0.02,
                        envelope=None, smoke_limiter: bool = False, name: str = "trace", segment: int = 0,
                        actuator_excitation: Mapping[str, np.ndarray] | None = None):
    """Drive a :class:`~lmpc.engine.hifi.HighFidelityPlant` with speed and fuel, actuators from the maps.

    No airpath controller: ``u_egr, u_vgt = maps.actuators(N_e, w_inj)`` (paper Fig. "RNN SID").
    Commands are updated every ``dt_ctrl`` from ``n_e``/``w_inj`` interpolated linearly on ``t``;
    the plant runs at its own ``dt``; samples are logged every ``dt_log``.

    ``actuator_excitation`` (:func:`actuator_excitation_schedule` on the ``dt_ctrl`` grid, at least as many
    samples as the trace): open-loop offsets added to the map actuators, ``u_egr = clip(map + degr_pct, 0,
    100)``, ``u_vgt = clip(map + dvgt_pct, 20, 100)``, and a factor ``fuel_factor`` on the fuel (before the
    full-load limit; the maps are read at the fuel actually injected).  The frame then also has the columns
    ``egr_offset_pct``, ``vgt_offset_pct``, ``fuel_factor``.

    Returns
    -------
    pandas.DataFrame
        ``time_s`` (from 0), ``kind = transient``, ``segment``, ``trace``, the RNN columns
        (``p_im_kpa``, ``chi_egr``, ``speed_rpm``, ``w_inj_mg`` = the fuel command applied from the
        sample on, ``nox_ppm``, ``soot_pct`` of the emission head), the 10 FNN inputs (``u_delta_mg`` is the
        fuel acting at the sample) and the map set-points ``p_im_trg_kpa``, ``chi_egr_trg``.
    """

    from ..engine.model import OUTPUT_INDEX, OUTPUT_NAMES

    t = np.asarray(t, dtype=float)
    sub = int(round(dt_ctrl / plant.dt))
    every = int(round(dt_log / dt_ctrl))
    if abs(sub * plant.dt - dt_ctrl) > 1e-9 or abs(every * dt_ctrl - dt_log) > 1e-9:
        raise ConfigurationError(f"dt_ctrl={dt_ctrl} must be a multiple of the plant step {plant.dt} and "
                                 f"dt_log={dt_log} a multiple of dt_ctrl")
    K = int(math.floor((t[-1] - t[0]) / dt_ctrl + 1e-9))
    tg = t[0] + dt_ctrl * np.arange(K + 1)
    n = np.interp(tg, t, np.asarray(n_e, dtype=float))
    w = np.clip(np.interp(tg, t, np.asarray(w_inj, dtype=float)), 1.0, 250.0)
    if actuator_excitation is not None:
        try:
            de_x, dv_x, ff_x = (np.asarray(actuator_excitation[k], dtype=float)
                                for k in ("degr_pct", "dvgt_pct", "fuel_factor"))
        except KeyError as exc:
            raise ConfigurationError(f"simulate_map_driven: actuator_excitation needs the keys degr_pct, dvgt_pct, "
                                     f"fuel_factor; missing {exc}") from None
        if min(de_x.size, dv_x.size, ff_x.size) < K + 1:
            raise ConfigurationError(f"simulate_map_driven: actuator_excitation has fewer samples than the trace "
                                     f"({min(de_x.size, dv_x.size, ff_x.size)} < {K + 1} at dt_ctrl = {dt_ctrl} s)")
        de_x, dv_x, ff_x = de_x[:K + 1], dv_x[:K + 1], ff_x[:K + 1]
        w = np.clip(w * ff_x, 1.0, 250.0)
    else:
        de_x = dv_x = np.zeros(K + 1)
    if smoke_limiter and envelope is None:
        raise ConfigurationError("simulate_map_driven: smoke_limiter=True needs the envelope")
    if not smoke_limiter:
        if envelope is not None:
            w = np.minimum(w, np.asarray(envelope.fuel_limit(n), dtype=float))
        ue, uv = (np.asarray(a, dtype=float) for a in maps.actuators(n, w))
        ue, uv = np.clip(ue + de_x, 0.0, 100.0), np.clip(uv + dv_x, 20.0, 100.0)
    plant.reset(u0=(float(w[0]), float(_scalar(maps.actuators(n[0], w[0])[0])),
                    float(_scalar(maps.actuators(n[0], w[0])[1])), float(n[0])), steady=True)
    Y = np.empty((K + 1, len(OUTPUT_NAMES)))
    cmd = np.empty((K + 1, 3))
    i_wei, i_xo = OUTPUT_INDEX["W_ei"], OUTPUT_INDEX["X_Oim"]
    for k in range(K + 1):
        y = plant.output_vector()
        Y[k] = y
        if smoke_limiter:
            wk = min(float(w[k]), _scalar(envelope.fuel_limit(n[k], y[i_wei], y[i_xo])))
            e_k, v_k = (_scalar(a) for a in maps.actuators(n[k], wk))
            e_k, v_k = min(max(e_k + de_x[k], 0.0), 100.0), min(max(v_k + dv_x[k], 20.0), 100.0)
        else:
            wk, e_k, v_k = float(w[k]), float(ue[k]), float(uv[k])
        cmd[k] = (wk, e_k, v_k)
        if k < K:
            plant.step(wk, e_k, v_k, float(n[k]), sub)
    keep = np.arange(0, K + 1, every)
    p_trg, chi_trg = maps.setpoints(n[keep], cmd[keep, 0])
    df = _rnn_frame(plant, Y[keep], tg[keep] - tg[0], cmd[keep], p_trg, chi_trg, name, segment)
    if actuator_excitation is not None:
        df["egr_offset_pct"] = de_x[keep]
        df["vgt_offset_pct"] = dv_x[keep]
        df["fuel_factor"] = ff_x[keep]
    return df


def _rnn_frame(plant, Y: np.ndarray, time_s: np.ndarray, cmd: np.ndarray, p_trg, chi_trg, name: str, segment: int):
    """The RNN-trace table of logged plant outputs ``Y`` (rows in :data:`OUTPUT_NAMES` order), the commands
    ``cmd`` = (fuel, EGR, VGT) and the map targets: time, ids, the FNN inputs, ``w_inj_mg``, the emission
    head's ``nox_ppm``/``soot_pct`` (clipped to [0, 5000] ppm / [0, 100] %), the targets and the actuator commands."""
    import pandas as pd

    from ..engine.model import OUTPUT_NAMES

    sig = {nm: Y[:, i] for i, nm in enumerate(OUTPUT_NAMES)}
    em = plant.emissions_batch(sig)
    cols = _frame_from_outputs(Y, OUTPUT_NAMES, plant.fuel_path)
    df = pd.DataFrame({"time_s": np.round(time_s, 9), "kind": "transient", "segment": int(segment), "trace": name,
                       **cols})
    df["w_inj_mg"] = cmd[:, 0]
    df["nox_ppm"] = np.clip(em["nox_ppm"], *_CLIP["nox_ppm"])     # the head's output within the physical range
    df["soot_pct"] = np.clip(em["soot_pct"], *_CLIP["soot_pct"])  # (an FNN may extrapolate above 100 % opacity)
    df["p_im_trg_kpa"] = np.asarray(p_trg, dtype=float)
    df["chi_egr_trg"] = np.asarray(chi_trg, dtype=float)
    df["u_egr_cmd"] = cmd[:, 1]
    df["u_vgt_cmd"] = cmd[:, 2]
    return df


def excitation_schedule(duration_s: float, dt: float, seed: int, config: ExcitationConfig | None = None, *,
                        stream: int | None = None) -> dict[str, np.ndarray]:
    """The seeded piecewise-constant set-point excitation on the grid ``dt * arange(K + 1)`` (see
    :class:`ExcitationConfig`): ``{"t", "dp_im_kpa", "dchi", "fuel_factor"}``, one independent segment sequence
    per lever (lever ``j`` drawn from ``default_rng([seed, stream, j])``, default stream
    ``STREAMS['rnn_excitation']``; the schedule of a shorter duration is a prefix of a longer one)."""
    cfg = config or ExcitationConfig()
    cfg.validate()
    f0, f1 = (float(v) for v in cfg.fuel_factor)
    levers = (("dp_im_kpa", -cfg.dp_im_kpa, cfg.dp_im_kpa, 0.0), ("dchi", -cfg.dchi, cfg.dchi, 0.0),
              ("fuel_factor", f0, f1, 1.0))
    return _piecewise_levers(duration_s, dt, [int(seed), STREAMS["rnn_excitation"] if stream is None else int(stream)],
                             levers, cfg.hold_s, cfg.p_zero)


def _piecewise_levers(duration_s: float, dt: float, base: list[int], levers, hold_s, p_zero) -> dict[str, np.ndarray]:
    """Independent seeded piecewise-constant signals on ``dt * arange(K + 1)``: lever ``j`` = ``(name, lo, hi,
    zero)`` from ``default_rng([*base, j])``, segments of uniform ``hold_s`` seconds, each ``zero`` with
    probability ``p_zero`` and else uniform in ``[lo, hi]``."""
    K = int(math.floor(duration_s / dt + 1e-9))
    out: dict[str, np.ndarray] = {"t": dt * np.arange(K + 1)}
    for j, (name, lo, hi, zero) in enumerate(levers):
        rng = np.random.default_rng([*base, j])          # one stream per lever: a longer schedule extends it
        v = np.empty(K + 1)
        k = 0
        while k <= K:
            n = max(1, int(round(rng.uniform(*hold_s) / dt)))
            val = zero if rng.random() < p_zero else float(rng.uniform(lo, hi))
            v[k:k + n] = val
            k += n
        out[name] = v
    return out


def actuator_excitation_schedule(duration_s: float, dt: float, seed: int,
                                 config: ActuatorExcitationConfig | None = None, *,
                                 stream: int | None = None) -> dict[str, np.ndarray]:
    """The seeded actuator excitation (:class:`ActuatorExcitationConfig`) on ``dt * arange(K + 1)``:
    ``{"t", "degr_pct", "dvgt_pct", "fuel_factor"}``, lever ``j`` from ``default_rng([seed, stream, j])``
    (default stream ``STREAMS['rnn_actuators']``); a shorter schedule is a prefix of a longer one."""
    cfg = config or ActuatorExcitationConfig()
    cfg.validate()
    levers = (("degr_pct", *cfg.degr_pct, 0.0), ("dvgt_pct", *cfg.dvgt_pct, 0.0),
              ("fuel_factor", *cfg.fuel_factor, 1.0))
    return _piecewise_levers(duration_s, dt, [int(seed), STREAMS["rnn_actuators"] if stream is None else int(stream)],
                             levers, cfg.hold_s, cfg.p_zero)


class ExcitedMapSupervisor:
    """The map supervisor ("w/o EMPC", :class:`lmpc.control.baseline.MapSupervisor`) plus a set-point excitation.

    Call ``k`` of :meth:`step` (counted from :meth:`reset`; the loop calls it every supervisor sample)
    returns ``[clip(p_trg + dp[k]), clip(chi_trg + dchi[k]), f[k] w_trg]`` with the map targets at the cycle's
    speed and fuel target and the offsets of :func:`excitation_schedule` (clipping: :class:`ExcitationConfig`).
    ``info`` carries the map targets and the applied offsets.
    """

    name = "maps+excitation"

    def __init__(self, maps, schedule: Mapping[str, np.ndarray], config: ExcitationConfig | None = None) -> None:
        self.maps = maps
        self.cfg = config or ExcitationConfig()
        self.dp = np.asarray(schedule["dp_im_kpa"], dtype=float)
        self.dchi = np.asarray(schedule["dchi"], dtype=float)
        self.ff = np.asarray(schedule["fuel_factor"], dtype=float)
        self._k = 0

    def config(self) -> dict[str, Any]:
        return {"controller": "ExcitedMapSupervisor", "excitation": asdict(self.cfg)}

    def reset(self, measurement: Mapping[str, Any] | None = None, references: Mapping[str, Any] | None = None) -> None:
        self._k = 0

    def step(self, measurement: Mapping[str, Any], references: Mapping[str, Any]):
        from ..control.base import ControlStep

        t0 = time.perf_counter()
        k = min(self._k, self.dp.size - 1)
        self._k += 1
        n_e = _scalar(references["n_e"])
        w = max(_scalar(references["w_inj_trg"]), 0.0)
        p, chi = (float(_scalar(v)) for v in self.maps.setpoints(n_e, max(w, 1.0)))
        c = self.cfg
        p_lo = max(float(c.p_im_range_kpa[0]), min(p, float(c.p_im_floor_kpa)))
        p_ref = float(np.clip(p + self.dp[k], p_lo, float(c.p_im_range_kpa[1])))
        chi_ref = float(np.clip(chi + self.dchi[k], float(c.chi_range[0]), float(c.chi_range[1])))
        w_sup = float(self.ff[k]) * w
        return ControlStep(u=np.array([p_ref, chi_ref, w_sup]), status="none",
                           timings={"total": time.perf_counter() - t0},
                           info={"p_im_trg_kpa": p, "chi_trg": chi, "w_inj_trg": w, "fuel_factor": float(self.ff[k])})


def simulate_closed_loop(plant, t, n_e, w_inj, maps, *, excitation: Mapping[str, np.ndarray] | None = None,
                         excitation_config: ExcitationConfig | None = None, airpath=None, dt_log: float = 0.1,
                         dt_ctrl: float = 0.02, envelope: Any = "default", smoke_limiter: bool = False,
                         name: str = "trace", segment: int = 0):
    """Drive a :class:`~lmpc.engine.hifi.HighFidelityPlant` in the hierarchical loop with an excited map supervisor.

    The loop is :class:`lmpc.sim.loop.LoopCore` (the tick logic of :func:`lmpc.sim.loop.run_closed_loop`):
    the airpath controller (default :class:`lmpc.control.airpath.AirpathMPC`, QP variant, OSQP) every
    ``dt_ctrl`` tracking the set-points of :class:`ExcitedMapSupervisor` (every ``dt_log``), the fuel limited by
    the envelope's full-load limit (and the smoke limiter when enabled), the plant at its own ``dt``.
    ``excitation`` (:func:`excitation_schedule` on the ``dt_log`` grid; default none: the plain map supervisor)
    holds the offsets.  Speed and fuel target are interpolated linearly on ``t``.

    Returns
    -------
    pandas.DataFrame
        The columns of :func:`simulate_map_driven` (``p_im_kpa``, ``chi_egr`` measured; ``w_inj_mg`` the fuel
        command reaching the plant from the sample on; ``p_im_trg_kpa``, ``chi_egr_trg`` the map targets at the
        cycle's speed and fuel target) plus ``p_im_ref_kpa``, ``chi_ref`` (the excited set-points),
        ``fuel_factor`` and ``w_inj_trg_mg``.
    """

    from ..cycles import DriveCycle
    from ..sim.loop import LoopCore

    t = np.asarray(t, dtype=float)
    w_trg = np.clip(np.asarray(w_inj, dtype=float), 0.0, 250.0)
    cyc = DriveCycle(time=t, n_e=np.asarray(n_e, dtype=float), torque=None, motoring=w_trg <= 0.0,
                     w_inj_trg=w_trg, name=name)
    ecfg = excitation_config or ExcitationConfig()
    K = int(math.floor((t[-1] - t[0]) / dt_log + 1e-9))
    if excitation is None:
        excitation = {"dp_im_kpa": np.zeros(K + 1), "dchi": np.zeros(K + 1), "fuel_factor": np.ones(K + 1)}
    sup = ExcitedMapSupervisor(maps, excitation, ecfg)
    if airpath is None:
        from ..control.airpath import AirpathMPC

        airpath = AirpathMPC(dt=dt_ctrl, variant="qp", solver="osqp")
    core = LoopCore(cyc, airpath, supervisor=sup, plant=plant, emissions=None, envelope=envelope,
                    smoke_limiter=smoke_limiter, dt_plant=plant.dt, dt_airpath=dt_ctrl, dt_supervisor=dt_log,
                    log_dt=dt_log, t_start=float(t[0]), duration=K * dt_log)
    n_log = core.n_log
    Y, cmd, ref = [], [], []
    for i in range(core.n_steps + 1):
        if core.is_supervisor_tick(i):
            core.run_supervisor(i)
        logged = i % n_log == 0
        if logged:
            Y.append(plant.output_vector())
        core.tick(i)
        if logged:
            inf = core.last_sup.info
            cmd.append((max(core.w_cmd, 1.0), core.u_ap[0], core.u_ap[1]))
            ref.append((core.sup_u[0], core.sup_u[1], inf["p_im_trg_kpa"], inf["chi_trg"], inf["fuel_factor"],
                        inf["w_inj_trg"]))
    Y, cmd, ref = np.asarray(Y), np.asarray(cmd), np.asarray(ref)
    df = _rnn_frame(plant, Y, dt_log * np.arange(len(Y)), cmd, ref[:, 2], ref[:, 3], name, segment)
    df["p_im_ref_kpa"] = ref[:, 0]
    df["chi_ref"] = ref[:, 1]
    df["fuel_factor"] = ref[:, 4]
    df["w_inj_trg_mg"] = ref[:, 5]
    return df


def generate_rnn_traces(emission_head, config: RNNDataConfig | None = None, *, maps=None, envelope=None,
                        progress: bool = False) -> list:
    """RNN identification traces from the high-fidelity plant with ``emission_head`` (the FNN).

    Order: the cycles of ``config.cycles`` that are available (the WHTC first; the FTP only when its
    table exists), then ``n_extra`` seeded transient schedules (:func:`transient_schedule`, streams
    ``STREAMS['rnn_extra'] + j``).  Each trace is one DataFrame (see :func:`simulate_map_driven`) with its
    own ``segment``.
    """
    from tqdm.auto import tqdm

    from ..cycles import default_ftp_path, load_cycle
    from ..engine.hifi import HighFidelityPlant

    cfg = config or RNNDataConfig()
    cfg.validate()
    if maps is None or envelope is None:
        m, e = default_calibration()
        maps = maps if maps is not None else m
        envelope = envelope if envelope is not None else e
    jobs: list[tuple[str, np.ndarray, np.ndarray, np.ndarray]] = []
    for name in cfg.cycles:
        key = name.lower()
        if key == "ftp":
            path = Path(cfg.ftp_path) if cfg.ftp_path else default_ftp_path()
            if not path.is_file():
                continue
            cyc = load_cycle("ftp", envelope, ftp_path=path)
        else:
            cyc = load_cycle(name, envelope)
        tt, nn, ww = cyc.time, cyc.n_e, cyc.w_inj_trg
        if cfg.max_duration_s is not None:
            m_ = tt <= tt[0] + cfg.max_duration_s + 1e-9
            tt, nn, ww = tt[m_], nn[m_], ww[m_]
        jobs.append((cyc.name, tt, nn, ww))
    tcfg = TransientConfig()
    for j in range(int(cfg.n_extra)):
        tt, nn, ww, _ = transient_schedule(cfg.extra_duration_s, 0.1, cfg.seed, envelope, tcfg,
                                           stream=STREAMS["rnn_extra"] + j)
        jobs.append((f"extra{j}", tt, nn, ww))
    plant = HighFidelityPlant(emission_head, dt=cfg.dt_plant)
    traces = []
    for seg, (name, tt, nn, ww) in enumerate(tqdm(jobs, desc="RNN data", disable=not progress, leave=False)):
        if cfg.mode == "closed_loop":
            exc = excitation_schedule(float(tt[-1] - tt[0]), cfg.dt, cfg.seed, cfg.excitation,
                                      stream=STREAMS["rnn_excitation"] + seg)
            traces.append(simulate_closed_loop(plant, tt, nn, ww, maps, excitation=exc,
                                               excitation_config=cfg.excitation, dt_log=cfg.dt,
                                               dt_ctrl=cfg.dt_ctrl, envelope=envelope,
                                               smoke_limiter=cfg.smoke_limiter, name=name, segment=seg))
        else:
            axc = None
            if cfg.mode == "actuator_excited":
                axc = actuator_excitation_schedule(float(tt[-1] - tt[0]), cfg.dt_ctrl, cfg.seed, cfg.actuator_excitation,
                                                   stream=STREAMS["rnn_actuators"] + seg)
            traces.append(simulate_map_driven(plant, tt, nn, ww, maps, dt_log=cfg.dt, dt_ctrl=cfg.dt_ctrl,
                                              envelope=envelope, smoke_limiter=cfg.smoke_limiter, name=name,
                                              segment=seg, actuator_excitation=axc))
    return traces


def save_traces(traces: Sequence, path: str | os.PathLike) -> Path:
    """Write traces (one table, distinguished by ``segment``) as Parquet or CSV, validated (require="rnn")."""
    import pandas as pd

    from .schema import save_dyno

    return save_dyno(pd.concat(list(traces), ignore_index=True), path, require="rnn")


def load_traces(path: str | os.PathLike) -> list:
    """Read traces written by :func:`save_traces`: one DataFrame per segment, in segment order."""
    from .schema import load_dyno

    df = load_dyno(path, require="rnn")
    seg = df["segment"].to_numpy() if "segment" in df.columns else np.zeros(len(df))
    return [df[seg == s].reset_index(drop=True) for s in dict.fromkeys(seg.tolist())]
