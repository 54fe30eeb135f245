"""lmpc.qp."""
