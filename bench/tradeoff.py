"""Accuracy-speed trade-off sweep of the EMPC (prints one JSON object); same as ``lmpc bench tradeoff``."""
from lmpc.studies.bench_tradeoff import main

raise SystemExit(main())
