r"""The transient set of the generated dyno data (**ASSUMED** stand-in for the paper's OEM data).

**Transient set** (:func:`generate_transient`, 3600 s at 10 Hz = 36001 samples).  A seeded schedule of
random speed/load steps and ramps (:func:`transient_schedule`; speed rate-limited as a dynamometer,
torque demand -> fuel through the envelope) -- not the WHTC, which is kept for validation and control.
The nominal non-MPC controller (:func:`nominal_step`, every 20 ms; its PI loops are
:class:`lmpc.control.baseline.PIAirpath`, :func:`nominal_controller`): feedforward from the actuator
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
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from ...errors import ConfigurationError
from ..schema import validate_dyno
from .common import STREAMS, NoiseModel, default_calibration, fnn_columns, scalar

__all__ = ["TransientConfig", "transient_schedule", "nominal_controller", "nominal_step", "generate_transient"]


@dataclass
class TransientConfig:
    """The transient recording: schedule, nominal controller and logging (see the module docstring)."""

    duration_s: float = 3600.0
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
    #: the recording's airpath controller: ``"pi"`` (map feed-forward + PI, :func:`nominal_controller`; the
    #: shipped set) or ``"mpc"`` (the closed loops' airpath MPC :func:`lmpc.control.airpath.make_airpath` on the
    #: map set-points, so the data hold the actuator positions the closed loops run at)
    airpath: str = "pi"
    #: align the analyser channels to the engine signals (dead-time shift + lag compensation,
    #: :func:`lmpc.data.align.align_emissions`); the raw analyser values are kept as ``*_analyser``
    align_emissions: bool = True

    def validate(self) -> None:
        """Raise :class:`~lmpc.errors.ConfigurationError` naming the first field out of range."""
        for name in ("duration_s", "dt_log", "dt_ctrl", "dt_plant"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigurationError(f"TransientConfig.{name}: expected > 0, got {v!r}")
        r1 = self.dt_ctrl / self.dt_plant
        r2 = self.dt_log / self.dt_ctrl
        if abs(r1 - round(r1)) > 1e-9 or abs(r2 - round(r2)) > 1e-9:
            raise ConfigurationError(f"TransientConfig: dt_ctrl ({self.dt_ctrl}) must be a multiple of dt_plant "
                                     f"({self.dt_plant}) and dt_log ({self.dt_log}) of dt_ctrl")
        if self.airpath not in ("pi", "mpc"):
            raise ConfigurationError(f"TransientConfig.airpath: expected 'pi' or 'mpc', got {self.airpath!r}")
        if self.airpath == "mpc" and abs(self.dt_ctrl - 0.02) > 1e-12:
            raise ConfigurationError(f"TransientConfig.dt_ctrl: the airpath MPC runs at 0.02 s, got {self.dt_ctrl}")


def transient_schedule(duration_s: float, dt: float, seed: int, envelope=None,
                       config: TransientConfig | None = None, stream: int = STREAMS["schedule"]):
    """Return a seeded schedule of random speed/load steps and ramps inside the envelope (not the WHTC).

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


def nominal_controller(maps, config: TransientConfig | None = None, dt: float = 0.02):
    """Return the PI loops of the recording's nominal controller.

    A :class:`lmpc.control.baseline.PIAirpath` with the :class:`TransientConfig` gains, integrators bounded to +-``i_max_pct``, no rate limit.
    """
    from ...control.baseline import PIAirpath

    c = config or TransientConfig()
    return PIAirpath(maps, kp_egr=c.kp_egr, ki_egr=c.ki_egr, kp_vgt=c.kp_vgt, ki_vgt=c.ki_vgt, dt=dt,
                     rate_limit=None, i_max=c.i_max_pct)


def nominal_step(ctrl, envelope, config: TransientConfig, n_e: float, w_dem: float,
                 y: Mapping[str, float], x: np.ndarray | None = None, maps=None) -> tuple[float, float, float, dict]:
    r"""One 20-ms sample of the recording's controller (``config.airpath``).

    Fuel :math:`w = \min(w_{dem}, \text{envelope.fuel\_limit}(N_e, W_{ei}, X_{Oim}))` (the full-load
    limit; the dynamic smoke limiter from the current plant signals only with ``smoke_limiter``), clipped
    to 1-250 mg/stroke; the map set-points :math:`p_{im,trg}, \chi_{egr,trg}` and feed-forward at
    :math:`(N_e, w)` (``maps``, default: those of the PI loops).  With ``airpath="pi"`` the commands come from
    ``ctrl`` (:class:`lmpc.control.baseline.PIAirpath`, see :func:`nominal_controller`) on the errors
    :math:`e_\chi = \chi_{egr,trg} - \chi_{egr}`, :math:`e_p = p_{im,trg} - p_{im}`; with ``"mpc"``, ``ctrl``
    is an airpath MPC (:func:`lmpc.control.airpath.make_airpath`) given the plant state ``x`` and the set-points.  ``y`` holds the plant signals ``p_im`` [Pa], ``chi_egr``,
    ``W_ei``, ``X_Oim``.  Returns ``(w, u_egr, u_vgt, info)``.
    """
    if config.smoke_limiter:
        lim = scalar(envelope.fuel_limit(n_e, y["W_ei"], y["X_Oim"]))
    else:
        lim = scalar(envelope.fuel_limit(n_e))
    w = float(np.clip(min(float(w_dem), lim), 1.0, 250.0))
    maps = maps if maps is not None else ctrl.ff.maps
    p_trg, chi_trg = (scalar(a) for a in maps.setpoints(n_e, w))
    info = {"p_im_trg_kpa": p_trg, "chi_egr_trg": chi_trg, "w_dem": float(w_dem)}
    if config.airpath == "mpc":
        st = ctrl.step({"x": x}, {"p_im_ref": p_trg, "chi_ref": chi_trg, "n_e": n_e, "w_inj": w})
        return w, float(st.u[0]), float(st.u[1]), info
    e_ff, v_ff = (scalar(a) for a in maps.actuators(n_e, w))
    g, v = ctrl.control((e_ff, v_ff), chi_trg - y["chi_egr"], p_trg - y["p_im"] / 1e3)
    return w, float(g), float(v), info


def generate_transient(config: TransientConfig | None = None, seed: int = 0, *, maps=None, envelope=None,
                       noise: NoiseModel | None = None, progress: bool = False):
    """Record the transient set with the nominal controller :func:`nominal_step` (see the module docstring).

    Returns a DataFrame at ``dt_log`` (``kind = transient``, ``segment = 1``) with the schema columns and
    the extras ``nox_ppm_true``, ``soot_pct_true`` (EM-1 before the sensors and noise),
    ``p_im_trg_kpa``, ``chi_egr_trg``, ``w_dem_mg`` (fuel demand before limiting), ``lambda_o``.
    """
    import pandas as pd
    from tqdm.auto import tqdm

    from ...engine.emissions import EM1, NOX_SENSOR, OPACIMETER, SensorDynamics
    from ...engine.hifi import evaluate_head
    from ...engine.model import OUTPUT_INDEX, OUTPUT_NAMES
    from ...engine.plant import EnginePlant

    cfg = config or TransientConfig()
    cfg.validate()
    maps, envelope = default_calibration(maps, envelope)
    noise = noise if noise is not None else NoiseModel()
    t, n_sched, w_sched, _ = transient_schedule(cfg.duration_s, cfg.dt_ctrl, seed, envelope, cfg)
    sub = int(round(cfg.dt_ctrl / cfg.dt_plant))
    every = int(round(cfg.dt_log / cfg.dt_ctrl))
    K = t.size - 1
    plant = EnginePlant(dt=cfg.dt_plant)
    w0 = float(min(w_sched[0], scalar(envelope.fuel_limit(n_sched[0]))))
    e0, v0 = (scalar(a) for a in maps.actuators(n_sched[0], w0))
    plant.reset(u0=(w0, e0, v0, float(n_sched[0])), steady=True)
    if cfg.airpath == "mpc":
        from ...control.airpath import make_airpath

        ctrl = make_airpath()
        p0, c0 = (scalar(a) for a in maps.setpoints(n_sched[0], w0))
        ctrl.reset({"x": plant.x}, {"p_im_ref": p0, "chi_ref": c0, "n_e": float(n_sched[0]), "w_inj": w0},
                 u0=(e0, v0))
    else:
        ctrl = nominal_controller(maps, cfg, dt=cfg.dt_ctrl)
    Y = np.empty((K + 1, len(OUTPUT_NAMES)))
    extra = np.empty((K + 1, 3))
    idx = {k: OUTPUT_INDEX[k] for k in ("p_im", "chi_egr", "W_ei", "X_Oim")}
    bar = tqdm(total=K, desc="transient recording", disable=not progress, leave=False)
    for k in range(K + 1):
        y = plant.output_vector()
        Y[k] = y
        ym = {name: float(y[i]) for name, i in idx.items()}
        w, g, v, info = nominal_step(ctrl, envelope, cfg, float(n_sched[k]), float(w_sched[k]), ym, plant.x, maps)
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
    cols = fnn_columns(Y[keep], OUTPUT_NAMES)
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
        from ..align import align_emissions

        align_emissions(df, cfg.dt_log)
    return validate_dyno(df, source="generate_transient", require="all")
