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
from .result import SimulationResult

__all__ = ["run_closed_loop", "LOGGED_OUTPUTS"]

#: plant outputs logged by default
LOGGED_OUTPUTS = ("p_im_kpa", "chi_egr", "p_em", "W_c", "W_egr", "W_eo", "W_f", "lambda_O", "M_e", "n_t",
                  "u_egr_act", "u_vgt_act", "T_em", "X_Oim", "omega_t")


def _hash_cycle(cycle) -> str:
    import hashlib

    h = hashlib.sha256()
    for a in (cycle.time, cycle.n_e, cycle.w_inj_trg):
        h.update(np.ascontiguousarray(a, dtype=float).tobytes())
    return h.hexdigest()[:16]


def _ratio(a: float, b: float, what: str) -> int:
    r = a / b
    n = int(round(r))
    if n < 1 or abs(r - n) > 1e-9:
        raise ConfigurationError(f"{what}: {a} s must be a whole multiple of {b} s")
    return n


def run_closed_loop(cycle, airpath, *, supervisor=None, plant=None, emissions: Callable | None = "em1",
                    sensors=None, envelope: Any = "default", smoke_limiter: bool = False,
                    lambda_min: float = 1.25, dt_plant: float = 0.005, dt_airpath: float = 0.02,
                    dt_supervisor: float = 0.1, log_dt: float = 0.02, t_start: float | None = None,
                    duration: float | None = None, preview: bool = False, progress: bool = True,
                    config: Mapping[str, Any] | None = None) -> SimulationResult:
    """Run the hierarchical closed loop over ``cycle`` (formulation in the module docstring).

    Parameters
    ----------
    cycle : DriveCycle
        Speed ``n_e(t)`` and fuel target ``w_inj_trg(t)``.
    airpath : Controller
        ``step(measurement, {"p_im_ref", "chi_ref", "n_e", "w_inj"}) -> ControlStep`` with ``u = [u_egr, u_vgt]``
        (e.g. :class:`lmpc.control.airpath.AirpathMPC`); ``reset(measurement, references, u0=...)``.
    supervisor : Controller, optional
        ``u = [p_im_ref_kpa, chi_ref, w_inj_mg]``; default :class:`lmpc.control.baseline.MapSupervisor`.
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
        Also limit the fuel by :math:`\\lambda_O \\ge` ``lambda_min`` (off by default).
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

    Returns
    -------
    SimulationResult
    """
    from ..engine.envelope import full_load_fuel_limit, smoke_limit_fuel
    from ..engine.model import STATE_NAMES
    from ..engine.plant import EnginePlant

    if supervisor is None:
        from ..control.baseline import MapSupervisor

        supervisor = MapSupervisor()
    if emissions == "em1":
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
    n_ap = _ratio(dt_airpath, dt_plant, "dt_airpath")
    n_sup = _ratio(dt_supervisor, dt_plant, "dt_supervisor")
    n_log = _ratio(log_dt, dt_plant, "log_dt")
    t0 = float(cycle.time[0] if t_start is None else t_start)
    t_end = float(cycle.time[-1]) if duration is None else t0 + float(duration)
    if not (cycle.time[0] - 1e-9 <= t0 < t_end <= cycle.time[-1] + 1e-9):
        raise ConfigurationError(f"excerpt [{t0}, {t_end}] s is outside the cycle [{cycle.time[0]}, {cycle.time[-1]}] s")
    n_steps = int(math.floor((t_end - t0) / dt_plant + 1e-9))
    ct, cn, cw = cycle.time, cycle.n_e, cycle.w_inj_trg

    def at(t):
        return float(np.interp(t, ct, cn)), float(np.interp(t, ct, cw))

    def fuel_limit(n_e, y):
        lim = float(envelope.full_load_fuel(n_e)) if envelope is not None else float(full_load_fuel_limit(n_e))
        if smoke_limiter:
            lim = min(lim, float(smoke_limit_fuel(y["W_ei"], y["X_Oim"], n_e, lambda_min)))
        return lim

    # ---------------- initial point: steady state of the maps at the first sample
    n_e0, w0 = at(t0)
    sup_ref = {"n_e": n_e0, "w_inj_trg": w0}
    from ..engine.calibration import default_maps

    maps = getattr(supervisor, "maps", None) or default_maps()
    ue0, uv0 = (float(v) for v in maps.actuators(n_e0, max(w0, 1.0)))
    plant.reset(u0=(max(w0, 1.0), ue0, uv0, n_e0), steady=True)
    y = plant.outputs()

    def measurement():
        m = dict(y)
        m["x"] = plant.x
        return m

    meas = measurement()
    if hasattr(supervisor, "reset"):
        supervisor.reset(meas, sup_ref)
    s = supervisor.step(meas, sup_ref)
    sup_u = np.asarray(s.u, dtype=float)
    ap_ref = {"p_im_ref": sup_u[0], "chi_ref": sup_u[1], "n_e": n_e0, "w_inj": sup_u[2]}
    try:
        airpath.reset(meas, ap_ref, u0=(ue0, uv0))
    except TypeError:
        airpath.reset(meas, ap_ref)
    u_ap = np.array([ue0, uv0])
    w_cmd = min(max(sup_u[2], 0.0), fuel_limit(n_e0, y))
    last_sup = s

    # ---------------- logs
    sig: dict[str, list] = {k: [] for k in ("n_e", "w_inj_trg", "w_inj_sup", "w_inj_cmd", "w_inj_limit",
                                            "p_im_trg_kpa", "chi_trg", "p_im_ref_kpa", "chi_ref",
                                            "u_egr_cmd", "u_vgt_cmd", "u_egr_ff", "u_vgt_ff", "u_egr_fb",
                                            "u_vgt_fb")}
    for k in LOGGED_OUTPUTS:
        sig[k] = []
    emis: dict[str, list] = {}
    t_log: list[float] = []
    ap_tab: dict[str, list] = {"t": [], "status": [], "iterations": [], "fallback": []}
    sup_tab: dict[str, list] = {"t": [], "status": [], "iterations": [], "fallback": []}
    events: list[dict[str, Any]] = []
    if sensors is not None and emissions is not None:
        sensors.reset(emissions(y), t0)

    def record(tab, t, st, extra=None):
        tab["t"].append(t)
        tab["status"].append(str(st.status))
        tab["iterations"].append(int(st.iterations))
        tab["fallback"].append(st.fallback or "")
        for k, v in st.timings.items():
            tab.setdefault(f"{k}_ms", []).append(1e3 * float(v))
        for k, v in (extra or {}).items():
            tab.setdefault(k, []).append(v)

    def fill(tab):
        n = len(tab["t"])
        return {k: np.asarray(v + [np.nan] * (n - len(v)) if len(v) < n else v) for k, v in tab.items()}

    record(sup_tab, t0, s, {"p_im_ref_kpa": sup_u[0], "chi_ref": sup_u[1], "w_inj": sup_u[2]})
    info_ff, info_fb = np.array([ue0, uv0]), np.zeros(2)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=n_steps, desc=f"closed loop {getattr(cycle, 'name', '')}", unit="step", leave=False,
                   mininterval=0.5)
    wall0 = time.perf_counter()
    N_prev = int(getattr(airpath, "N", 1))
    for i in range(n_steps + 1):
        t = t0 + i * dt_plant
        n_e, w_trg = at(t)
        if i % n_sup == 0 and i > 0:
            meas = measurement()
            ref = {"n_e": n_e, "w_inj_trg": w_trg}
            if preview:
                tp = t + dt_supervisor * np.arange(10)
                ref = {"n_e": np.interp(tp, ct, cn), "w_inj_trg": np.interp(tp, ct, cw)}
            s = supervisor.step(meas, ref)
            cand = np.asarray(s.u, dtype=float).reshape(-1)
            if cand.shape != (3,) or not np.all(np.isfinite(cand)):
                events.append({"t": t, "layer": "supervisor", "event": "nonfinite output; previous set-points held"})
                s.fallback = "nonfinite:hold"
            else:
                sup_u = cand
            last_sup = s
            record(sup_tab, t, s, {"p_im_ref_kpa": sup_u[0], "chi_ref": sup_u[1], "w_inj": sup_u[2]})
        if i % n_ap == 0:
            w_lim = fuel_limit(n_e, y)
            w_cmd = min(max(sup_u[2], 0.0), w_lim, 250.0)
            if i > 0:
                meas = measurement()
                if preview:
                    tp = t + dt_airpath * np.arange(N_prev + 1)
                    ne_ref, w_ref = np.interp(tp, ct, cn), np.minimum(np.interp(tp, ct, cw), w_cmd)
                else:
                    ne_ref, w_ref = n_e, w_cmd
                ref = {"p_im_ref": sup_u[0], "chi_ref": sup_u[1], "n_e": ne_ref, "w_inj": max(w_ref, 1.0)
                       if np.ndim(w_ref) == 0 else np.maximum(w_ref, 1.0)}
                st = airpath.step(meas, ref)
                cand = np.asarray(st.u, dtype=float).reshape(-1)
                if cand.shape != (2,) or not np.all(np.isfinite(cand)):
                    events.append({"t": t, "layer": "airpath", "event": "nonfinite output; last command held"})
                    st.fallback = ((st.fallback + ";") if st.fallback else "") + "nonfinite:hold"
                else:
                    u_ap = cand
                info_ff = np.asarray(st.info.get("u_ff", u_ap), dtype=float)
                info_fb = np.asarray(st.info.get("u_fb", np.zeros(2)), dtype=float)
                extra = {"u_egr": u_ap[0], "u_vgt": u_ap[1]}
                for k in ("ff_status", "fb_status", "ff_iterations", "fb_iterations", "target_status"):
                    if k in st.info:
                        extra[k] = st.info[k]
                record(ap_tab, t, st, extra)
        if i % n_log == 0:
            t_log.append(t)
            inf = last_sup.info or {}
            vals = {"n_e": n_e, "w_inj_trg": w_trg, "w_inj_sup": sup_u[2], "w_inj_cmd": w_cmd,
                    "w_inj_limit": fuel_limit(n_e, y), "p_im_trg_kpa": inf.get("p_im_trg_kpa", np.nan),
                    "chi_trg": inf.get("chi_trg", np.nan), "p_im_ref_kpa": sup_u[0], "chi_ref": sup_u[1],
                    "u_egr_cmd": u_ap[0], "u_vgt_cmd": u_ap[1], "u_egr_ff": info_ff[0], "u_vgt_ff": info_ff[1],
                    "u_egr_fb": info_fb[0], "u_vgt_fb": info_fb[1]}
            for k in LOGGED_OUTPUTS:
                vals[k] = y[k]
            for k, v in vals.items():
                sig[k].append(float(v))
            if emissions is not None:
                e = emissions(y)
                for k, v in e.items():
                    emis.setdefault(k, []).append(float(np.asarray(v)))
                if sensors is not None:
                    m = sensors.step(e, log_dt) if len(t_log) > 1 else sensors.reset(e, t)
                    for k, v in m.items():
                        emis.setdefault(f"{k}_meas", []).append(float(np.asarray(v)))
        if i == n_steps:
            break
        plant.step(max(w_cmd, 1.0), u_ap[0], u_ap[1], n_e)
        y = plant.outputs()
        if bar is not None and i % 200 == 0:
            bar.update(min(200, n_steps - bar.n))
    if bar is not None:
        bar.close()
    wall = time.perf_counter() - wall0
    signals = {k: np.asarray(v) for k, v in sig.items()}
    signals.update({k: np.asarray(v) for k, v in emis.items()})
    cfg = {"cycle": getattr(cycle, "name", "cycle"), "cycle_hash": _hash_cycle(cycle), "t_start": t0,
           "t_end": t0 + n_steps * dt_plant, "dt_plant": dt_plant, "dt_airpath": dt_airpath,
           "dt_supervisor": dt_supervisor, "log_dt": log_dt, "smoke_limiter": smoke_limiter,
           "lambda_min": lambda_min, "preview": preview, "wall_s": wall,
           "realtime_factor": (n_steps * dt_plant) / wall if wall > 0 else float("nan"),
           "airpath": airpath.config() if hasattr(airpath, "config") else type(airpath).__name__,
           "supervisor": supervisor.config() if hasattr(supervisor, "config") else type(supervisor).__name__,
           "emissions": None if emissions is None else repr(emissions),
           "plant": {"dt": plant.dt, "delay_s": list(plant.delay_s), "state_names": list(STATE_NAMES)}}
    cfg.update(dict(config or {}))
    return SimulationResult(t=np.asarray(t_log), signals=signals,
                            layers={"airpath": fill(ap_tab), "supervisor": fill(sup_tab)}, events=events, config=cfg)
