"""The benchmarks of ``lmpc bench NAME``: an explicit registry of name -> module, one line each.

Every benchmark is a module ``lmpc.bench.<module>`` with a ``main(argv) -> int`` that parses its arguments,
calls a library function returning a dict and prints that dict as one JSON object.  :data:`BENCHMARKS` lists
them; ``lmpc bench --list`` (or ``lmpc bench`` without a name) prints the table, ``lmpc bench NAME -- [options]``
runs one.  The modules are imported only when their benchmark runs (several need torch or CasADi).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass

from ..errors import ConfigurationError


@dataclass(frozen=True)
class Benchmark:
    """One registered benchmark: its CLI ``name``, its module under ``lmpc.bench`` and a one-line summary."""

    name: str
    module: str
    summary: str

    def load(self) -> Callable[[list[str] | None], int]:
        """Return the benchmark's ``main(argv)`` (imports its module)."""
        return importlib.import_module(f"{__name__}.{self.module}").main


#: the registry, in the order ``lmpc bench --list`` prints it
BENCHMARKS: tuple[Benchmark, ...] = (
    Benchmark("qp", "qp", "QP core: linearize + update + solve per backend against IPOPT on two seeded problems"),
    Benchmark("rnn", "rnn", "RNN forward + batched analytic Jacobians over an EMPC horizon"),
    Benchmark("plant", "plant", "open-loop WHTC-length run of the engine plant (RK4, 5 ms) on one core"),
    Benchmark("mpc", "mpc", "LinearizedMPC on the EMPC's OCP against EconomicMPC, and on the CSTR example"),
    Benchmark("empc", "empc", "EMPC rti + OSQP over the WHTC (real-time factor, step phases) and against IPOPT"),
    Benchmark("airpath", "airpath", "airpath MPC in closed loop on the case study: tracking and step time per backend"),
    Benchmark("airpath-steps", "airpath_steps",
              "airpath set-point steps against open-loop actuator steps over the operating range; weight study"),
    Benchmark("solvers", "solvers", "closed-loop QP solver comparison against IPOPT on the EMPC of scenario B"),
    Benchmark("tradeoff", "tradeoff", "accuracy-speed trade-off sweep of the EMPC (variant x horizon x tolerance ...)"),
    Benchmark("peers", "peers", "lmpc side by side with acados and do-mpc on the same two OCPs"),
    Benchmark("realtime", "realtime", "real-time deadlines on 2 cores for rti + OSQP and for IPOPT"),
    Benchmark("estimation", "estimation", "EKF and MHE from the production sensors in the closed loop over the WHTC"),
    Benchmark("faults", "faults", "the closed loop under injected solver, sensor and gain faults"),
)

_BY_NAME = {b.name: b for b in BENCHMARKS}


def names() -> list[str]:
    """Return the registered benchmark names, in registry order."""
    return [b.name for b in BENCHMARKS]


def get(name: str) -> Benchmark:
    """Return the benchmark called ``name`` (an underscore may stand for a hyphen: ``airpath_steps``).

    Raises
    ------
    ConfigurationError
        If no benchmark has that name; the message lists the registered ones.
    """
    b = _BY_NAME.get(name) or _BY_NAME.get(name.replace("_", "-"))
    if b is None:
        raise ConfigurationError(f"unknown benchmark {name!r}; expected one of {names()} (lmpc bench --list)")
    return b


def table() -> str:
    """Return the registry as a plain-text table (name, summary), as ``lmpc bench --list`` prints it."""
    w = max(len(b.name) for b in BENCHMARKS)
    return "\n".join(f"{b.name:<{w}}  {b.summary}" for b in BENCHMARKS)


def run(name: str, argv: list[str] | None = None) -> int:
    """Run the benchmark ``name`` with ``argv`` (its own options) and return its exit code."""
    return int(get(name).load()(list(argv or [])) or 0)
