"""The emission networks at run time.

NumPy inference with batched analytic Jacobians, CasADi expressions, and artifact I/O.  No torch here
(training lives in :mod:`lmpc.training`); casadi is imported only by the ``to_casadi`` / ``casadi_expr``
methods.

* :class:`FNN` -- the plant's emission head (paper eq. "FNN layer"), 10 inputs -> NOx ppm, soot %.
* :class:`RNN` -- the EMPC's prediction model x_{k+1} = f(x_k, u_k) (paper eq. "RNN model").
* :func:`save_model` / :func:`load_model` -- ``weights.npz`` + ``manifest.json``.
"""

from __future__ import annotations

from .artifact import load_fnn, load_model, load_rnn, read_manifest, save_model
from .fnn import FNN, FNN_INPUT_SPECS, FNN_OUTPUT_SPECS
from .rnn import EMPC_CONTROLS, EMPC_DISTURBANCES, RNN, RNN_INPUT_SPECS, RNN_STATE_SPECS

__all__ = [
    "EMPC_CONTROLS",
    "EMPC_DISTURBANCES",
    "FNN",
    "FNN_INPUT_SPECS",
    "FNN_OUTPUT_SPECS",
    "RNN",
    "RNN_INPUT_SPECS",
    "RNN_STATE_SPECS",
    "load_fnn",
    "load_model",
    "load_rnn",
    "read_manifest",
    "save_model",
]
