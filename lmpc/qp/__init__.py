"""lmpc.qp: the QuadraticProgram, its transcription from an OCP (sparse and condensed), and the backends.

Importing this package imports no solver package (backends import theirs when built).
"""

from .condensed import CondensedQP, CondensedTranscription, condense
from .layout import Block, QPLayout
from .problem import QPSolution, QuadraticProgram, SolveStatus
from .transcription import SparseTranscription

__all__ = [
    "Block",
    "CondensedQP",
    "CondensedTranscription",
    "QPLayout",
    "QPSolution",
    "QuadraticProgram",
    "SolveStatus",
    "SparseTranscription",
    "condense",
]
