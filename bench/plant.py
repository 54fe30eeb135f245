"""Open-loop WHTC-length plant benchmark (prints one JSON object); same as ``lmpc bench plant``."""
from lmpc.studies.bench_plant import main

raise SystemExit(main())
