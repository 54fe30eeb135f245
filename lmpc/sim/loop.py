r"""The multi-rate closed loop: plant every 5 ms, airpath controller every 20 ms, supervisor every 0.1 s.

One tick of :func:`run_closed_loop` at time :math:`t`:

1. every ``dt_supervisor`` (default 0.1 s): the supervisor (a :class:`~lmpc.control.base.Controller`)
   gets the measurement and ``{"n_e", "w_inj_trg"}`` of the cycle (optionally previews) and returns
   :math:`u = [p_{im}^{ref}\,[\mathrm{kPa}],\ \chi^{ref},\ w_{inj}\,[\mathrm{mg}]]`; the default
   :class:`~lmpc.control.baseline.MapSupervisor` reads the calibration maps with :math:`w_{inj} = w_{trg}`
   ("w/o EMPC");
2. the fuel command is limited, :math:`w_{cmd} = \min(w_{inj},\ w_{fl}(N_e),\ w_{smoke})` (the
   envelope's full-load fuel; the smoke limiter :math:`\lambda_O \ge \lambda_{min}` only when enabled);
3. every ``dt_airpath`` (default 20 ms): the airpath controller gets the measurement (the 8 plant states
   and the plant outputs) and ``{"p_im_ref", "chi_ref", "n_e", "w_inj"}`` and returns
   :math:`[u_{egr}, u_{vgt}]`;
4. every ``dt_plant`` (5 ms): the plant advances with the held commands and the speed of the cycle at
   that time (linear interpolation);
5. every ``log_dt`` (default 20 ms): plant signals, emissions (the emission head on the plant outputs,
   optionally through sensor dynamics), references, commands are logged.

The supervisor's measurement (:func:`supervisor_measurement`, the one place it is built) is the plant
measurement plus ``N_e`` [rpm], ``w_inj_trg`` [mg/stroke] of the cycle and the emission head's outputs at that
time (``nox_ppm``, ``soot_pct``, ...; with ``sensors`` also their readings of the last logging instant,
``nox_ppm_meas``, ..., and with ``supervisor_emissions="sensors"`` these readings as ``nox_ppm``/``soot_pct``)
-- what :class:`~lmpc.control.empc.EconomicMPC` reads.  The logged signals are named and united by
:mod:`lmpc.signals` (``docs/signals.md``).  With
``preview`` its references also carry ``preview = {"n_e", "w_inj_trg"}`` over ``supervisor.N`` samples.

The tick logic lives in :class:`LoopCore` (set-up, the supervisor's inputs and the application of its output,
and one plant tick: fuel limit, airpath step, logging, plant step).  :func:`run_closed_loop` drives it in
simulated time; :func:`lmpc.sim.realtime.run_realtime` drives the same object against the wall clock, with
the supervisor in another process.

A controller output that is not finite is never passed on: the last admissible command is held and an
event is recorded (``events``, and ``fallback="nonfinite:hold"`` in the layer table).  The supervisor's
fuel is clipped to ``[0, 250]`` mg and then limited as in step 2 (at least 1 mg reaches the plant, its
lower saturation).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from ..errors import ConfigurationError
from ..result import SimulationResult
from ..signals import MEAS_SUFFIX

__all__ = ["run_closed_loop", "LoopCore", "LOGGED_OUTPUTS", "supervisor_measurement"]

#: plant outputs logged by default
LOGGED_OUTPUTS = ("p_im_kpa", "chi_egr", "p_em", "W_c", "W_egr", "W_eo", "W_f", "lambda_O", "M_e", "n_t",
                  "u_egr_act", "u_vgt_act", "T_em", "X_Oim", "omega_t")


def _hash_cycle(cycle) -> str:
    import hashlib

    h = hashlib.sha256()
    for a in (cycle.time, cycle.n_e, cycle.w_inj_trg):
        h.update(np.ascontiguousarray(a, dtype=float).tobytes())
    return h.hexdigest()[:16]


#: ASSUMED bytes per plant tick (the cycle on the tick grid: two Python floats and their list slots) and per
#: logged sample (about 45 logged signals, a Python float and a list slot each)
_BYTES_PER_TICK, _BYTES_PER_LOG = 72, 45 * 32


def check_run_memory(duration_s: float, dt_plant: float = 0.005, log_dt: float = 0.02,
                     available: float | None = None) -> float:
    """Estimate the memory of a closed-loop run [bytes] before allocating; raise when it cannot fit.

    Raises :class:`~lmpc.errors.ConfigurationError` (naming the duration, the estimate and the memory
    available) when the estimate exceeds half the available memory (``available`` bytes; default: the
    machine's available physical memory).
    """
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ConfigurationError(f"the run's duration must be a finite number of seconds > 0, got {duration_s}")
    est = duration_s / dt_plant * _BYTES_PER_TICK + duration_s / log_dt * _BYTES_PER_LOG
    if available is None:
        try:
            import os

            available = float(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
        except (ValueError, OSError, AttributeError):   # pragma: no cover - no sysconf
            available = 16.0 * 2**30
    if est > 0.5 * available:
        raise ConfigurationError(
            f"a closed-loop run of {duration_s:g} s ({duration_s / dt_plant:.3g} plant ticks of {dt_plant} s) needs "
            f"about {est / 2**30:.3g} GiB of memory, more than half of the {available / 2**30:.3g} GiB available; "
            "simulate a shorter excerpt (t_start/duration) or check the cycle's time column")
    return est


def _ratio(a: float, b: float, what: str) -> int:
    r = a / b
    n = int(round(r))
    if n < 1 or abs(r - n) > 1e-9:
        raise ConfigurationError(f"{what}: {a} s must be a whole multiple of {b} s")
    return n


def supervisor_measurement(plant: Mapping[str, Any], n_e: float, w_inj_trg: float,
                           emissions: Mapping[str, Any] | None = None, readings: Mapping[str, float] | None = None,
                           *, emissions_from: str = "head") -> dict[str, Any]:
    """Build the supervisor's (the EMPC's) measurement at one supervisor tick -- here and nowhere else.

    The simulated-time loop, the real-time loop (which sends it to the supervisor's process) and the
    study's :class:`~lmpc.studies.reproduce.LoopSupervisor` all use this one dict.

    Parameters
    ----------
    plant : mapping
        The plant measurement (:meth:`LoopCore.measurement`: the outputs and ``x``; with an estimator the
        outputs at the estimated state).
    n_e, w_inj_trg : float
        Engine speed [rpm] and fuel target [mg/stroke] of the cycle now (keys ``N_e``, ``w_inj_trg``).
    emissions : mapping, optional
        The emission head's outputs on ``plant`` (``nox_ppm``, ``soot_pct``, ...): the paper's measured or
        estimated NOx and soot (the FNN "virtual sensor").
    readings : mapping, optional
        The emission sensors' last readings (``nox_ppm_meas``, ``soot_pct_meas``), added as they are.
    emissions_from : {"head", "sensors"}
        ``"sensors"``: ``nox_ppm``/``soot_pct`` are the sensors' readings (lagged, delayed) instead of the
        head's values; a channel without a reading yet keeps the head's value (the sensors start at it).

    Returns
    -------
    dict
        ``plant`` + ``N_e`` + ``w_inj_trg`` + the emissions + the readings (a new dict).
    """
    m = dict(plant)
    m["N_e"], m["w_inj_trg"] = n_e, w_inj_trg
    if emissions is not None:
        for k, v in emissions.items():
            m[k] = float(np.asarray(v))
    if readings:
        for k, v in readings.items():
            m[k] = v
        if emissions_from == "sensors":
            for k, v in readings.items():
                if k.endswith(MEAS_SUFFIX):
                    m[k[: -len(MEAS_SUFFIX)]] = v
    return m


class LoopCore:
    """The state of one hierarchical closed loop and its tick steps (module docstring).

    Shared by the simulated-time loop (:func:`run_closed_loop`) and the wall-clock loop
    (:func:`lmpc.sim.realtime.run_realtime`).  Construction validates the rates, resets the plant to the steady
    state of the first cycle point, resets the controllers and makes the first supervisor step at ``t0``.

    One tick ``i`` (time ``t0 + i dt_plant``) is::

        if core.is_supervisor_tick(i):
            core.apply_supervisor(supervisor.step(*core.supervisor_inputs(i)), core.time(i))
        core.tick(i)          # fuel limit, airpath step (every n_ap ticks), logging, plant step

    for ``i = 0 .. n_steps``; :meth:`result` then builds the :class:`SimulationResult`.  The parameters are
    those of :func:`run_closed_loop`.
    """

    def __init__(self, cycle, airpath, *, supervisor=None, plant=None, emissions: Callable | str | None = "em1",
                 sensors=None, envelope: Any = "default", smoke_limiter: bool = False, lambda_min: float = 1.25,
                 dt_plant: float = 0.005, dt_airpath: float = 0.02, dt_supervisor: float = 0.1,
                 log_dt: float = 0.02, t_start: float | None = None, duration: float | None = None,
                 preview: bool = False, validation: Any = "default",
                 measurement_faults: Callable | None = None, estimator: Any = None,
                 supervisor_emissions: str = "head") -> None:
        from ..engine.plant import EnginePlant
        from .validation import setup_validation

        if airpath is None:
            from ..control.airpath import make_airpath

            airpath = make_airpath(dt=dt_airpath)
        if supervisor is None:
            from ..control.baseline import MapSupervisor

            supervisor = MapSupervisor()
        if isinstance(emissions, str):
            if emissions != "em1":
                raise ConfigurationError(f"emissions must be a callable, 'em1' or None, got {emissions!r}")
            from ..engine.emissions import EM1

            emissions = EM1()
        if isinstance(envelope, str) and envelope == "default":
            try:
                from ..engine.envelope import default_envelope

                envelope = default_envelope()
            except Exception:  # no envelope shipped: use the spec's full-load limit
                envelope = None
        plant = plant if plant is not None else EnginePlant(dt=dt_plant)
        if abs(plant.dt - dt_plant) > 1e-12:
            raise ConfigurationError(f"plant.dt = {plant.dt} s differs from dt_plant = {dt_plant} s")
        self.cycle, self.airpath, self.supervisor, self.plant = cycle, airpath, supervisor, plant
        self.emissions, self.sensors, self.envelope = emissions, sensors, envelope
        if supervisor_emissions not in ("head", "sensors"):
            raise ConfigurationError(f"supervisor_emissions must be 'head' or 'sensors', got {supervisor_emissions!r}")
        if supervisor_emissions == "sensors" and (sensors is None or emissions is None):
            raise ConfigurationError("supervisor_emissions='sensors' needs sensors= (and an emission head)")
        self.supervisor_emissions = supervisor_emissions
        self.smoke_limiter, self.lambda_min, self.preview = bool(smoke_limiter), float(lambda_min), bool(preview)
        self.dt_plant, self.dt_airpath, self.dt_supervisor, self.log_dt = dt_plant, dt_airpath, dt_supervisor, log_dt
        self.n_ap = _ratio(dt_airpath, dt_plant, "dt_airpath")
        self.n_sup = _ratio(dt_supervisor, dt_plant, "dt_supervisor")
        self.n_log = _ratio(log_dt, dt_plant, "log_dt")
        t0 = float(cycle.time[0] if t_start is None else t_start)
        t_end = float(cycle.time[-1]) if duration is None else t0 + float(duration)
        if not (cycle.time[0] - 1e-9 <= t0 < t_end <= cycle.time[-1] + 1e-9):
            raise ConfigurationError(f"excerpt [{t0}, {t_end}] s is outside the cycle [{cycle.time[0]}, {cycle.time[-1]}] s")
        self.t0 = t0
        self.n_steps = int(math.floor((t_end - t0) / dt_plant + 1e-9))
        check_run_memory(t_end - t0, dt_plant, log_dt)
        self._ct, self._cn, self._cw = cycle.time, cycle.n_e, cycle.w_inj_trg
        # the cycle on the tick grid (interpolated once; the same values as at(time(i)))
        tg = self.time(np.arange(self.n_steps + 1))
        self._tick_ne = np.interp(tg, self._ct, self._cn).tolist()
        self._tick_w = np.interp(tg, self._ct, self._cw).tolist()
        self._N_sup = int(getattr(supervisor, "N", 10) or 10)
        self._N_ap = int(getattr(airpath, "N", 1))
        from ..engine.envelope import full_load_fuel_limit, smoke_limit_fuel

        self._full_load_fuel_limit, self._smoke_limit_fuel = full_load_fuel_limit, smoke_limit_fuel

        # ---------------- initial point: steady state of the maps at the first sample
        n_e0, w0 = self.at(t0)
        sup_ref = {"n_e": n_e0, "w_inj_trg": w0}
        from ..engine.calibration import default_maps

        maps = getattr(supervisor, "maps", None) or default_maps()
        ue0, uv0 = (float(v) for v in maps.actuators(n_e0, max(w0, 1.0)))
        self._u_init = (ue0, uv0)
        plant.reset(u0=(max(w0, 1.0), ue0, uv0, n_e0), steady=True)
        self._y: dict[str, Any] | None = None
        self._emis_cache: tuple[int, dict] | None = None
        self._last_sensor: dict[str, float] = {}
        #: the state estimator block (lmpc.estimation.EstimatorBlock): the controllers then read its estimate
        self.estimator = estimator
        self.est_tab: dict[str, list] = {"t": [], "status": [], "iterations": [], "fallback": []}
        if estimator is not None:
            if abs(estimator.sensors.dt - dt_airpath) > 1e-12:
                raise ConfigurationError(f"estimator sensors sample at {estimator.sensors.dt} s; the estimator runs "
                                         f"every dt_airpath = {dt_airpath} s")
            truth = dict(self.y)
            if emissions is not None:
                truth.update(emissions(self.y))
            estimator.reset(truth, plant.x, (ue0, uv0), (n_e0, max(w0, 1.0)), t0)

        # ---------------- logs
        self.sig: dict[str, list] = {k: [] for k in (
            "n_e", "w_inj_trg_mg", "w_inj_ref_mg", "w_inj_mg", "w_inj_limit_mg", "p_im_trg_kpa", "chi_trg", "p_im_ref_kpa",
            "chi_ref", "u_egr_cmd", "u_vgt_cmd", "u_egr_ff", "u_vgt_ff", "u_egr_fb", "u_vgt_fb")}
        for k in LOGGED_OUTPUTS:
            self.sig[k] = []
        self.emis: dict[str, list] = {}
        self.t_log: list[float] = []
        self.ap_tab: dict[str, list] = {"t": [], "status": [], "iterations": [], "fallback": []}
        self.sup_tab: dict[str, list] = {"t": [], "status": [], "iterations": [], "fallback": []}
        self.events: list[dict[str, Any]] = []
        # measurement validation per layer (lmpc.sim.validation); measurement_faults: an optional
        # (layer, t, measurement) -> measurement hook that corrupts readings (fault-injection studies)
        self.validators = setup_validation(validation)
        self.measurement_faults: Callable | None = measurement_faults
        #: per layer "ok" / "hold" / "maps", and "<layer>_left_maps" flags (True) for the reset after maps
        self._layer_mode: dict[str, Any] = {"supervisor": "ok", "airpath": "ok"}
        if sensors is not None and emissions is not None:
            sensors.reset(emissions(self.y), t0)

        meas = self._supervisor_measurement(0, n_e0, w0)
        # the validators start from the initial (steady) point: a fault at the first sample is then caught too
        for layer, m0 in (("airpath", None), ("supervisor", meas)):
            v = self.validators.get(layer)
            if v is not None:
                v.check(self.measurement()["x"] if m0 is None else m0, t0, n_e0, w0)
        if hasattr(supervisor, "reset"):
            supervisor.reset(meas, sup_ref)
        s = supervisor.step(meas, sup_ref)
        self.sup_u = np.asarray(s.u, dtype=float)
        sup_u = self.sup_u
        self._ap_ref0 = {"p_im_ref": sup_u[0], "chi_ref": sup_u[1], "n_e": n_e0, "w_inj": sup_u[2]}
        self._reset_airpath()
        self.u_ap = np.array([ue0, uv0])
        self.w_cmd = min(max(sup_u[2], 0.0), self.fuel_limit(n_e0, self.y))
        self.last_sup = s
        self._record(self.sup_tab, t0, s, {"p_im_ref_kpa": sup_u[0], "chi_ref": sup_u[1], "w_inj": sup_u[2]})
        self.info_ff, self.info_fb = np.array([ue0, uv0]), np.zeros(2)
        #: perf_counter stamps of the last airpath step (start, end); None when the tick had none
        self.airpath_span: tuple[float, float] | None = None

    # ------------------------------------------------------------------ helpers
    def time(self, i: Any) -> Any:
        """Return the simulated time of tick ``i`` [s] (elementwise for an array of ticks)."""
        return self.t0 + i * self.dt_plant

    @property
    def y(self) -> dict[str, Any]:
        """The plant outputs now (evaluated on first use after a plant step)."""
        if self._y is None:
            self._y = self.plant.outputs()
        return self._y

    def at_tick(self, i: int) -> tuple[float, float]:
        """``(n_e, w_inj_trg)`` of the cycle at tick ``i`` (:meth:`at` of :meth:`time`, precomputed)."""
        return self._tick_ne[i], self._tick_w[i]

    def at(self, t: float) -> tuple[float, float]:
        """``(n_e, w_inj_trg)`` of the cycle at ``t`` (linear interpolation)."""
        return float(np.interp(t, self._ct, self._cn)), float(np.interp(t, self._ct, self._cw))

    def fuel_limit(self, n_e: float, y: Mapping[str, Any]) -> float:
        """Full-load (and, when enabled, smoke) fuel limit [mg/stroke]."""
        env = self.envelope
        lim = float(env.full_load_fuel(n_e)) if env is not None else float(self._full_load_fuel_limit(n_e))
        if self.smoke_limiter:
            lim = min(lim, float(self._smoke_limit_fuel(y["W_ei"], y["X_Oim"], n_e, self.lambda_min)))
        return lim

    def measurement(self) -> dict[str, Any]:
        """Return the plant measurement: its outputs and ``x`` (the 8 states).

        With an estimator: the outputs at the estimated state and ``x`` = the estimate.
        """
        if self.estimator is not None:
            return self.estimator.measurement()
        m = dict(self.y)
        m["x"] = self.plant.x
        return m

    def _emissions_at(self, i: int) -> dict:
        if self._emis_cache is None or self._emis_cache[0] != i:
            head = self.emissions
            if head is None:  # pragma: no cover - callers check for an emission head first
                raise ConfigurationError("the loop has no emission head (emissions=None)")
            self._emis_cache = (i, head(self.y))
        return self._emis_cache[1]

    def _supervisor_measurement(self, i: int, n_e: float, w_trg: float) -> dict[str, Any]:
        m = self.measurement()
        emis = None
        if self.emissions is not None:
            # with an estimator the emissions are the head on the estimated outputs (virtual sensors)
            emis = self._emissions_at(i) if self.estimator is None else self.emissions(m)
        return supervisor_measurement(m, n_e, w_trg, emis, self._last_sensor, emissions_from=self.supervisor_emissions)

    def _reset_airpath(self) -> None:
        meas = self.measurement()
        try:
            self.airpath.reset(meas, self._ap_ref0, u0=self._u_init)
        except TypeError:
            self.airpath.reset(meas, self._ap_ref0)

    def warm_up_airpath(self, n: int = 2) -> None:
        """Run ``n`` airpath steps at the initial point (solver set-up, caches) and reset it again."""
        if n <= 0:
            return
        meas = self.measurement()
        for _ in range(int(n)):
            self.airpath.step(meas, self._ap_ref0)
        self._reset_airpath()

    @staticmethod
    def _record(tab, t, st, extra=None):
        tab["t"].append(t)
        tab["status"].append(str(st.status))
        tab["iterations"].append(int(st.iterations))
        tab["fallback"].append(st.fallback or "")
        for k, v in st.timings.items():
            tab.setdefault(f"{k}_ms", []).append(1e3 * float(v))
        for k, v in (extra or {}).items():
            tab.setdefault(k, []).append(v)

    @staticmethod
    def _fill(tab):
        n = len(tab["t"])
        return {k: np.asarray(v + [np.nan] * (n - len(v)) if len(v) < n else v) for k, v in tab.items()}

    # ------------------------------------------------------------------ the supervisor
    def is_supervisor_tick(self, i: int) -> bool:
        """Tell whether the supervisor is released at tick ``i`` (every ``n_sup`` ticks, after the first step)."""
        return i > 0 and i % self.n_sup == 0

    def supervisor_inputs(self, i: int) -> tuple[dict[str, Any], dict[str, Any]]:
        """``(measurement, references)`` of the supervisor at tick ``i`` (the measurement validated)."""
        t = self.time(i)
        n_e, w_trg = self.at_tick(i)
        meas = self._validate("supervisor", self._supervisor_measurement(i, n_e, w_trg), t, n_e, w_trg)
        ref: dict[str, Any] = {"n_e": n_e, "w_inj_trg": w_trg}
        if self.preview:
            tp = t + self.dt_supervisor * np.arange(self._N_sup)
            ne_p, w_p = np.interp(tp, self._ct, self._cn), np.interp(tp, self._ct, self._cw)
            ref = {"n_e": ne_p, "w_inj_trg": w_p, "preview": {"n_e": ne_p, "w_inj_trg": w_p}}
        return meas, ref

    def apply_supervisor(self, s, t: float, extra: Mapping[str, Any] | None = None) -> None:
        """Take a supervisor output (released at ``t``): non-finite outputs hold the set-points; record it.

        While the supervisor's measurement is invalid beyond the policy's hold time (layer mode ``maps``) the
        output is replaced by the calibration maps' (``fallback="maps:measurement"``).
        """
        if self._layer_mode["supervisor"] == "maps" and s.fallback != "maps:measurement":
            n_e, w_trg = self.at(t)
            s = self._map_step("supervisor", {"n_e": n_e, "w_inj_trg": w_trg})
        cand = np.asarray(s.u, dtype=float).reshape(-1)
        if cand.shape != (3,) or not np.all(np.isfinite(cand)):
            self.events.append({"t": t, "layer": "supervisor", "event": "nonfinite output; previous set-points held"})
            s.fallback = "nonfinite:hold"
        else:
            self.sup_u = cand
        self.last_sup = s
        su = self.sup_u
        row = {"p_im_ref_kpa": su[0], "chi_ref": su[1], "w_inj": su[2]}
        row.update(extra or {})
        self._record(self.sup_tab, t, s, row)

    def run_supervisor(self, i: int) -> None:
        """Step the supervisor in this process at tick ``i`` and apply its output at once (simulated time)."""
        meas, ref = self.supervisor_inputs(i)
        if self._layer_mode["supervisor"] == "maps":
            s = self._map_step("supervisor", ref)
        else:
            if self._layer_mode.pop("supervisor_left_maps", False) and hasattr(self.supervisor, "reset"):
                self.supervisor.reset(meas, ref)
            s = self.supervisor.step(meas, ref)
        self.apply_supervisor(s, self.time(i))

    # ------------------------------------------------------------------ measurement validation
    def _validate(self, layer: str, meas: dict[str, Any], t: float, n_e: float, w: float) -> dict[str, Any]:
        """Apply the fault hook and the layer's validator; set the layer's mode; record the events."""
        if self.measurement_faults is not None:
            meas = self.measurement_faults(layer, t, meas)
        v = self.validators.get(layer) if self.validators else None
        if v is None:
            return meas
        names = [c.name for c in v.channels]
        if layer == "airpath":
            vals, mode, ev = v.check(meas["x"], t, n_e, w)
        else:
            vals, mode, ev = v.check(meas, t, n_e, w)
        prev = self._layer_mode[layer]
        if mode != "ok" or ev:
            meas = dict(meas)
            if layer == "airpath":
                meas["x"] = vals
            else:
                for k, x in zip(names, vals):
                    if k in meas:
                        meas[k] = float(x)
            if mode == "drop":
                meas["dropped"] = [e["channel"] for e in ev if e["action"] == "drop"]
            self.events.extend(ev)
        if prev == "maps" and mode != "maps":
            self._layer_mode[f"{layer}_left_maps"] = True
            self.events.append({"t": float(t), "layer": layer, "event": "measurement valid again; controller reset"})
        elif prev != "maps" and mode == "maps":
            self.events.append({"t": float(t), "layer": layer,
                                "event": "measurement invalid beyond the hold time; calibration maps applied"})
        self._layer_mode[layer] = mode
        return meas

    def _map_step(self, layer: str, ref: Mapping[str, Any]):
        """Return the calibration maps' output for ``layer`` (the fallback while its measurement is invalid)."""
        from ..control.baseline import MapFeedforward, MapSupervisor

        maps = getattr(self.supervisor, "maps", None)
        if layer == "supervisor":
            sup = self.__dict__.setdefault("_map_sup", MapSupervisor(maps))
            r = {"n_e": np.asarray(ref["n_e"]).reshape(-1)[0], "w_inj_trg": np.asarray(ref["w_inj_trg"]).reshape(-1)[0]}
            s = sup.step({}, r)
        else:
            ff = self.__dict__.setdefault("_map_ff", MapFeedforward(maps))
            r = {"n_e": np.asarray(ref["n_e"]).reshape(-1)[0], "w_inj": np.asarray(ref["w_inj"]).reshape(-1)[0]}
            s = ff.step({}, r)
        s.fallback = "maps:measurement"
        return s

    # ------------------------------------------------------------------ the estimator
    def _run_estimator(self, i: int, t: float) -> None:
        """Run the estimator block at an airpath tick.

        Sensors on the plant now, the command and the mean speed and fuel of the last sample; its row in the
        ``estimator`` layer and its events.
        """
        est = self.estimator
        truth = self.y
        nox_v = None
        if self.emissions is not None:
            truth = dict(truth)
            truth.update(self._emissions_at(i))
            nox_v = self.emissions(est.measurement()).get("nox_ppm") if est.has_nox else None
        n_mean = float(np.mean(self._tick_ne[max(i - self.n_ap, 0):i]))
        st = est.step(truth, self.u_ap, (n_mean, max(self.w_cmd, 1.0)), t,
                      nox_virtual=None if nox_v is None else float(np.asarray(nox_v)))
        for e in st.events:
            self.events.append({"t": t, "layer": "estimator", "event": e})
        from ..engine.model import STATE_NAMES

        extra = {f"est_{k}": float(v) for k, v in zip(STATE_NAMES, est.x8)}
        extra.update({f"true_{k}": float(v) for k, v in zip(STATE_NAMES, self.plant.x)})
        extra.update(st.info)
        self._record(self.est_tab, t, st, extra)

    # ------------------------------------------------------------------ one plant tick
    def tick(self, i: int) -> bool:
        """Fuel limit, airpath step (every ``n_ap`` ticks), logging (every ``n_log``), plant step (``i < n_steps``).

        Returns True when the airpath controller ran (its perf_counter span in :attr:`airpath_span`).
        """
        t = self.time(i)
        n_e, w_trg = self.at_tick(i)
        sup_u = self.sup_u
        ran = False
        self.airpath_span = None
        w_lim = None
        if i % self.n_ap == 0:
            if self.estimator is not None and i > 0:
                self._run_estimator(i, t)
            w_lim = self.fuel_limit(n_e, self.y)
            self.w_cmd = w_cmd = min(max(sup_u[2], 0.0), w_lim, 250.0)
            if i > 0:
                a0 = time.perf_counter()
                meas = self.measurement()
                if self.preview:
                    tp = t + self.dt_airpath * np.arange(self._N_ap + 1)
                    ne_ref, w_ref = np.interp(tp, self._ct, self._cn), np.minimum(np.interp(tp, self._ct, self._cw), w_cmd)
                else:
                    ne_ref, w_ref = n_e, w_cmd
                ref = {"p_im_ref": sup_u[0], "chi_ref": sup_u[1], "n_e": ne_ref, "w_inj": max(w_ref, 1.0)
                       if np.ndim(w_ref) == 0 else np.maximum(w_ref, 1.0)}
                meas = self._validate("airpath", meas, t, n_e, w_cmd)
                if self._layer_mode["airpath"] == "maps":
                    st = self._map_step("airpath", ref)
                else:
                    if self._layer_mode.pop("airpath_left_maps", False):
                        try:
                            self.airpath.reset(meas, ref, u0=self.u_ap)
                        except TypeError:
                            self.airpath.reset(meas, ref)
                    st = self.airpath.step(meas, ref)
                self.airpath_span = (a0, time.perf_counter())
                ran = True
                cand = np.asarray(st.u, dtype=float).reshape(-1)
                if cand.shape != (2,) or not np.all(np.isfinite(cand)):
                    self.events.append({"t": t, "layer": "airpath", "event": "nonfinite output; last command held"})
                    st.fallback = ((st.fallback + ";") if st.fallback else "") + "nonfinite:hold"
                else:
                    self.u_ap = cand
                u_ap = self.u_ap
                self.info_ff = np.asarray(st.info.get("u_ff", u_ap), dtype=float)
                self.info_fb = np.asarray(st.info.get("u_fb", np.zeros(2)), dtype=float)
                extra = {"u_egr": u_ap[0], "u_vgt": u_ap[1]}
                for k in ("ff_status", "fb_status", "ff_iterations", "fb_iterations", "target_status"):
                    if k in st.info:
                        extra[k] = st.info[k]
                self._record(self.ap_tab, t, st, extra)
        if i % self.n_log == 0:
            self._log(i, t, n_e, w_trg, w_lim)
        if i < self.n_steps:
            self.plant.step(max(self.w_cmd, 1.0), self.u_ap[0], self.u_ap[1], n_e)
            self._y = None
        return ran

    def _log(self, i: int, t: float, n_e: float, w_trg: float, w_lim: float | None = None) -> None:
        y, sup_u, u_ap = self.y, self.sup_u, self.u_ap
        self.t_log.append(t)
        inf = self.last_sup.info or {}
        vals = {"n_e": n_e, "w_inj_trg_mg": w_trg, "w_inj_ref_mg": sup_u[2], "w_inj_mg": self.w_cmd,
                "w_inj_limit_mg": self.fuel_limit(n_e, y) if w_lim is None else w_lim,
                "p_im_trg_kpa": inf.get("p_im_trg_kpa", inf.get("p_im_trg", np.nan)),
                "chi_trg": inf.get("chi_trg", np.nan), "p_im_ref_kpa": sup_u[0], "chi_ref": sup_u[1],
                "u_egr_cmd": u_ap[0], "u_vgt_cmd": u_ap[1], "u_egr_ff": self.info_ff[0], "u_vgt_ff": self.info_ff[1],
                "u_egr_fb": self.info_fb[0], "u_vgt_fb": self.info_fb[1]}
        for k in LOGGED_OUTPUTS:
            vals[k] = y[k]
        sig = self.sig
        for k, v in vals.items():
            sig[k].append(float(v))
        if self.emissions is not None:
            e = self._emissions_at(i)
            emis = self.emis
            for k, v in e.items():
                emis.setdefault(k, []).append(float(np.asarray(v)))
            if self.sensors is not None:
                m = self.sensors.step(e, self.log_dt) if len(self.t_log) > 1 else self.sensors.reset(e, t)
                for k, v in m.items():      # SensorDynamics names its readings <signal>_meas
                    fv = float(np.asarray(v))
                    k = k if k.endswith(MEAS_SUFFIX) else k + MEAS_SUFFIX
                    emis.setdefault(k, []).append(fv)
                    self._last_sensor[k] = fv

    # ------------------------------------------------------------------ the result
    def config(self, wall: float) -> dict[str, Any]:
        """Return the run's configuration for the manifest (``wall`` = wall time of the ticks [s])."""
        from ..engine.model import STATE_NAMES

        n, dtp = self.n_steps, self.dt_plant
        sup, ap, plant = self.supervisor, self.airpath, self.plant
        return {"cycle": getattr(self.cycle, "name", "cycle"), "cycle_hash": _hash_cycle(self.cycle),
                "t_start": self.t0, "t_end": self.t0 + n * dtp, "dt_plant": dtp, "dt_airpath": self.dt_airpath,
                "dt_supervisor": self.dt_supervisor, "log_dt": self.log_dt, "smoke_limiter": self.smoke_limiter,
                "lambda_min": self.lambda_min, "preview": self.preview, "wall_s": wall,
                "realtime_factor": (n * dtp) / wall if wall > 0 else float("nan"),
                "airpath": ap.config() if hasattr(ap, "config") and callable(ap.config) else type(ap).__name__,
                "estimator": None if self.estimator is None else self.estimator.config(),
                "supervisor": _controller_config(sup),
                "emissions": None if self.emissions is None else repr(self.emissions),
                "plant": {"dt": plant.dt, "delay_s": list(plant.delay_s), "state_names": list(STATE_NAMES)}}

    def result(self, wall: float, config: Mapping[str, Any] | None = None,
               layers: Mapping[str, Mapping[str, Any]] | None = None) -> SimulationResult:
        """Return the :class:`SimulationResult` of the ticks run so far (extra ``layers`` tables as given)."""
        signals = {k: np.asarray(v) for k, v in self.sig.items()}
        signals.update({k: np.asarray(v) for k, v in self.emis.items()})
        cfg = self.config(wall)
        cfg.update(dict(config or {}))
        tabs = {"airpath": self._fill(self.ap_tab), "supervisor": self._fill(self.sup_tab)}
        if self.estimator is not None:
            tabs["estimator"] = self._fill(self.est_tab)
        for k, v in (layers or {}).items():
            tabs[k] = {c: np.asarray(a) for c, a in v.items()}
        return SimulationResult(t=np.asarray(self.t_log), signals=signals, layers=tabs, events=self.events,
                                config=cfg)


def _controller_config(c: Any) -> Any:
    cfg = getattr(c, "config", None)
    if callable(cfg):
        return cfg()
    if cfg is not None and hasattr(cfg, "to_dict"):      # EconomicMPC.config is an EMPCConfig
        return {"controller": type(c).__name__, **cfg.to_dict()}
    return type(c).__name__


def run_closed_loop(cycle, airpath=None, *, supervisor=None, plant=None, emissions: Callable | str | None = "em1",
                    sensors=None, envelope: Any = "default", smoke_limiter: bool = False,
                    lambda_min: float = 1.25, dt_plant: float = 0.005, dt_airpath: float = 0.02,
                    dt_supervisor: float = 0.1, log_dt: float = 0.02, t_start: float | None = None,
                    duration: float | None = None, preview: bool = False, progress: bool = True,
                    config: Mapping[str, Any] | None = None, validation: Any = "default",
                    measurement_faults: Callable | None = None, estimator: Any = None,
                    supervisor_emissions: str = "head") -> SimulationResult:
    r"""Run the hierarchical closed loop over ``cycle`` in simulated time (formulation in the module docstring).

    Parameters
    ----------
    cycle : DriveCycle
        Speed ``n_e(t)`` and fuel target ``w_inj_trg(t)``.
    airpath : Controller, optional
        ``step(measurement, {"p_im_ref", "chi_ref", "n_e", "w_inj"}) -> ControlStep`` with ``u = [u_egr, u_vgt]``
        (e.g. :class:`lmpc.control.airpath.AirpathMPC`, the default); ``reset(measurement, references, u0=...)``.
    supervisor : Controller, optional
        ``u = [p_im_ref_kpa, chi_ref, w_inj_mg]``; default :class:`lmpc.control.baseline.MapSupervisor`; e.g.
        :class:`lmpc.control.empc.EconomicMPC` (its measurement keys are provided, see the module docstring).
    plant : EnginePlant, optional
        Default ``EnginePlant(dt=dt_plant)``; it is reset to the steady state of the cycle's first point
        with the map actuators.
    emissions : callable or None
        Emission head on the plant outputs (``dict -> dict`` with ``nox_ppm``, ``soot_pct``, ...); the
        default ``"em1"`` is :class:`lmpc.engine.emissions.EM1`; ``None`` logs no emissions.
    sensors : SensorDynamics, optional
        Sensor dynamics applied to the emission outputs (``<name>_meas`` columns).
    envelope : EngineEnvelope, ``"default"`` or None
        Source of the full-load fuel limit (None: the model's 250 mg saturation only).
    smoke_limiter : bool
        Also limit the fuel by :math:`\lambda_O \ge` ``lambda_min`` (off by default).
    dt_plant, dt_airpath, dt_supervisor, log_dt : float
        Rates [s]; each a whole multiple of ``dt_plant``.
    t_start, duration : float, optional
        Simulate the excerpt ``[t_start, t_start + duration]`` of the cycle (default: all of it).
    preview : bool
        Pass previews of ``n_e`` / ``w_inj_trg`` over the airpath horizon (``airpath.N`` samples) instead of
        holding the current values.
    progress : bool
        Show a tqdm progress bar.
    config : mapping, optional
        Extra configuration stored in the result's manifest.
    validation : "default", None, a mapping ``{layer: MeasurementValidator}`` or a ValidationPolicy
        Measurement validation of the supervisor's and the airpath's inputs (:mod:`lmpc.sim.validation`);
        ``None`` turns it off.
    measurement_faults : callable, optional
        ``(layer, t, measurement) -> measurement``, applied before the validation (fault-injection studies:
        ``lmpc bench faults``).
    estimator : lmpc.estimation.EstimatorBlock, optional
        State estimation from production sensors: every airpath tick (before the airpath step) the block
        reads its sensors on the plant and updates its estimate; the airpath controller and the supervisor
        then get the plant outputs at the estimated state (``x`` = the estimate; emissions = the head on
        these outputs) instead of the plant's.  Its timing, status and the true/estimated states form the
        ``estimator`` layer table; its sensor-fault decisions (rejected samples, dropped channels) are
        ``events`` of layer ``estimator``.
    supervisor_emissions : {"head", "sensors"}
        What the supervisor reads as ``nox_ppm``/``soot_pct`` (:func:`supervisor_measurement`): the emission
        head's values (default; the paper's EMPC measurement) or the ``sensors``' readings of the last
        logging instant (needs ``sensors``).

    Returns
    -------
    SimulationResult
        Signals named and united by :mod:`lmpc.signals` (``docs/signals.md``).
    """
    core = LoopCore(cycle, airpath, supervisor=supervisor, plant=plant, emissions=emissions, sensors=sensors,
                    envelope=envelope, smoke_limiter=smoke_limiter, lambda_min=lambda_min, dt_plant=dt_plant,
                    dt_airpath=dt_airpath, dt_supervisor=dt_supervisor, log_dt=log_dt, t_start=t_start,
                    duration=duration, preview=preview, validation=validation,
                    measurement_faults=measurement_faults, estimator=estimator,
                    supervisor_emissions=supervisor_emissions)
    n_steps = core.n_steps
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=n_steps, desc=f"closed loop {getattr(cycle, 'name', '')}", unit="step", leave=False,
                   mininterval=0.5)
    wall0 = time.perf_counter()
    for i in range(n_steps + 1):
        if core.is_supervisor_tick(i):
            core.run_supervisor(i)
        core.tick(i)
        if bar is not None and i % 200 == 0 and i < n_steps:
            bar.update(min(200, n_steps - bar.n))
    if bar is not None:
        bar.close()
    return core.result(time.perf_counter() - wall0, config)
