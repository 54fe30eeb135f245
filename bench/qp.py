"""QP core benchmark: linearize + update + solve per backend vs IPOPT (prints one JSON object); same as ``lmpc bench qp``."""
from lmpc.bench.qp import main

raise SystemExit(main())
