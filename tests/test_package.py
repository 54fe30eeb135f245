"""Package-level invariants: a light import, the CLI entry point, the error hierarchy."""

import subprocess
import sys

import pytest

import lmpc
from lmpc.errors import ConfigurationError, LmpcError, SolverNotFound


def test_import_is_light():
    code = (
        "import sys, lmpc, lmpc.engine, lmpc.cycles, lmpc.ocp\n"
        "heavy = [m for m in ('torch', 'casadi', 'osqp', 'clarabel', 'qpsolvers', 'cvxpy', 'matplotlib')"
        " if m in sys.modules]\n"
        "print(','.join(heavy))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_errors_subclass_builtins():
    assert issubclass(ConfigurationError, ValueError)
    assert issubclass(SolverNotFound, ImportError)
    assert issubclass(ConfigurationError, LmpcError)


def test_cli_help_lists_commands():
    from lmpc.cli import build_parser

    text = build_parser().format_help()
    assert "bench" in text


def test_cli_unknown_bench_is_an_error(capsys):
    from lmpc.cli import main

    assert main(["bench", "no-such-benchmark"]) == 2
    assert "no-such-benchmark" in capsys.readouterr().err


def test_version():
    from importlib.metadata import version

    assert lmpc.__version__ == version("diesel-lmpc")   # from the package metadata, not a literal
    with pytest.raises(SystemExit):
        from lmpc.cli import main

        main(["--version"])


def test_pinned_to_core_restores_affinity():
    import os

    from lmpc.io import pinned_to_core

    if not hasattr(os, "sched_getaffinity"):
        pytest.skip("no CPU affinity on this platform")
    before = os.sched_getaffinity(0)
    with pinned_to_core(min(before)):
        assert os.sched_getaffinity(0) == {min(before)}
    assert os.sched_getaffinity(0) == before
