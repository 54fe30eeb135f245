"""`lmpc run --realtime` delegates to the real-time loop; incompatible options are refused."""

import json

import pytest

from lmpc.cli import main


def test_run_realtime_short_excerpt(capsys):
    rc = main(["run", "--realtime", "--cycle", "case-study", "--scenario", "B", "--t-start", "0",
               "--duration", "1", "--speedup", "4", "--json"])
    assert rc == 0
    report = json.loads(capsys.readouterr().out)          # --json: stdout is only the JSON object
    assert report["speedup"] == 4.0 and report["sim_s"] == pytest.approx(1.0)
    assert {row["task"] for row in report["tasks"]} >= {"airpath", "supervisor"}


def test_run_realtime_refuses_surrogate(capsys):
    assert main(["run", "--realtime", "--plant", "surrogate", "--cycle", "case-study"]) == 2
    assert "--realtime" in capsys.readouterr().err
