r"""RNN identification traces from the high-fidelity plant (paper §II-B, Fig. "RNN SID"; **ASSUMED** plant).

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
  (:func:`lmpc.control.airpath.make_airpath`, QP, OSQP) tracking the map set-points plus a seeded
  piecewise-constant excitation in the EMPC's decision space (:class:`ExcitationConfig`,
  :func:`excitation_schedule`, :class:`ExcitedMapSupervisor`): p_im set-point +-30 kPa, chi_egr set-point +-0.1
  (inside [0, 0.6]), fuel factor 0.9-1.0, each held 0.5-4 s, a quarter of the segments at zero
  (:func:`simulate_closed_loop`).  Same columns as the map-driven traces (RNN inputs = the *measured* p_im and
  chi_egr) plus ``p_im_ref_kpa``, ``chi_ref``, ``fuel_factor``, ``w_inj_trg_mg``.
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

from ...errors import ConfigurationError
from .common import CLIP, STREAMS, default_calibration, fnn_columns, scalar
from .transient import TransientConfig, transient_schedule

__all__ = ["RNN_DATA_MODES", "ExcitationConfig", "ActuatorExcitationConfig", "RNNDataConfig", "simulate_map_driven",
           "excitation_schedule", "actuator_excitation_schedule", "ExcitedMapSupervisor", "simulate_closed_loop",
           "generate_rnn_traces", "save_traces", "load_traces"]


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
        """Raise :class:`~lmpc.errors.ConfigurationError` naming the first field out of range."""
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
        """Raise :class:`~lmpc.errors.ConfigurationError` naming the first field out of range."""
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
        """Raise :class:`~lmpc.errors.ConfigurationError` naming the first field out of range."""
        if self.mode not in RNN_DATA_MODES:
            raise ConfigurationError(f"RNNDataConfig.mode: expected one of {RNN_DATA_MODES}, got {self.mode!r}")
        self.excitation.validate()
        self.actuator_excitation.validate()

    @classmethod
    def closed_loop(cls, **kw) -> RNNDataConfig:
        """Return the closed-loop identification set: ``mode="closed_loop"``, the default excitation, 4 extras."""
        base: dict[str, Any] = dict(mode="closed_loop", n_extra=4)
        base.update(kw)
        return cls(**base)

    @classmethod
    def tiny(cls, **kw) -> RNNDataConfig:
        """Return a small, fast set: the first 120 s of the WHTC and one 60 s extra schedule."""
        base: dict[str, Any] = dict(cycles=("whtc",), n_extra=1, extra_duration_s=60.0, max_duration_s=120.0)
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
    from ...engine.model import OUTPUT_INDEX, OUTPUT_NAMES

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
    plant.reset(u0=(float(w[0]), float(scalar(maps.actuators(n[0], w[0])[0])),
                    float(scalar(maps.actuators(n[0], w[0])[1])), float(n[0])), steady=True)
    Y = np.empty((K + 1, len(OUTPUT_NAMES)))
    cmd = np.empty((K + 1, 3))
    i_wei, i_xo = OUTPUT_INDEX["W_ei"], OUTPUT_INDEX["X_Oim"]
    for k in range(K + 1):
        y = plant.output_vector()
        Y[k] = y
        if smoke_limiter:
            wk = min(float(w[k]), scalar(envelope.fuel_limit(n[k], y[i_wei], y[i_xo])))
            e_k, v_k = (scalar(a) for a in maps.actuators(n[k], wk))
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
    """Return the RNN-trace table of logged plant outputs ``Y``, the commands and the map targets.

    ``Y``: rows in :data:`OUTPUT_NAMES` order; ``cmd`` = (fuel, EGR, VGT).  Columns: time, ids, the FNN
    inputs, ``w_inj_mg``, the emission head's ``nox_ppm``/``soot_pct`` (clipped to [0, 5000] ppm / [0, 100] %), the targets and the actuator commands.
    """
    import pandas as pd

    from ...engine.model import OUTPUT_NAMES

    sig = {nm: Y[:, i] for i, nm in enumerate(OUTPUT_NAMES)}
    em = plant.emissions_batch(sig)
    cols = fnn_columns(Y, OUTPUT_NAMES, plant.fuel_path)
    df = pd.DataFrame({"time_s": np.round(time_s, 9), "kind": "transient", "segment": int(segment), "trace": name,
                       **cols})
    df["w_inj_mg"] = cmd[:, 0]
    df["nox_ppm"] = np.clip(em["nox_ppm"], *CLIP["nox_ppm"])     # the head's output within the physical range
    df["soot_pct"] = np.clip(em["soot_pct"], *CLIP["soot_pct"])  # (an FNN may extrapolate above 100 % opacity)
    df["p_im_trg_kpa"] = np.asarray(p_trg, dtype=float)
    df["chi_egr_trg"] = np.asarray(chi_trg, dtype=float)
    df["u_egr_cmd"] = cmd[:, 1]
    df["u_vgt_cmd"] = cmd[:, 2]
    return df


def excitation_schedule(duration_s: float, dt: float, seed: int, config: ExcitationConfig | None = None, *,
                        stream: int | None = None) -> dict[str, np.ndarray]:
    """Return the seeded piecewise-constant set-point excitation on the grid ``dt * arange(K + 1)``.

    See :class:`ExcitationConfig`: ``{"t", "dp_im_kpa", "dchi", "fuel_factor"}``, one independent segment sequence
    per lever (lever ``j`` drawn from ``default_rng([seed, stream, j])``, default stream
    ``STREAMS['rnn_excitation']``; the schedule of a shorter duration is a prefix of a longer one).
    """
    cfg = config or ExcitationConfig()
    cfg.validate()
    f0, f1 = (float(v) for v in cfg.fuel_factor)
    levers = (("dp_im_kpa", -cfg.dp_im_kpa, cfg.dp_im_kpa, 0.0), ("dchi", -cfg.dchi, cfg.dchi, 0.0),
              ("fuel_factor", f0, f1, 1.0))
    return _piecewise_levers(duration_s, dt, [int(seed), STREAMS["rnn_excitation"] if stream is None else int(stream)],
                             levers, cfg.hold_s, cfg.p_zero)


def _piecewise_levers(duration_s: float, dt: float, base: list[int], levers, hold_s, p_zero) -> dict[str, np.ndarray]:
    """Return independent seeded piecewise-constant signals on ``dt * arange(K + 1)``.

    Lever ``j`` = ``(name, lo, hi, zero)`` from ``default_rng([*base, j])``, segments of uniform ``hold_s`` seconds, each ``zero`` with
    probability ``p_zero`` and else uniform in ``[lo, hi]``.
    """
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
    """Return the seeded actuator excitation (:class:`ActuatorExcitationConfig`) on ``dt * arange(K + 1)``.

    ``{"t", "degr_pct", "dvgt_pct", "fuel_factor"}``, lever ``j`` from ``default_rng([seed, stream, j])``
    (default stream ``STREAMS['rnn_actuators']``); a shorter schedule is a prefix of a longer one.
    """
    cfg = config or ActuatorExcitationConfig()
    cfg.validate()
    levers = (("degr_pct", *cfg.degr_pct, 0.0), ("dvgt_pct", *cfg.dvgt_pct, 0.0),
              ("fuel_factor", *cfg.fuel_factor, 1.0))
    return _piecewise_levers(duration_s, dt, [int(seed), STREAMS["rnn_actuators"] if stream is None else int(stream)],
                             levers, cfg.hold_s, cfg.p_zero)


class ExcitedMapSupervisor:
    """The map supervisor ("w/o EMPC", :class:`lmpc.control.baseline.MapSupervisor`) plus a set-point excitation.

    The map targets are those of a :class:`~lmpc.control.baseline.MapSupervisor` (attribute ``base``).

    Call ``k`` of :meth:`step` (counted from :meth:`reset`; the loop calls it every supervisor sample)
    returns ``[clip(p_trg + dp[k]), clip(chi_trg + dchi[k]), f[k] w_trg]`` with the map targets at the cycle's
    speed and fuel target and the offsets of :func:`excitation_schedule` (clipping: :class:`ExcitationConfig`).
    ``info`` carries the map targets and the applied offsets.
    """

    name = "maps+excitation"

    def __init__(self, maps, schedule: Mapping[str, np.ndarray], config: ExcitationConfig | None = None) -> None:
        from ...control.baseline import MapSupervisor

        self.base = MapSupervisor(maps)
        self.maps = self.base.maps
        self.cfg = config or ExcitationConfig()
        self.dp = np.asarray(schedule["dp_im_kpa"], dtype=float)
        self.dchi = np.asarray(schedule["dchi"], dtype=float)
        self.ff = np.asarray(schedule["fuel_factor"], dtype=float)
        self._k = 0

    def config(self) -> dict[str, Any]:
        """Return the controller's description for run manifests."""
        return {"controller": "ExcitedMapSupervisor", "excitation": asdict(self.cfg)}

    def reset(self, measurement: Mapping[str, Any] | None = None, references: Mapping[str, Any] | None = None) -> None:
        """Restart the excitation schedule at its first sample."""
        self._k = 0

    def step(self, measurement: Mapping[str, Any], references: Mapping[str, Any]):
        """Return the excited map set-points of the next schedule sample (class docstring)."""
        from ...control.base import ControlStep

        t0 = time.perf_counter()
        k = min(self._k, self.dp.size - 1)
        self._k += 1
        p, chi, w = (float(v) for v in self.base.step(measurement, references).u)     # the map targets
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
    the airpath controller (default :func:`lmpc.control.airpath.make_airpath`, QP variant, OSQP) every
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
    from ...cycles import DriveCycle
    from ...sim.loop import LoopCore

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
        from ...control.airpath import make_airpath

        airpath = make_airpath(dt=dt_ctrl, variant="qp", solver="osqp")
    core = LoopCore(cyc, airpath, supervisor=sup, plant=plant, emissions=None, envelope=envelope,
                    smoke_limiter=smoke_limiter, dt_plant=plant.dt, dt_airpath=dt_ctrl, dt_supervisor=dt_log,
                    log_dt=dt_log, t_start=float(t[0]), duration=K * dt_log)
    n_log = core.n_log
    Y_l: list[Any] = []
    cmd_l: list[tuple[float, float, float]] = []
    ref_l: list[tuple[float, ...]] = []
    for i in range(core.n_steps + 1):
        if core.is_supervisor_tick(i):
            core.run_supervisor(i)
        logged = i % n_log == 0
        if logged:
            Y_l.append(plant.output_vector())
        core.tick(i)
        if logged:
            inf = core.last_sup.info
            cmd_l.append((max(core.w_cmd, 1.0), core.u_ap[0], core.u_ap[1]))
            ref_l.append((core.sup_u[0], core.sup_u[1], inf["p_im_trg_kpa"], inf["chi_trg"], inf["fuel_factor"],
                        inf["w_inj_trg"]))
    Y, cmd, ref = np.asarray(Y_l), np.asarray(cmd_l), np.asarray(ref_l)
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

    from ...cycles import default_ftp_path, load_cycle
    from ...engine.hifi import HighFidelityPlant

    cfg = config or RNNDataConfig()
    cfg.validate()
    maps, envelope = default_calibration(maps, envelope)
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

    from ..schema import save_dyno

    return save_dyno(pd.concat(list(traces), ignore_index=True), path, require="rnn")


def load_traces(path: str | os.PathLike) -> list:
    """Read traces written by :func:`save_traces`: one DataFrame per segment, in segment order."""
    from ..schema import load_dyno

    df = load_dyno(path, require="rnn")
    seg = df["segment"].to_numpy() if "segment" in df.columns else np.zeros(len(df))
    return [df[seg == s].reset_index(drop=True) for s in dict.fromkeys(seg.tolist())]
