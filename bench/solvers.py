"""Closed-loop QP solver comparison, every backend vs IPOPT (prints one JSON object); same as ``lmpc bench solvers``."""
from lmpc.bench.solvers import main

if __name__ == "__main__":
    raise SystemExit(main())
