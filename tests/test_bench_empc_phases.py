"""lmpc bench empc --phases: the rti step profiled by sub-phase on a recorded WHTC excerpt."""

import json

import pytest

pytest.importorskip("osqp")


def test_phase_profile_replays_the_loop_exactly_and_times_every_phase(capsys):
    from lmpc.bench.empc import _SUB_PHASES, main

    assert main(["--scenario", "C", "--phases", "1200", "1201", "--repeats", "1"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["benchmark"] == "empc-phases" and out["scenario"] == "C"
    # the replay through a fresh, instrumented EMPC gives the loop's moves bit for bit
    assert out["max_abs_move_diff"] == 0.0
    assert out["steps"] >= 10                   # 0.1 s samples over 1 s
    assert out["osqp_iterations_mean"] >= 1
    ph = out["sub_phases_us_p50"]
    assert set(ph) == {lab for lab, _, _ in _SUB_PHASES}
    assert all(v > 0 for v in ph.values())
    # OSQP's compiled calls run inside the backend's update and solve
    assert ph["osqp solve"] <= ph["backend solve"] and ph["osqp update_data_vec"] <= ph["backend update"]
