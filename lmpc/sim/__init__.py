"""lmpc.sim."""
