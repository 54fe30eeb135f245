r"""Real time on 2 cores: the closed loop paced to the wall clock, the supervisor (EMPC) in its own process.

Layout
------
============  =====================================================  ==================  ====================
process       tasks                                                   core (``cores=``)   period (wall)
============  =====================================================  ==================  ====================
main          plant simulator (5 ms) + airpath MPC (20 ms), logging  ``cores[0]``        ``dt / speedup``
supervisor    the supervisor, e.g. the EMPC (0.1 s)                   ``cores[1]``        ``0.1 s / speedup``
============  =====================================================  ==================  ====================

Both processes are pinned with :func:`os.sched_setaffinity`; the supervisor process is forked from the main
one after the set-up (it inherits the supervisor object with its solver workspace, its first plan and the
compiled functions; nothing is pickled but the messages).  The two talk through one duplex
:func:`multiprocessing.Pipe` (small pickled messages; one-way latency measured in every run, ``comm``).

The schedule
------------
Plant tick ``i`` is *released* at ``T_0 + i\,dt_{plant}/s`` (``s`` the speed-up).  The main process sleeps
until the release (the last ``spin_s`` busy-waiting), then

1. applies every supervisor result that has arrived since the last tick (**a late result is applied when it
   arrives**, as on an ECU; until then the airpath keeps the last set-points);
2. at a supervisor release (every ``dt_supervisor``) sends the measurement and references (one message);
3. runs the tick of :class:`lmpc.sim.loop.LoopCore` -- the same code as the simulated-time loop: fuel limit,
   airpath step (every ``dt_airpath``), logging, plant step.

A tick that ends after the next release makes the next ones start late (they are not skipped: the plant
must be integrated); the lateness shows as jitter and, when it exceeds the budget, as airpath misses.  The
supervisor process waits on the pipe; when it finds several requests (it overran), it solves the newest and
counts the older ones as *skipped* releases (misses).

Deadlines, latency, jitter
--------------------------
Every task's deadline is its period (wall): airpath ``dt_airpath / s``, supervisor ``dt_supervisor / s``,
plant simulator ``dt_plant / s``.  Per job: **latency** = result available - release (airpath: end of its
step in the main process; supervisor: the result sent by its process), **jitter** = start - release (the
release-time deviation; the supervisor's includes the pipe), a **deadline miss** = latency > deadline (plus,
for the supervisor, skipped releases and results still missing after their deadline at the end).  All
stamps are ``time.perf_counter`` = ``CLOCK_MONOTONIC``, common to both processes on Linux.  The plant row
describes the simulator (it stands in for the engine, whose time does not wait); its misses are reported
but the verdict ``no_miss`` concerns the controller tasks (airpath and supervisor).

Solver budgets and the anytime fallback
---------------------------------------
Each controller solve gets the time limit ``budget_fraction x deadline`` (default 0.5; the rest of the
period is left for linearization, QP updates, messages and jitter), split evenly over the QPs of one step
(the airpath MPC solves two: feed-forward and feedback).  :func:`build_controllers` passes it to the
backends at construction -- OSQP ``time_limit``, IPOPT ``max_wall_time`` (EMPC and airpath ``ipopt``
variants); :func:`run_realtime` also sets it on QP backends it finds in the controllers that are not set
up yet (never loosening an existing limit) and records every limit in the report.  A solve that runs out
of time returns status ``time_limit`` and the controller applies its fallback -- ``shift``: the shifted
previous plan, the anytime answer.

CPU use
-------
``cpu_use`` = CPU time of the process / wall time of the paced run (``time.process_time``; the main
process's includes the busy-wait of the pacing), ``busy`` = time spent in the tasks / wall time.
"""

from __future__ import annotations

import gc
import math
import multiprocessing as mp
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from ..errors import ConfigurationError, SolverError
from ..result import SimulationResult, finite_percentile
from .loop import LoopCore

__all__ = ["run_realtime", "realtime_budgets", "RealtimeBudgets", "build_controllers", "apply_time_limits",
           "make_emission_head",
           "find_time_limits", "max_speedup_no_miss", "pipe_latency", "DEFAULT_BUDGET_FRACTION", "TASKS"]

#: share of a task's deadline given to its solver(s) as a time limit
DEFAULT_BUDGET_FRACTION = 0.5
#: the tasks of the report, in order
TASKS = ("plant", "airpath", "supervisor")
_now = time.perf_counter


# ============================================================================================ budgets
@dataclass(frozen=True)
class RealtimeBudgets:
    """Deadlines and solver time limits of one speed-up [s, wall] (see the module docstring)."""

    speedup: float
    budget_fraction: float
    plant_period_s: float
    airpath_deadline_s: float
    supervisor_deadline_s: float
    airpath_qps: int
    airpath_time_limit_s: float          # per QP / NLP of one airpath step
    supervisor_time_limit_s: float       # per solve of one supervisor step

    def to_dict(self) -> dict[str, Any]:
        """Return the budgets as a plain dict (for the report)."""
        return asdict(self)


def realtime_budgets(speedup: float = 1.0, budget_fraction: float = DEFAULT_BUDGET_FRACTION, *,
                     dt_plant: float = 0.005, dt_airpath: float = 0.02, dt_supervisor: float = 0.1,
                     airpath_qps: int = 2) -> RealtimeBudgets:
    """Deadlines (= sample times / ``speedup``) and the solver time limits derived from them.

    Parameters
    ----------
    speedup : float
        Simulated seconds per wall second (> 0).
    budget_fraction : float
        Share of the deadline given to the solver(s), in (0, 1].
    dt_plant, dt_airpath, dt_supervisor : float
        Sample times [s].
    airpath_qps : int
        Solves per airpath step (the airpath MPC: 2); the airpath budget is split evenly.

    Returns
    -------
    RealtimeBudgets
    """
    s = float(speedup)
    if not (math.isfinite(s) and s > 0):
        raise ConfigurationError(f"speedup must be a finite number > 0, got {speedup!r}")
    f = float(budget_fraction)
    if not (0.0 < f <= 1.0):
        raise ConfigurationError(f"budget_fraction must be in (0, 1], got {budget_fraction!r}")
    if not (isinstance(airpath_qps, int) and airpath_qps >= 1):
        raise ConfigurationError(f"airpath_qps must be an integer >= 1, got {airpath_qps!r}")
    ap, sup = dt_airpath / s, dt_supervisor / s
    return RealtimeBudgets(speedup=s, budget_fraction=f, plant_period_s=dt_plant / s, airpath_deadline_s=ap,
                           supervisor_deadline_s=sup, airpath_qps=airpath_qps,
                           airpath_time_limit_s=f * ap / airpath_qps, supervisor_time_limit_s=f * sup)


def build_controllers(scenario: Any = "B", *, variant: str = "rti", solver: str = "osqp",
                      airpath_variant: str = "qp", airpath_solver: str = "osqp", speedup: float = 1.0,
                      budget_fraction: float | None = DEFAULT_BUDGET_FRACTION, model: Any = None, maps: Any = None,
                      airpath_options: Mapping[str, Any] | None = None, **empc_overrides: Any) -> tuple[Any, Any]:
    """Build the airpath MPC and the scenario's supervisor, with solver time limits from the real-time budget.

    Parameters
    ----------
    scenario : str, Path or Scenario
        ``"A"``..``"D"``, ``"baseline"`` or a TOML file (:func:`lmpc.sim.scenarios.load_scenario`).
    variant, solver : str
        EMPC variant (``lti``, ``rti``, ``sqp``, ``ipopt``) and QP backend.
    airpath_variant, airpath_solver : str
        :class:`~lmpc.control.airpath.AirpathMPC` variant (``qp``, ``ipopt``) and backend.
    speedup, budget_fraction : float
        See :func:`realtime_budgets`; ``budget_fraction=None`` sets no time limits.
    model, maps : optional
        The RNN (default the shipped one) and the calibration maps (default ones).
    airpath_options : mapping, optional
        More keyword arguments of :func:`lmpc.control.airpath.make_airpath` (``preset``, default
        :func:`~lmpc.control.airpath.default_airpath_preset`) and :class:`~lmpc.control.airpath.AirpathMPC`.
    **empc_overrides
        Fields of :class:`~lmpc.control.empc.EMPCConfig`.

    Returns
    -------
    (airpath, supervisor)
    """
    from ..control.airpath import make_airpath
    from ..engine.calibration import default_maps
    from ..sim.scenarios import Scenario, load_scenario
    from .compose import default_rnn, make_supervisor

    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    maps = maps if maps is not None else default_maps()
    aopts = dict(airpath_options or {})
    over = dict(empc_overrides)
    if budget_fraction is not None:
        b = realtime_budgets(speedup, budget_fraction)
        if airpath_variant == "ipopt":
            aopts["ipopt_options"] = {**dict(aopts.get("ipopt_options") or {}), "max_wall_time": b.airpath_time_limit_s}
        else:
            aopts["solver_options"] = {**dict(aopts.get("solver_options") or {}), "time_limit": b.airpath_time_limit_s}
        if not sc.is_baseline:
            if variant == "ipopt":
                base = dict(sc.empc.get("ipopt_options") or {})
                over["ipopt_options"] = {**base, **dict(over.get("ipopt_options") or {}),
                                         "max_wall_time": b.supervisor_time_limit_s}
            else:
                base = dict(sc.empc.get("solver_options") or {})
                n_qp = int(over.get("sqp_max_iter", sc.empc.get("sqp_max_iter", 10))) if variant == "sqp" else 1
                over["solver_options"] = {**base, **dict(over.get("solver_options") or {}),
                                          "time_limit": b.supervisor_time_limit_s / n_qp}
    airpath = make_airpath(variant=airpath_variant, solver=airpath_solver, **aopts)
    if sc.is_baseline:
        supervisor = make_supervisor(sc, None, maps)
    else:
        supervisor = make_supervisor(sc, model if model is not None else default_rnn(), maps, variant=variant,
                                     solver=solver, **over)
    return airpath, supervisor


def make_emission_head(name: str = "fnn") -> Any:
    """Return the loop's emission head by name.

    ``"fnn"``: the shipped FNN, the paper's plant, via :class:`lmpc.sim.compose.EmissionHead` (EM-1 when it
    is not available); ``"em1"``: EM-1.
    """
    if name == "em1":
        return "em1"
    if name != "fnn":
        raise ConfigurationError(f"emission head must be 'fnn' or 'em1', got {name!r}")
    try:
        from .compose import EmissionHead

        return EmissionHead("fnn")
    except (ImportError, AttributeError, ConfigurationError):
        return "em1"


# ============================================================================================ time limits
def _solver_objects(obj: Any, depth: int = 2) -> list[tuple[str, Any]]:
    """QP backends and NMPC objects reachable through the attributes of ``obj`` (``depth`` levels)."""
    from ..nmpc import NMPC
    from ..qp.backends.base import QPSolver

    out: list[tuple[str, Any]] = []
    seen: set[int] = set()

    def walk(o: Any, path: str, d: int) -> None:
        if id(o) in seen:
            return
        seen.add(id(o))
        if isinstance(o, QPSolver | NMPC):
            out.append((path, o))
            return
        if d == 0 or not hasattr(o, "__dict__") or isinstance(o, type):
            return
        for k, v in sorted(vars(o).items()):
            if v is None or isinstance(v, str | int | float | bool | np.ndarray | dict | list | tuple):
                continue
            walk(v, f"{path}.{k}" if path else k, d - 1)

    walk(obj, "", depth + 1)
    return out


def find_time_limits(controller: Any) -> dict[str, float | None]:
    """Return the time limits [s] of the solvers inside ``controller`` (QP ``time_limit``, IPOPT ``max_wall_time``)."""
    out: dict[str, float | None] = {}
    for path, s in _solver_objects(controller):
        if hasattr(s, "ipopt_options"):
            out[path] = s.ipopt_options.get("max_wall_time")
        else:
            out[path] = getattr(s, "time_limit", None)
    return out


def apply_time_limits(controller: Any, seconds: float) -> dict[str, str]:
    """Give the QP backends of ``controller`` that are not set up yet the time limit ``seconds`` per solve.

    An existing, tighter limit is kept; a backend already set up (its settings are fixed) and IPOPT (options
    fixed at construction: use :func:`build_controllers` or ``ipopt_options={"max_wall_time": ...}``) are
    left alone.  Returns what was done per solver (attribute path -> note).
    """
    notes: dict[str, str] = {}
    for path, s in _solver_objects(controller):
        if hasattr(s, "ipopt_options"):
            v = s.ipopt_options.get("max_wall_time")
            notes[path] = f"ipopt max_wall_time={v}" if v is not None else "ipopt: no max_wall_time (fixed at construction)"
            continue
        cur = getattr(s, "time_limit", None)
        if not getattr(s, "supports_time_limit", False):
            notes[path] = f"{s.name}: no time limit supported"
        elif s.is_setup:
            notes[path] = f"{s.name}: already set up, time_limit={cur}"
        elif cur is not None and cur <= seconds:
            notes[path] = f"{s.name}: kept time_limit={cur}"
        else:
            s.time_limit = float(seconds)
            notes[path] = f"{s.name}: time_limit={float(seconds):.6g}"
    return notes


# ============================================================================================ helpers
def _pin(cpu: int | None) -> bool:
    if cpu is None or not hasattr(os, "sched_setaffinity"):
        return False
    try:
        os.sched_setaffinity(0, {int(cpu)})
        return True
    except OSError:
        return False


def _set_priority(priority: int | None) -> str:
    """SCHED_FIFO at ``priority`` for this process (None: unchanged); returns what was set."""
    if priority is None:
        return "normal (SCHED_OTHER)"
    if not hasattr(os, "sched_setscheduler"):
        return "normal (no sched_setscheduler)"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
        return f"SCHED_FIFO {int(priority)}"
    except (OSError, PermissionError) as exc:
        return f"normal (SCHED_FIFO refused: {exc})"


def _save_scheduling() -> tuple[Any, Any]:
    """Return the process's CPU affinity and scheduling policy (``None`` where the platform has none)."""
    aff = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    sched = (os.sched_getscheduler(0), os.sched_getparam(0)) if hasattr(os, "sched_getscheduler") else None
    return aff, sched


def _restore_scheduling(saved: tuple[Any, Any], priority: int | None) -> None:
    """Undo :func:`_pin` and (when a ``priority`` was set) :func:`_set_priority`."""
    aff, sched = saved
    if aff is not None:
        os.sched_setaffinity(0, aff)
    if sched is not None and priority is not None:
        try:
            os.sched_setscheduler(0, sched[0], sched[1])
        except OSError:  # pragma: no cover
            pass


def _wait_until(t: float, spin_s: float) -> None:
    d = t - _now()
    if d > spin_s:
        time.sleep(d - spin_s)
    while _now() < t:
        pass


def _dist(a: Any) -> dict[str, float]:
    return {"p50": finite_percentile(a, 50), "p99": finite_percentile(a, 99), "max": finite_percentile(a, 100)}


def _slim(s: Any) -> Any:
    """Return a ControlStep without its plan (what the main process needs), for the pipe."""
    from ..control.base import ControlStep

    info = {k: v for k, v in (s.info or {}).items() if isinstance(v, str | int | float | bool | np.floating)}
    return ControlStep(u=np.asarray(s.u, dtype=float), status=str(s.status), fallback=s.fallback,
                       iterations=int(s.iterations), timings=dict(s.timings), info=info)


def _supervisor_worker(conn: Any, supervisor: Any, cpu: int | None, priority: int | None = None) -> None:
    """Serve as the supervisor process: wait for a request, solve the newest one, send the result."""
    pinned = _pin(cpu)
    prio = _set_priority(priority)
    gc.collect()
    gc.freeze()
    c0, w0 = time.process_time(), _now()
    busy = 0.0
    conn.send(("ready", os.getpid(), pinned, sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
               else None))
    stop = False
    while not stop:
        msg = conn.recv()
        if msg is None:
            break
        skipped: list[int] = []
        while conn.poll():
            nxt = conn.recv()
            if nxt is None:
                stop = True
                break
            skipped.append(msg[0])
            msg = nxt
        k, _t_rel, t_sent, meas, ref = msg
        t_recv = _now()
        try:
            s = _slim(supervisor.step(meas, ref))
            err = None
        except Exception as exc:  # noqa: BLE001 - reported to the main process, which raises
            s, err = None, f"{type(exc).__name__}: {exc}"
        t_done = _now()
        busy += t_done - t_recv
        conn.send(("step", k, t_sent, t_recv, t_done, s, skipped, err))
    conn.send(("stats", {"cpu_s": time.process_time() - c0, "wall_s": _now() - w0, "busy_s": busy,
                         "pid": os.getpid(), "pinned": pinned, "priority": prio}))
    conn.close()


def pipe_latency(n: int = 2000, cores: Sequence[int] | None = (0, 1), payload: int = 40,
                 start_method: str = "fork", priority: int | None = None) -> dict[str, Any]:
    """One-way latency [ms] of a :func:`multiprocessing.Pipe` message between two pinned processes.

    A ping-pong of ``n`` messages carrying a dict of ``payload`` floats (the size of a loop measurement);
    one-way = round trip / 2.  ``priority``: SCHED_FIFO for both ends, as in :func:`run_realtime`.
    Returns p50/p99/max.
    """
    ctx: Any = mp.get_context(start_method)       # typeshed types get_context(str) as BaseContext (no .Process)
    a, b = ctx.Pipe(duplex=True)
    p = ctx.Process(target=_echo, args=(b, None if cores is None else cores[1], priority), daemon=True)
    p.start()
    saved = _save_scheduling()
    _pin(None if cores is None else cores[0])
    prio = _set_priority(priority)
    try:
        a.recv()
        msg = {f"k{j}": float(j) for j in range(payload)}
        rtt = np.empty(n)
        for j in range(n):
            t0 = _now()
            a.send(msg)
            a.recv()
            rtt[j] = _now() - t0
        a.send(None)
        p.join(5.0)
    finally:
        _restore_scheduling(saved, priority)
    one = 0.5e3 * rtt[min(50, n // 10):]
    return {"oneway_ms_p50": finite_percentile(one, 50), "oneway_ms_p99": finite_percentile(one, 99),
            "oneway_ms_max": finite_percentile(one, 100),
            "messages": int(n), "payload_floats": int(payload), "transport": "multiprocessing.Pipe (pickle)",
            "priority": prio}


def _echo(conn: Any, cpu: int | None, priority: int | None = None) -> None:
    _pin(cpu)
    _set_priority(priority)
    conn.send("ready")
    while True:
        m = conn.recv()
        if m is None:
            break
        conn.send(m)


def _check_cores(cores: Sequence[int] | None) -> tuple[int | None, int | None, str]:
    if cores is None or not hasattr(os, "sched_getaffinity"):
        return None, None, "not pinned"
    cs = [int(c) for c in cores]
    if len(cs) != 2:
        raise ConfigurationError(f"cores must be two CPU numbers (main, supervisor), got {cores!r}")
    allowed = os.sched_getaffinity(0)
    bad = [c for c in cs if c not in allowed]
    if bad:
        raise ConfigurationError(f"cores {bad} are not available to this process (allowed CPUs: {sorted(allowed)})")
    return cs[0], cs[1], "pinned" if cs[0] != cs[1] else "pinned to one shared core"


# ============================================================================================ the run
def run_realtime(cycle: Any, airpath: Any, supervisor: Any, *, speedup: float = 1.0, duration: float | None = None,
                 t_start: float | None = None, cores: Sequence[int] | None = (0, 1),
                 budget_fraction: float = DEFAULT_BUDGET_FRACTION, progress: bool = True, warmup: int = 2,
                 spin_s: float = 3e-4, lead_s: float = 0.2, start_method: str = "fork",
                 priority: int | None = None, config: Mapping[str, Any] | None = None, estimator: Any = None,
                 **loop_options: Any) -> SimulationResult:
    """Run the closed loop paced to the wall clock, the supervisor in its own process (module docstring).

    Parameters
    ----------
    cycle : DriveCycle
    airpath : Controller
        The airpath controller (main process), e.g. :class:`~lmpc.control.airpath.AirpathMPC`.
    supervisor : Controller
        The supervisor (its own process), e.g. :class:`~lmpc.control.empc.EconomicMPC`.  It is handed to the
        forked process as it is after the loop's first step (nothing is pickled).
    speedup : float
        Simulated seconds per wall second (1 = real time).
    duration, t_start : float, optional
        The excerpt of the cycle (default: all of it).
    cores : (int, int) or None
        CPUs of the main process (plant + airpath) and of the supervisor process; None: no pinning.
    budget_fraction : float
        Solver time limit = this share of the deadline (see the module docstring); applied to QP backends not
        yet set up, recorded for all.
    progress : bool
        A tqdm progress bar (wall time).
    warmup : int
        Airpath steps at the initial point before the clock starts (solver set-up), then reset.
    spin_s : float
        Busy-wait this long before each release (sleep before).
    lead_s : float
        Wall time between the start of the supervisor process and the first release.
    start_method : {"fork"}
        Multiprocessing start method (``fork``: the supervisor object is inherited, not pickled).
    priority : int, optional
        Run both processes under ``SCHED_FIFO`` at this priority (1-99; needs the privilege, else it is
        recorded as refused), as an ECU's tasks would be; the main process's scheduling is restored at
        the end.  Default None: normal time sharing (on a shared machine other processes then preempt the
        loop -- the jitter shows it).  The kernel's RT throttling (95 % by default) bounds the busy-wait.
    config : mapping, optional
        Extra configuration stored in the result's manifest.
    estimator : lmpc.estimation.EstimatorBlock, optional
        State estimation in the main process at every airpath tick, before the airpath step (as in
        :func:`lmpc.sim.loop.run_closed_loop`): both controllers read the estimate, the result gets the
        ``estimator`` layer table.
    **loop_options
        :class:`~lmpc.sim.loop.LoopCore` options (``emissions``, ``sensors``, ``preview``, ``dt_*``, ...).

    Returns
    -------
    SimulationResult
        As :func:`lmpc.sim.loop.run_closed_loop`, plus the timing columns ``release_s``, ``latency_ms``,
        ``jitter_ms``, ``deadline_miss`` in ``layers["airpath"]`` and ``layers["supervisor"]`` (with
        ``applied_t``, the simulated time at which each result was applied), the per-tick
        ``layers["plant"]``, and ``config["realtime"]``: per-task deadline misses, latency and jitter
        (p50/p99/max), CPU use per process, the pipe latency, budgets and time limits
        (:meth:`SimulationResult.timing_table`).

    Raises
    ------
    ConfigurationError
        Bad speed-up, budget fraction or cores.
    SolverError
        The supervisor raised in its process (e.g. ``fallback="raise"``).
    """
    if start_method != "fork":
        raise ConfigurationError("run_realtime needs the 'fork' start method (the supervisor is inherited)")
    if "fork" not in mp.get_all_start_methods():
        raise ConfigurationError("run_realtime needs os.fork (Linux/macOS)")
    dtp = float(loop_options.get("dt_plant", 0.005))
    dta = float(loop_options.get("dt_airpath", 0.02))
    dts = float(loop_options.get("dt_supervisor", 0.1))
    n_ap_qps = 2 if hasattr(airpath, "ocp_fb") else 1
    bud = realtime_budgets(speedup, budget_fraction, dt_plant=dtp, dt_airpath=dta, dt_supervisor=dts,
                           airpath_qps=n_ap_qps)
    main_cpu, sup_cpu, pin_note = _check_cores(cores)
    tl_notes = {"airpath": apply_time_limits(airpath, bud.airpath_time_limit_s),
                "supervisor": apply_time_limits(supervisor, bud.supervisor_time_limit_s)}
    saved = _save_scheduling()
    core = LoopCore(cycle, airpath, supervisor=supervisor, t_start=t_start, duration=duration, estimator=estimator,
                    **loop_options)
    core.warm_up_airpath(warmup)
    limits = {"airpath": find_time_limits(core.airpath), "supervisor": find_time_limits(core.supervisor)}
    n = core.n_steps
    for k in ("release_s", "done_s", "arrived_s", "latency_ms", "jitter_ms", "deadline_miss", "applied_t",
              "delay_ticks"):
        core.sup_tab[k] = [np.nan] * len(core.sup_tab["t"])     # the initial step at t0 is not timed
    period, d_ap, d_sup = bud.plant_period_s, bud.airpath_deadline_s, bud.supervisor_deadline_s

    gc_log: list[tuple[float, int, float]] = []          # (wall since start, generation, duration) > 0.5 ms
    gc_state = {"t": 0.0, "n": 0}

    def gc_watch(phase: str, info: Mapping[str, Any]) -> None:
        if phase == "start":
            gc_state["t"] = _now()
            return
        gc_state["n"] += 1
        d = _now() - gc_state["t"]
        if d > 5e-4:
            gc_log.append((gc_state["t"], int(info.get("generation", -1)), d))

    ctx = mp.get_context("fork")
    conn, child = ctx.Pipe(duplex=True)
    gc.collect()
    proc = ctx.Process(target=_supervisor_worker, args=(child, core.supervisor, sup_cpu, priority), daemon=True,
                       name="lmpc-supervisor")
    proc.start()
    child.close()
    bar = None
    try:
        pinned_main = _pin(main_cpu)
        prio_main = _set_priority(priority)
        if not conn.poll(30.0):
            raise ConfigurationError("the supervisor process did not start within 30 s")
        ready = conn.recv()
        # per-tick stamps of the plant simulator
        rel = np.empty(n + 1)
        st_ = np.empty(n + 1)
        en = np.empty(n + 1)
        ap_rows: dict[str, list] = {"release_s": [], "latency_ms": [], "jitter_ms": [], "deadline_miss": []}
        sup_pending: dict[int, tuple[int, float]] = {}   # k -> (tick, release wall)
        sup_stats: dict[str, list] = {"latency": [], "jitter": [], "comm": [], "delivery": [], "compute": []}
        skipped: list[int] = []
        unapplied = 0
        k_next = 0
        stats_msg: dict[str, Any] = {}
        err: str | None = None

        def handle(msg: tuple, i: int, apply: bool) -> None:
            nonlocal unapplied, err, stats_msg
            if msg[0] == "stats":
                stats_msg = msg[1]
                return
            _, k, t_sent, t_recv, t_done, s, skip, e = msg
            skipped.extend(skip)
            for j in skip:
                sup_pending.pop(j, None)
            if e is not None:
                err = e
                return
            i_rel, t_rel = sup_pending.pop(k)
            lat, jit = t_done - t_rel, t_recv - t_rel
            t_arr = _now()
            sup_stats["latency"].append(lat)
            sup_stats["jitter"].append(jit)
            sup_stats["comm"].append(t_recv - t_sent)
            sup_stats["delivery"].append(t_arr - t_done)
            sup_stats["compute"].append(t_done - t_recv)
            if not apply:
                unapplied += 1
                return
            core.apply_supervisor(s, core.time(i_rel), {
                "release_s": t_rel - t0w, "done_s": t_done - t0w, "arrived_s": t_arr - t0w,
                "latency_ms": 1e3 * lat, "jitter_ms": 1e3 * jit,
                "deadline_miss": bool(lat > d_sup), "applied_t": core.time(i), "delay_ticks": i - i_rel})

        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=n, desc=f"real time x{bud.speedup:g} {getattr(cycle, 'name', '')}", unit="step",
                       leave=False, mininterval=0.5)
        gc.collect()
        gc.freeze()
        gc.callbacks.append(gc_watch)
        t0w = _now() + float(lead_s)
        c0 = time.process_time()
        for i in range(n + 1):
            r = t0w + i * period
            _wait_until(r, spin_s)
            s0 = _now()
            while conn.poll():
                handle(conn.recv(), i, True)
            if err is not None:
                raise SolverError(f"the supervisor failed in its process: {err}")
            if core.is_supervisor_tick(i):
                meas, ref = core.supervisor_inputs(i)
                sup_pending[k_next] = (i, r)
                conn.send((k_next, r, _now(), meas, ref))
                k_next += 1
            if core.tick(i):
                if core.airpath_span is None:                # tick() sets it whenever the airpath ran
                    raise RuntimeError("LoopCore.tick ran the airpath without recording its span")
                a0, a1 = core.airpath_span
                ap_rows["release_s"].append(r - t0w)
                ap_rows["latency_ms"].append(1e3 * (a1 - r))
                ap_rows["jitter_ms"].append(1e3 * (a0 - r))
                ap_rows["deadline_miss"].append(bool(a1 - r > d_ap))
            rel[i], st_[i], en[i] = r, s0, _now()
            if bar is not None and i % 200 == 0 and i < n:
                bar.update(min(200, n - bar.n))
        t_end = _now()
        wall = t_end - t0w
        cpu_main = time.process_time() - c0
        # stop the supervisor process; results still in flight are measured, not applied
        conn.send(None)
        deadline = _now() + 10.0
        while not stats_msg and _now() < deadline:
            if conn.poll(0.1):
                handle(conn.recv(), n, False)
        proc.join(5.0)
    finally:
        if gc_watch in gc.callbacks:
            gc.callbacks.remove(gc_watch)
        gc.unfreeze()
        if bar is not None:
            bar.close()
        if proc.is_alive():
            proc.terminate()
            proc.join(2.0)
        conn.close()
        _restore_scheduling(saved, priority)
    if err is not None:
        raise SolverError(f"the supervisor failed in its process: {err}")

    # ---------------------------------------------------------------- bookkeeping
    for k, v in ap_rows.items():
        core.ap_tab[k] = v
    unfinished = sorted(sup_pending)                       # no result at all
    unfinished_late = [k for k in unfinished if t_end - sup_pending[k][1] > d_sup]
    lat_p = en - rel
    jit_p = st_ - rel
    plant_tab = {"t": core.time(np.arange(n + 1)), "release_s": rel - t0w, "start_s": st_ - t0w,
                 "end_s": en - t0w, "jitter_ms": 1e3 * jit_p, "latency_ms": 1e3 * lat_p,
                 "total_ms": 1e3 * (en - st_), "deadline_miss": lat_p > period}

    def row(task: str, deadline: float, lat: np.ndarray, jit: np.ndarray, misses: int, releases: int,
            **extra: Any) -> dict[str, Any]:
        L, J = _dist(1e3 * np.asarray(lat)), _dist(1e3 * np.asarray(jit))
        out = {"task": task, "deadline_ms": 1e3 * deadline, "releases": int(releases), "completed": int(len(lat)),
               "deadline_misses": int(misses), "latency_ms_p50": L["p50"], "latency_ms_p99": L["p99"],
               "latency_ms_max": L["max"], "jitter_ms_p50": J["p50"], "jitter_ms_p99": J["p99"],
               "jitter_ms_max": J["max"]}
        out.update(extra)
        return out

    ap_lat = np.asarray(ap_rows["latency_ms"]) * 1e-3
    ap_jit = np.asarray(ap_rows["jitter_ms"]) * 1e-3
    ap_tab = core.ap_tab
    ap_tl = sum(1 for a, b in zip(ap_tab.get("ff_status", []), ap_tab.get("fb_status", []))
                if "time_limit" in (a, b))
    ap_fb = sum(1 for f in ap_tab["fallback"] if f)
    s_lat = np.asarray(sup_stats["latency"])
    sup_tab = core.sup_tab
    sup_status = sup_tab["status"][1:]                     # without the initial (untimed) step at t0
    sup_fallbacks = sum(1 for f in sup_tab["fallback"][1:] if f)
    late = int(np.sum(s_lat > d_sup))
    tasks = {
        "plant": row("plant", period, lat_p, jit_p, int(np.sum(lat_p > period)), n + 1,
                     compute_ms_p50=finite_percentile(1e3 * (en - st_), 50), compute_ms_p99=finite_percentile(1e3 * (en - st_), 99),
                     note="simulator tick (stands in for the engine); not part of no_miss"),
        "airpath": row("airpath", d_ap, ap_lat, ap_jit, int(np.sum(ap_lat > d_ap)), len(ap_lat),
                       compute_ms_p50=finite_percentile(ap_tab.get("total_ms", []), 50),
                       compute_ms_p99=finite_percentile(ap_tab.get("total_ms", []), 99),
                       time_limit_hits=int(ap_tl), fallbacks=int(ap_fb)),
        "supervisor": row("supervisor", d_sup, s_lat, np.asarray(sup_stats["jitter"]),
                          late + len(skipped) + len(unfinished_late), k_next,
                          compute_ms_p50=finite_percentile(1e3 * np.asarray(sup_stats["compute"]), 50),
                          compute_ms_p99=finite_percentile(1e3 * np.asarray(sup_stats["compute"]), 99),
                          late_results=late, skipped_releases=len(skipped), unfinished=len(unfinished),
                          unapplied_at_end=int(unapplied),
                          time_limit_hits=int(sum(1 for s in sup_status if s == "time_limit")),
                          fallbacks=int(sup_fallbacks),
                          comm_ms_p50=finite_percentile(1e3 * np.asarray(sup_stats["comm"]), 50),
                          comm_ms_p99=finite_percentile(1e3 * np.asarray(sup_stats["comm"]), 99),
                          delivery_ms_p50=finite_percentile(1e3 * np.asarray(sup_stats["delivery"]), 50),
                          delivery_ms_p99=finite_percentile(1e3 * np.asarray(sup_stats["delivery"]), 99)),
    }
    busy_main = float(np.sum(en - st_))
    cpu = {"main": {"cpu_s": cpu_main, "wall_s": wall, "cpu_use": cpu_main / wall if wall > 0 else float("nan"),
                    "busy": busy_main / wall if wall > 0 else float("nan"), "core": main_cpu, "pinned": pinned_main,
                    "priority": prio_main}}
    if stats_msg:
        w = stats_msg["wall_s"]
        cpu["supervisor"] = {"cpu_s": stats_msg["cpu_s"], "wall_s": w,
                             "cpu_use": stats_msg["cpu_s"] / w if w > 0 else float("nan"),
                             "busy": stats_msg["busy_s"] / w if w > 0 else float("nan"), "core": sup_cpu,
                             "pinned": stats_msg["pinned"], "priority": stats_msg.get("priority")}
    tasks["plant"]["cpu_use"] = tasks["airpath"]["cpu_use"] = cpu["main"]["cpu_use"]
    tasks["supervisor"]["cpu_use"] = cpu.get("supervisor", {}).get("cpu_use", float("nan"))
    misses = tasks["airpath"]["deadline_misses"] + tasks["supervisor"]["deadline_misses"]
    report = {"speedup": bud.speedup, "budget_fraction": bud.budget_fraction, "budgets": bud.to_dict(),
              "time_limits": limits, "time_limit_notes": tl_notes, "cores": {"main": main_cpu, "supervisor": sup_cpu,
                                                                             "mode": pin_note, "worker": ready[1:]},
              "priority": priority, "tasks": tasks, "cpu": cpu, "no_miss": bool(misses == 0),
              "controller_misses": int(misses),
              "wall_s": wall, "sim_s": n * core.dt_plant, "spin_s": spin_s, "lead_s": lead_s, "warmup": warmup,
              "transport": "multiprocessing.Pipe (fork; pickled messages)",
              "gc": {"mode": "frozen after set-up", "collections_main": gc_state["n"],
                     "max_ms": max((1e3 * d for _, _, d in gc_log), default=0.0),
                     "over_0p5ms": [{"wall_s": t - t0w, "generation": g, "ms": 1e3 * d} for t, g, d in gc_log[:50]]},
              "load_avg": list(os.getloadavg()) if hasattr(os, "getloadavg") else None}
    cfg = {"realtime": report, "mode": "realtime"}
    cfg.update(dict(config or {}))
    return core.result(wall, cfg, layers={"plant": plant_tab})


# ============================================================================================ the search
def max_speedup_no_miss(make_controllers: Callable[[float], tuple[Any, Any]], cycle: Any, *,
                        t_start: float | None = None, duration: float | None = 20.0, start: float = 1.0,
                        factor: float = 2.0, max_speedup: float = 64.0, refine: int = 2, min_speedup: float = 0.25,
                        tasks: Sequence[str] = ("airpath", "supervisor"), **run_options: Any) -> dict[str, Any]:
    """Find the largest speed-up at which the ``tasks`` (default: both controller tasks) miss no deadline.

    Geometric ascent from ``start`` by ``factor`` until a run misses a deadline (descent when ``start``
    already misses), then ``refine`` bisections (geometric means) between the last passing and the first
    failing speed-up.  ``make_controllers(speedup) -> (airpath, supervisor)`` builds fresh controllers for
    each run (their time limits depend on the speed-up; e.g. ``lambda s: build_controllers("B", speedup=s)``).
    Each trial is one :func:`run_realtime` on the excerpt of ``cycle``; measurements on a loaded machine vary
    between runs (one stall fails a trial).  ``tasks=("supervisor",)`` asks the question for the EMPC alone.

    Returns
    -------
    dict
        ``max_speedup_no_miss`` (None when even ``min_speedup`` misses), ``first_miss_speedup``, the trials
        (speed-up, misses per task, time-limit hits, fallbacks, latency p99) and
        ``max_speedup_no_miss_no_timeout`` (the largest trial without misses and without time-limit hits).
    """
    trials: list[dict[str, Any]] = []

    def trial(s: float) -> bool:
        ap, sup = make_controllers(s)
        res = run_realtime(cycle, ap, sup, speedup=s, t_start=t_start, duration=duration, progress=False,
                           **run_options)
        rt = res.config["realtime"]
        t = rt["tasks"]
        trials.append({"speedup": s, "no_miss": rt["no_miss"],
                       "airpath_misses": t["airpath"]["deadline_misses"],
                       "supervisor_misses": t["supervisor"]["deadline_misses"],
                       "plant_misses": t["plant"]["deadline_misses"],
                       "airpath_time_limit_hits": t["airpath"]["time_limit_hits"],
                       "supervisor_time_limit_hits": t["supervisor"]["time_limit_hits"],
                       "airpath_latency_ms_p99": t["airpath"]["latency_ms_p99"],
                       "supervisor_latency_ms_p99": t["supervisor"]["latency_ms_p99"],
                       "cpu_use_main": rt["cpu"]["main"]["cpu_use"],
                       "cpu_use_supervisor": rt["cpu"].get("supervisor", {}).get("cpu_use")})
        trials[-1]["ok"] = ok_ = all(t[k]["deadline_misses"] == 0 for k in tasks)
        return bool(ok_)

    ok: float | None = None
    bad: float | None = None
    s = float(start)
    if trial(s):
        ok = s
        while s * factor <= max_speedup + 1e-9:
            s *= factor
            if trial(s):
                ok = s
            else:
                bad = s
                break
    else:
        bad = s
        while s / factor >= min_speedup - 1e-9:
            s /= factor
            if trial(s):
                ok = s
                break
            bad = s
    if ok is not None and bad is not None:
        lo, hi = ok, bad
        for _ in range(int(refine)):
            mid = math.sqrt(lo * hi)
            if trial(mid):
                lo = mid
            else:
                hi = mid
        ok, bad = lo, hi
    strict = [t["speedup"] for t in trials if t["ok"] and all(t[f"{k}_time_limit_hits"] == 0 for k in tasks
                                                              if f"{k}_time_limit_hits" in t)]
    return {"max_speedup_no_miss": ok, "first_miss_speedup": bad, "tasks": list(tasks),
            "max_speedup_no_miss_no_timeout": max(strict) if strict else None,
            "excerpt": {"t_start": t_start, "duration": duration}, "trials": trials}
