"""``lmpc.bench``: the explicit registry matches the modules, ``lmpc bench --list`` prints it, names resolve."""

from __future__ import annotations

import importlib
import pkgutil

import pytest

import lmpc.bench as bench
from lmpc.errors import ConfigurationError


def test_every_module_is_registered_once_and_every_entry_has_a_main():
    modules = sorted(m.name for m in pkgutil.iter_modules(bench.__path__) if not m.name.startswith("_"))
    registered = [b.module for b in bench.BENCHMARKS]
    assert sorted(registered) == modules
    assert len(set(bench.names())) == len(bench.names())
    for b in bench.BENCHMARKS:
        assert b.summary and "\n" not in b.summary
        assert callable(importlib.import_module(f"lmpc.bench.{b.module}").main)


def test_hyphenated_names_and_underscores():
    assert bench.get("airpath-steps").module == "airpath_steps"
    assert bench.get("airpath_steps") is bench.get("airpath-steps")
    with pytest.raises(ConfigurationError, match="unknown benchmark 'airpath-stepz'.*airpath-steps"):
        bench.get("airpath-stepz")


@pytest.mark.parametrize("argv", [["bench", "--list"], ["bench"]])
def test_list_prints_the_table(argv, capsys):
    from lmpc.cli import main

    assert main(argv) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [ln.split()[0] for ln in lines] == bench.names()
    assert any(ln.startswith("airpath-steps ") and "set-point steps" in ln for ln in lines)


def test_only_the_cli_imports_the_benchmarks():
    """Benchmarks sit on top of the library: no library module (studies included) imports lmpc.bench."""
    from test_layers import GRAPH

    users = sorted({name for name, deps in GRAPH.items() for d, _ in deps
                    if (d == "lmpc.bench" or d.startswith("lmpc.bench.")) and not name.startswith(("lmpc.bench",
                                                                                                  "lmpc.cli"))})
    assert users == []
