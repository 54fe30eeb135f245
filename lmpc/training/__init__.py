"""lmpc.training."""
