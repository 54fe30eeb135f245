"""QP core benchmark: linearize + update + solve per backend vs IPOPT (prints one JSON object); same as ``lmpc bench qp``."""
from lmpc.studies.bench_qp import main

raise SystemExit(main())
