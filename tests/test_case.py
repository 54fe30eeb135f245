"""Case files (lmpc.case): pydantic validation with "did you mean", JSON Schema, overrides, resolved TOML."""

import json
import tomllib

import pytest

from lmpc.case import Case, assumptions, json_schema, load_case, parse_case, to_toml
from lmpc.errors import ConfigurationError


def _write(tmp_path, text):
    p = tmp_path / "case.toml"
    p.write_text(text)
    return p


def test_defaults_are_lmpc_run_defaults():
    c = parse_case({})
    assert (c.cycle.name, c.plant.kind, c.plant.emissions, c.airpath.solver, c.airpath.horizon,
            c.supervisor.scenario) == ("whtc", "hierarchical", "fnn", "osqp", 10, "B")
    assert c.loop.dt_plant == 0.005 and c.loop.dt_airpath == 0.02


@pytest.mark.parametrize("text, match", [
    ('[cycle]\ndurration = 60\n', r"unknown key 'cycle.durration'; did you mean 'cycle.duration'\?"),
    ('[lop]\n', r"unknown table or key 'lop'; did you mean 'loop'\?"),
    ('[supervisor.empc]\netaa = 1.0\n', r"'supervisor.empc.etaa'; did you mean 'supervisor.empc.eta'\?"),
    ('[airpath]\nhorizon = 0\n', r"key 'airpath.horizon': expected greater than or equal to 1, got int 0"),
    ('[airpath]\nhorizon = 2.5\n', r"key 'airpath.horizon': expected a valid integer"),
    ('[airpath]\npreset = "slow"\n', r"key 'airpath.preset': expected 'fast', 'paper', 'stabilized' or 'long'"),
    ('[plant]\nemissions = "gt-power"\n', r"key 'plant.emissions': expected 'fnn' or 'em1'"),
    ('[loop]\ndt_airpath = 0.013\n', r"key 'loop.dt_airpath': must be a multiple of dt_plant"),
    ('[supervisor.empc]\neta = -1.0\n', r"eta.*>= 0"),
    ('[supervisor]\nscenario = "Z"\n', r"unknown scenario 'Z'"),
    ('[supervisor]\nscenario = "baseline"\n[supervisor.empc]\neta = 1.0\n', r"baseline.*no \[supervisor.empc\]"),
    ('[airpath.weights]\nterminal_ff = 0.5\n', r"\[airpath.weights\].*terminal_ff"),
    ('[cycle\n', r"invalid TOML"),
])
def test_errors_name_file_and_key(tmp_path, text, match):
    with pytest.raises(ConfigurationError, match=match) as e:
        load_case(_write(tmp_path, text))
    assert str(e.value).startswith(str(tmp_path / "case.toml") + ": ")


def test_overrides_win_and_are_validated():
    c = parse_case({"cycle": {"name": "case-study"}, "supervisor": {"variant": "rti"}})
    o = c.with_overrides({"supervisor.variant": "sqp", "cycle.duration": 5.0, "airpath.solver": None})
    assert o.supervisor.variant == "sqp" and o.cycle.duration == 5.0 and o.cycle.name == "case-study"
    assert o.airpath.solver == "osqp"                      # None = option not given
    with pytest.raises(ConfigurationError, match="command line: key 'cycle.duration'"):
        c.with_overrides({"cycle.duration": -1.0})


def test_resolved_case_round_trips_through_toml():
    c = parse_case({"supervisor": {"scenario": "C", "empc": {"eta": 2e-3}}, "airpath": {"weights": {"q_pim": 0.1}},
                    "cycle": {"t_start": 1200.0, "duration": 60.0}})
    text = to_toml(c.resolved())
    assert parse_case(tomllib.loads(text)) == c
    assert "[supervisor.empc]" in text and "[airpath.weights]" in text


def test_supervisor_settings_reach_the_empc_config():
    c = parse_case({"supervisor": {"scenario": "B", "variant": "sqp", "soot_limit_pct": 3.0,
                                   "empc": {"eta": 2e-3, "soot_constraint": True}}})
    sc = c.supervisor.load()
    cfg = sc.empc_config(**c.supervisor.overrides())
    assert cfg.eta == 2e-3 and cfg.variant == "sqp" and cfg.soot_limit == 3.0


def test_airpath_options_build_the_controller_weights():
    c = parse_case({"airpath": {"horizon": 7, "weights": {"q_pim": 0.1}}})
    opts = c.airpath.options(c.loop.dt_airpath)
    assert opts["N"] == 7 and opts["dt"] == 0.02 and opts["weights"].q_pim == 0.1
    assert opts["preset"] == "fast" and opts["weights"].s_u.tolist() == [1e-3, 1e-3]     # unset: the preset's
    paper = parse_case({"airpath": {"preset": "paper", "weights": {"q_pim": 0.1}}}).airpath.options(0.02)
    assert paper["weights"].s_u.tolist() == [1e-2, 1e-2]
    from lmpc.control.airpath import make_airpath

    ctrl = make_airpath(**opts)
    assert ctrl.structure == "state_feedback" and ctrl.weights.q_pim == 0.1 and ctrl.N == 7
    assert make_airpath(**paper).structure == "composition"
    assert "refine_tol" not in opts
    refined = parse_case({"airpath": {"refine_tol": "mid"}}).airpath.options(0.02)
    assert make_airpath(**refined).ff_mpc.refine_tol == 1e-6


def test_engine_table_reaches_plant_and_airpath_model(tmp_path):
    c = load_case(_write(tmp_path, '[plant.engine]\nT_amb = 290.0\n'))
    airpath, loop = __import__("lmpc.case", fromlist=["plant_options"]).plant_options(c)
    assert loop["plant"].params.T_amb == 290.0 and airpath["params"].T_amb == 290.0
    assert loop["dt_plant"] == 0.005
    assert any("T_amb = 290.0" in a for a in assumptions(c))
    with pytest.raises(ConfigurationError, match=r"'plant.engine.T_ambb'; did you mean 'plant.engine.T_amb'\?"):
        load_case(_write(tmp_path, '[plant.engine]\nT_ambb = 290.0\n'))
    with pytest.raises(ConfigurationError, match=r"\[plant.engine\]"):
        load_case(_write(tmp_path, '[plant.engine]\nT_amb = -5.0\n'))
    with pytest.raises(ConfigurationError, match="surrogate"):
        load_case(_write(tmp_path, '[plant]\nkind = "surrogate"\n[plant.engine]\nT_amb = 290.0\n'))


def test_json_schema_describes_every_table():
    s = json_schema()
    json.dumps(s)
    assert set(s["properties"]) == set(Case.model_fields)
    assert s["title"] == "lmpc case file"


def test_assumptions_are_labelled_and_follow_the_case():
    base = assumptions(parse_case({}))
    assert base and all(a.startswith("ASSUMED") for a in base)
    more = assumptions(parse_case({"plant": {"kind": "surrogate", "sensors": True}}))
    assert len(more) == len(base) + 2


def test_shipped_case_files_are_valid():
    from lmpc.case import shipped_cases

    cases = shipped_cases()
    assert {"A", "B", "C", "D", "baseline"} <= set(cases)
    for name, path in cases.items():
        c = load_case(path)
        assert c.supervisor.scenario == name


def test_run_records_resolved_case_and_assumptions(tmp_path, capsys):
    """`lmpc run CASE --out DIR`: case.toml, report.md, manifest.json and case.json carry the resolved case
    and the assumptions; --json prints only the JSON summary."""
    from lmpc.cli import main

    p = _write(tmp_path, '[cycle]\nname = "case-study"\nduration = 0.5\n[supervisor]\nscenario = "A"\n')
    out = tmp_path / "run"
    assert main(["run", str(p), "--variant", "rti", "--out", str(out), "--json", "--no-progress"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["scenario"] == "A" and summary["out"] == str(out)
    resolved = tomllib.loads((out / "case.toml").read_text())
    assert resolved["supervisor"]["variant"] == "rti" and resolved["cycle"]["duration"] == 0.5
    for name in ("manifest.json", "case.json"):
        cfg = json.loads((out / name).read_text())["config"]
        assert cfg["case"] == parse_case(resolved).resolved()            # the same case as case.toml
        assert cfg["assumptions"] == assumptions(parse_case(resolved))
    report = (out / "report.md").read_text()
    assert "## Assumptions" in report and "ASSUMED plant" in report and '[supervisor]' in report


def test_record_study_writes_case_into_every_run(tmp_path):
    from lmpc.case import record_study

    for r in ("whtc_A", "whtc_baseline"):
        (tmp_path / "runs" / r).mkdir(parents=True)
        (tmp_path / "runs" / r / "case.json").write_text('{"config": {"x": 1}}')
        (tmp_path / "runs" / r / "manifest.json").write_text('{"config": {}}')
    (tmp_path / "report.md").write_text("# report\n\ntables\n")
    case = parse_case({"cycle": {"name": "whtc", "duration": 60.0}})
    record_study(tmp_path, case, ["a note"])
    record_study(tmp_path, case, ["a note"])                   # idempotent: the section is replaced
    for r in ("whtc_A", "whtc_baseline"):
        d = json.loads((tmp_path / "runs" / r / "case.json").read_text())["config"]
        assert d["x"] == 1 and d["case"]["cycle"]["duration"] == 60.0 and d["assumptions"]
        assert json.loads((tmp_path / "runs" / r / "manifest.json").read_text())["config"]["case"] == d["case"]
    rep = (tmp_path / "report.md").read_text()
    assert rep.count("## Assumptions") == 1 and "- a note" in rep and rep.startswith("# report")
    assert tomllib.loads((tmp_path / "case.toml").read_text())["cycle"]["duration"] == 60.0
