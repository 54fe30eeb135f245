"""Open-loop WHTC-length plant benchmark (prints one JSON object); same as ``lmpc bench plant``."""
from lmpc.bench.plant import main

raise SystemExit(main())
