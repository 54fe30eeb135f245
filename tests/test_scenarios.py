"""Scenario TOML files: the shipped A-D and baseline, and validation errors that name the file and key."""

from __future__ import annotations

import pytest

from lmpc.errors import ConfigurationError
from lmpc.sim.scenarios import PAPER_SCENARIOS, load_scenario, shipped_scenarios


def test_shipped_scenarios_mean_what_the_paper_says():
    assert set(PAPER_SCENARIOS) <= set(shipped_scenarios())
    s = {n: load_scenario(n) for n in PAPER_SCENARIOS}
    assert s["baseline"].is_baseline
    cfg = {n: s[n].empc_config() for n in "ABCD"}
    assert cfg["A"].eta < cfg["B"].eta and cfg["C"].eta < cfg["D"].eta
    assert cfg["A"].eta == cfg["C"].eta and cfg["B"].eta == cfg["D"].eta
    assert cfg["A"].soot_limit is None and cfg["B"].soot_limit is None
    assert cfg["C"].soot_limit == cfg["D"].soot_limit == s["baseline"].soot_limit_pct
    # everything but eta, the soot limit, the soot-limited scenarios' fuel bound and D's fuel weight is the same
    for n in "BCD":
        a, b = cfg["A"].to_dict(), cfg[n].to_dict()
        for k in ("eta", "soot_limit", "gamma", "fuel_min_fraction"):
            a.pop(k), b.pop(k)
        assert a == b
    # C/D (soot slack drives the fuel trim) may trim 5 % of the demand, A/B the paper's 10 %; docs/empc.md
    assert cfg["A"].fuel_min_fraction == cfg["B"].fuel_min_fraction == 0.9
    assert cfg["C"].fuel_min_fraction == cfg["D"].fuel_min_fraction == 0.95
    assert cfg["A"].gamma == cfg["B"].gamma == cfg["C"].gamma
    # D trims fuel for NOx only where one mg buys > 10 ppm (B: 3 ppm/mg); docs/empc.md "Scenarios"
    assert cfg["D"].gamma / cfg["D"].eta == pytest.approx(10.0)
    assert cfg["B"].gamma / cfg["B"].eta == pytest.approx(3.0)
    assert s["C"].with_soot_limit(1.5).empc_config().soot_limit == 1.5


def _write(tmp_path, text, name="my.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize("text, match", [
    ('[scenario]\nname = "x"\n[empc]\netta = 1.0\n', "empc.etta"),
    ('[scenario]\nname = "x"\ncolour = "red"\n', "scenario.colour"),
    ('[scenario]\nname = "x"\n[plant]\n', "'plant'"),
    ('[scenario]\nname = "x"\n[limits]\nsoot = 2\n', "limits.soot"),
    ('[scenario]\nname = "x"\n[empc]\neta = "high"\n', "empc.eta"),
    ('[scenario]\nname = "x"\n[empc]\nN = 2.5\n', "empc.N"),
    ('[scenario]\nname = "x"\n[empc]\nsoot_constraint = true\n', "soot_limit_pct"),
    ('[scenario]\nname = "x"\n[empc]\nsoot_limit = 2.0\n', "empc.soot_limit"),
    ('[scenario]\nname = "x"\n[empc]\nvariant = "fast"\n', "variant"),
    ('[scenario]\nname = "x"\n[empc]\neta = -1.0\n', "eta"),
    ('[scenario]\nname = "x"\ncontroller = "pid"\n', "scenario.controller"),
    ('[scenario]\ndescription = "no name"\n', "scenario.name"),
    ('[scenario]\nname = "x"\ncontroller = "baseline"\n[empc]\neta = 1.0\n', "baseline"),
    ('[scenario]\nname = "x"\n[limits]\nsoot_limit_exceedance = 5.0\n', "soot_limit_exceedance"),
    ('[scenario\nname = "x"\n', "invalid TOML"),
])
def test_validation_errors_name_file_and_key(tmp_path, text, match):
    p = _write(tmp_path, text)
    with pytest.raises(ConfigurationError, match=match) as e:
        load_scenario(p)
    assert "my.toml" in str(e.value)


def test_user_scenario(tmp_path):
    p = _write(tmp_path, '[scenario]\nname = "mine"\n[empc]\neta = 0.5\nR = [1, 2, 3]\nsoot_constraint = true\n'
                         '[limits]\nsoot_limit_pct = 3.0\n')
    s = load_scenario(p)
    c = s.empc_config(variant="sqp")
    assert c.eta == 0.5 and c.R == (1.0, 2.0, 3.0) and c.soot_limit == 3.0 and c.variant == "sqp"
    with pytest.raises(ConfigurationError, match="unknown scenario"):
        load_scenario("Z")
