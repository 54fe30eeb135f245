"""The README's peers line is generated from the run's goals and written between its markers only."""

from __future__ import annotations

from lmpc.studies.peers_report import README_BEGIN, README_END, readme_line, write_readme_line


def _out(empc=0.8, dompc=40.0, airpath=1.2):
    goals = {"empc_rti_over_acados_rti_cpu": {"value": empc, "goal": "<= 1.0", "met": empc <= 1.0},
             "empc_dompc_over_rti_cpu": {"value": dompc, "goal": ">= 30", "met": dompc >= 30},
             "airpath_rti_over_acados_rti_cpu": {"value": airpath, "goal": "<= 1.0", "met": airpath <= 1.0}}
    return {"date": "2026-12-17 19:50 UTC", "goals": goals, "skipped": {}}


def test_readme_line_states_each_ratio_and_goal():
    line = readme_line(_out())
    assert line.startswith("- **Against acados and do-mpc")
    assert "0.80× acados SQP_RTI" in line and "(goal ≤ 1: met)" in line
    assert "do-mpc takes 40×" in line and "1.20× acados's (goal ≤ 1: not met)" in line
    assert "2026-12-17 19:50 UTC" in line
    none = readme_line({"goals": {}, "skipped": {"empc/acados": "absent", "empc/dompc": "absent"}})
    assert "no peer ran (empc/acados, empc/dompc)" in none


def test_write_readme_line_between_markers_only(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text("# x\n\nbefore\n" + README_BEGIN + "\nold line\n" + README_END + "\nafter\n")
    assert write_readme_line(_out(airpath=0.9), readme)
    text = readme.read_text()
    assert "old line" not in text and "0.90× acados's (goal ≤ 1: met)" in text
    assert text.startswith("# x\n\nbefore\n" + README_BEGIN + "\n- **Against") and text.endswith(README_END + "\nafter\n")
    plain = tmp_path / "PLAIN.md"
    plain.write_text("no markers\n")
    assert not write_readme_line(_out(), plain) and plain.read_text() == "no markers\n"
    assert not write_readme_line(_out(), tmp_path / "missing.md")


def test_run_header_states_the_load_average(tmp_path):
    from lmpc.studies.peers_report import BEGIN, END, write_docs

    out = dict(_out(), excerpt_s=[1200.0, 1220.0], empc_samples=3, empc_N=10, airpath_samples=4, airpath_N=10,
               airpath_stage_steps=[1] * 10, cpu=0, wall_s=12.0, rows=[], load_average_start=[1.5, 2.25, 3.0],
               load_average_end=[4.0, 5.0, 6.125])
    docs = tmp_path / "docs"
    docs.mkdir()
    (docs / "peers.md").write_text("# t\n\n" + BEGIN + "\nold\n" + END + "\n")
    text = write_docs(out, {}, docs).read_text()
    assert "Load average (1 / 5 / 15 min, `uptime`): 1.50 / 2.25 / 3.00 at the start, 4.00 / 5.00 / 6.12 at the end." in text
    assert "old" not in text
    out.pop("load_average_end")
    assert "Load average" not in write_docs(out, {}, docs).read_text()
