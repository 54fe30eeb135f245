r"""Fault injection for the closed loop (ASSUMED fault models, seeded): solver, sensor and gain faults.

* :class:`SolverFaults` + :class:`FaultyQP` -- each QP solve of either layer fails with probability ``rate``:
  a failure status (infeasible, max_iterations, numerical_error, time_limit; the solver is not called), an
  exception (RuntimeError, ArithmeticError, ``osqp.OSQPException``) or a non-finite solution reported
  ``optimal`` (NaN or inf in ``x``, past the backend's own check).  :class:`FaultyQP` wraps OSQP and is
  registered as the backends ``bench-faults:<layer>`` (:func:`register_faulty_backends`); the plan in force
  is set with :func:`solver_fault_plan`.
* :class:`SensorFaults` -- each sample of a layer's measurement (supervisor: ``nox_ppm``/``soot_pct``;
  airpath: the 8 states) is faulty with probability ``rate``: NaN in one channel, a spike (one channel jumps
  by 30-100 % of its range for one sample) or stuck (every channel of the layer frozen for 1 s); a
  ``measurement_faults`` hook of :class:`lmpc.sim.loop.LoopCore` (applied before the validation).
* :class:`GainFault` -- every airpath state doubled for 3 s.

Each keeps the log of what it injected (``injected``), so that a run can count what was recorded.
``lmpc bench faults`` (:mod:`lmpc.bench.faults`) runs them in the closed loop.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from typing import Any, cast

import numpy as np

from ..qp.problem import QPSolution, SolveStatus

__all__ = ["RATE_WINDOW_S", "FAIL_STATUSES", "SolverFaults", "FaultyQP", "SensorFaults", "GainFault",
           "register_faulty_backends", "solver_fault_plan"]

#: the validator's longest rate allowance (lmpc.sim.validation.MeasurementValidator rate_window_s default)
RATE_WINDOW_S = 0.15
#: the failure statuses a solver fault reports
FAIL_STATUSES = (SolveStatus.INFEASIBLE, SolveStatus.MAX_ITERATIONS, SolveStatus.NUMERICAL_ERROR,
                 SolveStatus.TIME_LIMIT)


class SolverFaults:
    """Fault plan of the solver group: per layer a rate, a seeded generator and the log of injections."""

    def __init__(self, rate: float, seed: int) -> None:
        self.rate = float(rate)
        self.rng = np.random.default_rng(seed)
        self.instances: dict[str, list[FaultyQP]] = {"supervisor": [], "airpath": []}

    def log(self) -> list[tuple[str, int, int, str]]:
        """Return ``(layer, instance index, call index, kind)`` of every injection."""
        return [(layer, j, c, k) for layer, insts in self.instances.items() for j, inst in enumerate(insts)
                for c, k in inst.injected]


_PLAN: dict[str, SolverFaults | None] = {"plan": None}


@contextlib.contextmanager
def solver_fault_plan(plan: SolverFaults | None) -> Iterator[SolverFaults | None]:
    """Make ``plan`` the plan of every :class:`FaultyQP` created inside the ``with`` block."""
    _PLAN["plan"] = plan
    try:
        yield plan
    finally:
        _PLAN["plan"] = None


class FaultyQP:
    """A QP backend wrapper (around OSQP) that injects the faults of the current :class:`SolverFaults`."""

    def __init__(self, layer: str, **options: Any) -> None:
        from ..qp.backends import make_solver

        self.inner = make_solver("osqp", **options)
        self.layer = layer
        self.plan = _PLAN["plan"]
        self.calls = 0
        self.injected: list[tuple[int, str]] = []
        if self.plan is not None:
            self.plan.instances[layer].append(self)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.__dict__["inner"], name)

    def setup(self, qp) -> None:
        """Set the wrapped backend up (the QP's size is kept for the non-finite faults)."""
        self.n = qp.n
        self.inner.setup(qp)

    def solve(self) -> QPSolution:
        """Solve, or inject a fault (failure status, exception, non-finite ``optimal`` solution)."""
        c = self.calls
        self.calls += 1
        plan = self.plan
        if plan is None or plan.rng.random() >= plan.rate:
            return self.inner.solve()
        kind = ("status", "exception", "nonfinite")[int(plan.rng.integers(3))]
        self.injected.append((c, kind))
        if kind == "status":
            return QPSolution(status=FAIL_STATUSES[int(plan.rng.integers(len(FAIL_STATUSES)))],
                              extras={"reason": "injected (bench faults)"})
        if kind == "exception":
            import osqp

            exc = [RuntimeError("injected"), ArithmeticError("injected"),
                   getattr(osqp, "OSQPException", RuntimeError)(4)][int(plan.rng.integers(3))]
            raise exc
        sol = self.inner.solve()
        n = self.n
        x = np.zeros(n) if sol.x is None else np.array(sol.x, dtype=float)
        x[int(plan.rng.integers(n))] = np.nan if plan.rng.random() < 0.5 else np.inf
        return QPSolution(status=SolveStatus.OPTIMAL, x=x, y=sol.y, objective=sol.objective,
                          iterations=sol.iterations)


def register_faulty_backends() -> None:
    """Register the wrapper backends ``bench-faults:supervisor`` and ``bench-faults:airpath`` (idempotent)."""
    from ..qp.backends import register_solver

    for layer in ("supervisor", "airpath"):
        # FaultyQP is a duck-typed QPSolver (it forwards everything but setup/solve to the wrapped OSQP)
        register_solver(f"bench-faults:{layer}", cast(Any, lambda layer=layer, **o: FaultyQP(layer, **o)),
                        overwrite=True)


class SensorFaults:
    """Fault plan of the sensor group: the ``measurement_faults`` hook of the loop and its injection log."""

    STUCK_S = 1.0

    def __init__(self, rate: float, seed: int) -> None:
        from .validation import default_channels

        self.rate = float(rate)
        self.rng = np.random.default_rng(seed)
        self.specs = {layer: default_channels(layer) for layer in ("supervisor", "airpath")}
        self.stuck: dict[str, tuple[float, Any] | None] = {"supervisor": None, "airpath": None}
        self.injected: list[dict[str, Any]] = []

    def __call__(self, layer: str, t: float, meas: dict[str, Any]) -> dict[str, Any]:
        """Return the layer's measurement at ``t``, faulty with probability ``rate`` (or stuck)."""
        specs = self.specs[layer]
        ep = self.stuck[layer]
        if layer == "supervisor" and not all(c.name in meas for c in specs):
            return meas
        raw = (np.array(meas["x"], dtype=float) if layer == "airpath"
               else np.array([float(meas[c.name]) for c in specs]))
        if ep is not None and t < ep[0] + self.STUCK_S - 1e-9:
            vals = ep[1].copy()
        else:
            self.stuck[layer] = None
            vals = raw.copy()
            if self.rng.random() < self.rate:
                kind = ("nan", "spike", "stuck")[int(self.rng.integers(3))]
                j = int(self.rng.integers(len(specs)))
                if kind == "stuck":
                    self.stuck[layer] = (t, raw.copy())
                    self.injected.append({"layer": layer, "t": t, "kind": kind, "channel": None})
                else:
                    c = specs[j]
                    jump = 0.0
                    if kind == "nan":
                        vals[j] = math.nan
                    else:
                        jump = (1.0 if self.rng.random() < 0.5 else -1.0) * self.rng.uniform(0.3, 1.0) * (c.hi - c.lo)
                        vals[j] += jump
                    self.injected.append({"layer": layer, "t": t, "kind": kind, "channel": c.name,
                                          "jump": jump, "in_range": bool(c.lo <= vals[j] <= c.hi),
                                          "within_rate": bool(c.max_rate is not None and abs(jump) <= c.max_rate
                                                              * RATE_WINDOW_S)})
        if np.array_equal(vals, raw, equal_nan=False) and ep is None:
            return meas
        out = dict(meas)
        if layer == "airpath":
            out["x"] = vals
        else:
            for c, v in zip(specs, vals):
                out[c.name] = float(v)
        return out


class GainFault:
    """Every airpath state doubled over ``[t0, t0 + 3 s)`` (the probe of issue 15)."""

    def __init__(self, t0: float) -> None:
        self.t0 = t0
        self.injected: list[dict[str, Any]] = [{"layer": "airpath", "t": t0, "kind": "gain_x2", "channel": None}]

    def __call__(self, layer: str, t: float, meas: dict[str, Any]) -> dict[str, Any]:
        """Return the measurement, the airpath states doubled within the window."""
        if layer == "airpath" and self.t0 <= t < self.t0 + 3.0:
            meas = dict(meas)
            meas["x"] = 2.0 * np.asarray(meas["x"], dtype=float)
        return meas
