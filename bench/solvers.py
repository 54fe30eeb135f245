"""Closed-loop QP solver comparison, every backend vs IPOPT (prints one JSON object); same as ``lmpc bench solvers``."""
from lmpc.studies.bench_solvers import main

raise SystemExit(main())
