"""Where lmpc finds its shipped data (``models/``, ``cycles/``).

The data live at the top of the repository, next to the ``lmpc`` package; the quick start installs the
package in editable mode from a clone.  ``LMPC_HOME`` overrides the location.
"""

from __future__ import annotations

import os
from pathlib import Path

from .errors import ConfigurationError


def project_root() -> Path:
    """The folder that holds ``models/`` and ``cycles/``."""
    env = os.environ.get("LMPC_HOME")
    if env:
        root = Path(env)
        if not (root / "cycles").is_dir():
            raise ConfigurationError(f"LMPC_HOME={env!r} has no 'cycles/' folder; point it at an lmpc clone")
        return root
    root = Path(__file__).resolve().parent.parent
    if not (root / "cycles").is_dir():
        raise ConfigurationError(
            f"lmpc's data folders (cycles/, models/) were not found next to the package in {root}; "
            "install lmpc from a clone with 'pip install -e .' or set LMPC_HOME to the clone"
        )
    return root


def cycles_dir() -> Path:
    return project_root() / "cycles"


def models_dir() -> Path:
    return project_root() / "models"
