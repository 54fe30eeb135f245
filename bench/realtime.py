"""Real-time benchmark on 2 cores: deadlines, latency, jitter, CPU use, max speed-up (prints one JSON object); same as ``lmpc bench realtime``."""
from lmpc.bench.realtime import main

raise SystemExit(main())
