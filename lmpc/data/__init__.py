"""lmpc.data."""
