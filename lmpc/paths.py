"""Where lmpc finds its data: the shipped package data and the user's own files.

The shipped models (``lmpc/resources/models``) and cycles (``lmpc/resources/cycles``) are package data,
read through :mod:`importlib.resources`, so an installed wheel carries them and works from any directory.
The engine maps (``lmpc/engine/maps``) and scenarios (``lmpc/scenarios``) are package data as well.

``LMPC_HOME`` names a folder for the user's own data, laid out like the shipped one (``cycles/``,
``models/``).  A file found there wins over the shipped file of the same name (e.g. a user-supplied
``cycles/ftp_hd.csv``, or retrained networks in ``models/``); anything not found there comes from the
package.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

from .errors import ConfigurationError

__all__ = ["resources_dir", "shipped_cycles_dir", "shipped_models_dir", "user_home", "cycles_dir",
           "models_dir", "cycle_file"]


def resources_dir() -> Path:
    """Return the package-data folder ``lmpc/resources`` (a real folder: lmpc is never imported from a zip)."""
    root = resources.files("lmpc") / "resources"
    path = Path(str(root))
    if not path.is_dir():
        raise ConfigurationError(
            f"lmpc's package data folder {str(path)!r} is missing; the installation is incomplete "
            "(reinstall the wheel, or 'pip install -e .' from a clone)")
    return path


def shipped_cycles_dir() -> Path:
    """Return the shipped cycle tables (``lmpc/resources/cycles``)."""
    return resources_dir() / "cycles"


def shipped_models_dir() -> Path:
    """Return the shipped trained networks (``lmpc/resources/models``)."""
    return resources_dir() / "models"


def user_home() -> Path | None:
    """Return the ``LMPC_HOME`` folder, or ``None`` when the variable is unset or empty."""
    env = os.environ.get("LMPC_HOME")
    if not env:
        return None
    root = Path(env).expanduser()
    if not root.is_dir():
        raise ConfigurationError(f"LMPC_HOME={env!r} is not a folder; point it at a folder holding "
                                 "'cycles/' and/or 'models/' (or unset it to use the shipped data)")
    return root


def cycles_dir() -> Path:
    """Folder of the cycle tables: ``$LMPC_HOME/cycles`` when it exists, else the shipped one."""
    home = user_home()
    if home is not None and (home / "cycles").is_dir():
        return home / "cycles"
    return shipped_cycles_dir()


def models_dir() -> Path:
    """Folder of the trained networks: ``$LMPC_HOME/models`` when it exists, else the shipped one."""
    home = user_home()
    if home is not None and (home / "models").is_dir():
        return home / "models"
    return shipped_models_dir()


def cycle_file(name: str) -> Path:
    """Return a cycle table by file name: ``$LMPC_HOME/cycles/<name>`` if present, else the shipped file.

    When neither exists the path returned is where the user should put it (``$LMPC_HOME/cycles`` when
    ``LMPC_HOME`` is set, else the shipped folder), so error messages can name it.
    """
    home = user_home()
    user = home / "cycles" / name if home is not None else None
    if user is not None and user.is_file():
        return user
    shipped = shipped_cycles_dir() / name
    if shipped.is_file() or user is None:
        return shipped
    return user
