"""lmpc.nn."""
