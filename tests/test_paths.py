"""Where lmpc finds its data: package data through importlib.resources, LMPC_HOME as the user's override."""

import shutil

import pytest

from lmpc import paths
from lmpc.errors import ConfigurationError


def test_shipped_data_are_package_data(monkeypatch):
    monkeypatch.delenv("LMPC_HOME", raising=False)
    import lmpc

    pkg = paths.resources_dir().parent
    assert pkg.samefile(next(iter(lmpc.__path__)))
    assert (paths.cycles_dir() / "whtc.csv").is_file()
    assert (paths.models_dir() / "rnn" / "manifest.json").is_file()
    assert paths.cycle_file("whtc.csv") == paths.shipped_cycles_dir() / "whtc.csv"


def test_lmpc_home_files_win_and_the_rest_falls_back(tmp_path, monkeypatch):
    (tmp_path / "cycles").mkdir()
    shutil.copy(paths.shipped_cycles_dir() / "whtc.csv", tmp_path / "cycles" / "ftp_hd.csv")
    monkeypatch.setenv("LMPC_HOME", str(tmp_path))
    assert paths.cycle_file("ftp_hd.csv") == tmp_path / "cycles" / "ftp_hd.csv"
    assert paths.cycle_file("whtc.csv") == paths.shipped_cycles_dir() / "whtc.csv"   # not in LMPC_HOME
    assert paths.cycle_file("nope.csv") == tmp_path / "cycles" / "nope.csv"          # where to put it
    assert paths.models_dir() == paths.shipped_models_dir()                          # no models/ there
    (tmp_path / "models").mkdir()
    assert paths.models_dir() == tmp_path / "models"


def test_lmpc_home_not_a_folder(tmp_path, monkeypatch):
    monkeypatch.setenv("LMPC_HOME", str(tmp_path / "missing"))
    with pytest.raises(ConfigurationError, match="LMPC_HOME=.*missing.*not a folder"):
        paths.models_dir()


def test_package_data_patterns_cover_every_shipped_file():
    """Every data file under lmpc/ (models, cycles, maps, scenarios, cases) is matched by pyproject's
    package-data patterns, so the wheel carries it (the CI's .ci/wheel_check then runs the wheel)."""
    import tomllib
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    patterns = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["lmpc"]
    pkg = root / "lmpc"
    matched = {p.resolve() for pat in patterns for p in pkg.glob(pat) if p.is_file()}
    data = [p for p in pkg.rglob("*") if p.is_file() and p.suffix not in (".py", ".pyc")
            and "__pycache__" not in p.parts and not p.name.startswith(".")]
    missing = [str(p.relative_to(pkg)) for p in data if p.resolve() not in matched]
    assert not missing, f"not in [tool.setuptools.package-data]: {missing}"
