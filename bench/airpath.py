"""Airpath MPC benchmark: prints one JSON object (see lmpc.bench.airpath)."""

from lmpc.bench.airpath import main

if __name__ == "__main__":
    raise SystemExit(main())
