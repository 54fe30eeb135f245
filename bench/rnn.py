"""RNN forward + batched Jacobians over a 10-step horizon (prints one JSON object); same as ``lmpc bench rnn``."""
from lmpc.bench.rnn import main

raise SystemExit(main())
