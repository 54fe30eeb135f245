"""EMPC benchmark: rti + OSQP over the WHTC, rti vs IPOPT (prints one JSON object); same as ``lmpc bench empc``."""
from lmpc.bench.empc import main

raise SystemExit(main())
