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
