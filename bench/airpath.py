"""Airpath MPC benchmark: prints one JSON object (see lmpc.studies.bench_airpath)."""

from lmpc.studies.bench_airpath import main

if __name__ == "__main__":
    raise SystemExit(main())
