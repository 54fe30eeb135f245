"""Training of the emission networks (torch is imported here, lazily, and nowhere else in lmpc).

* :func:`train_fnn` / :class:`FNNTrainConfig` -- the plant's FNN emission head (paper §II-A).
* :func:`train_rnn` / :class:`RNNTrainConfig` -- the EMPC's control-oriented RNN (paper §II-B).
* :func:`export_onnx` / :func:`verify_onnx` -- ONNX export of both networks.
* :mod:`lmpc.training.synthetic` -- small synthetic data sets in the dyno schema (NumPy only).

Attributes are resolved on first access, so ``import lmpc.training`` does not import torch.
"""

from __future__ import annotations

import importlib

_LAZY = {
    "FNNTrainConfig": "fnn", "FNNTrainResult": "fnn", "train_fnn": "fnn", "split_fnn": "fnn",
    "plot_fnn_predictions": "fnn",
    "RNNTrainConfig": "rnn", "RNNTrainResult": "rnn", "train_rnn": "rnn", "multistep_loss": "rnn",
    "make_windows": "rnn",
    "GridSearchResult": "common", "grid_search": "common", "plot_grid": "common", "seeded": "common",
    "TorchFNN": "torch_nets", "TorchRNN": "torch_nets",
    "export_onnx": "onnx_export", "verify_onnx": "onnx_export", "evaluate_onnx": "onnx_export",
    "synthetic_dyno": "synthetic", "synthetic_rnn_traces": "synthetic",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str):
    if name in _LAZY:
        mod = importlib.import_module(f"{__name__}.{_LAZY[name]}")
        return getattr(mod, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
