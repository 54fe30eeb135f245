"""Studies and benchmarks: the paper's tables and figures, solver comparisons, sweeps."""
