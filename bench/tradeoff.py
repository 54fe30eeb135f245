"""Accuracy-speed trade-off sweep of the EMPC (prints one JSON object); same as ``lmpc bench tradeoff``."""
from lmpc.bench.tradeoff import main

if __name__ == "__main__":          # guarded: the sweep's process-pool workers (spawn) import this file
    raise SystemExit(main())
