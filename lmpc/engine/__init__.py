"""lmpc.engine."""
