"""lmpc.control."""
