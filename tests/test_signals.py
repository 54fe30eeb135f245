"""The signal vocabulary (lmpc.signals): one name, one unit, checked against every place that declares units
(engine model, EM-1, data schema, the shipped network manifests), and the generated docs page."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lmpc import signals
from lmpc.errors import ConfigurationError

ROOT = Path(__file__).resolve().parents[1]


def test_engine_names_and_units_agree_with_the_model():
    from lmpc.engine.model import (
        INPUT_NAMES,
        INPUT_UNITS,
        OUTPUT_NAMES,
        OUTPUT_UNITS,
        STATE_NAMES,
        STATE_UNITS,
    )

    for n, u in [*zip(STATE_NAMES, STATE_UNITS), *zip(INPUT_NAMES, INPUT_UNITS), *OUTPUT_UNITS.items()]:
        assert signals.unit(n) == u, n
    assert set(OUTPUT_NAMES) == set(OUTPUT_UNITS)
    assert signals.unit("u_delta") == signals.unit("w_inj_mg") == "mg/stroke"     # one fuel unit


def test_em1_outputs_data_schema_and_shipped_manifests_use_the_vocabulary_units():
    from lmpc.data.schema import SCHEMA
    from lmpc.engine.emissions import EM1

    declared = [(s.name, s.unit) for s in EM1().outputs]
    declared += [(c.name, c.unit) for c in SCHEMA if c.numeric]
    for kind in ("fnn", "rnn"):
        m = json.loads((ROOT / "lmpc" / "resources" / "models" / kind / "manifest.json").read_text())
        for key in ("inputs", "outputs", "states"):
            declared += [(d["name"], d["unit"]) for d in m.get(key, [])]
    assert len(declared) > 30
    for name, u in declared:
        assert signals.unit(name) == u, name


def test_aliases_derived_names_and_errors():
    assert signals.canonical("p_im_adj_kpa") == "p_im_ref_kpa"
    assert signals.canonical("w_inj_cmd") == "w_inj_mg" and signals.canonical("w_inj_sup") == "w_inj_ref_mg"
    assert signals.canonical("chi_adj_meas") == "chi_ref_meas"
    assert signals.canonical("not_a_signal") == "not_a_signal"
    assert signals.unit("nox_ppm_meas") == "ppm"
    assert signals.unit("est_p_im") == "Pa" and signals.unit("true_omega_t") == "rad/s"
    assert signals.lookup("est_W_c") is None                    # only the states have estimates
    assert not set(signals.ALIASES) & set(signals.VOCABULARY)  # an alias is never also a name
    with pytest.raises(ConfigurationError, match="'bogus'"):
        signals.unit("bogus")
    with pytest.raises(ConfigurationError, match=r"run x: .*\['bogus', 'zz'\]"):
        signals.check(["nox_ppm", "zz", "bogus", "u_egr_cmd"], where="run x")
    signals.check(["nox_ppm", "soot_pct_meas", "w_inj_trg"])
    assert signals.canonical_names({"p_im_adj_kpa": 1, "chi_adj": 2, "chi_ref": 3}) == {"p_im_adj_kpa": "p_im_ref_kpa"}


def test_docs_page_is_generated_from_the_vocabulary():
    text = (ROOT / "docs" / "signals.md").read_text(encoding="utf-8")
    begin = "<!-- BEGIN GENERATED: lmpc.signals.markdown_table() -->\n"
    body = text.split(begin, 1)[1].split("\n<!-- END GENERATED -->", 1)[0]
    assert body == signals.markdown_table(), ("docs/signals.md is out of date: regenerate the table with "
                                              "lmpc.signals.markdown_table()")
    assert body.count("\n") == len(signals.VOCABULARY) + 1


def test_result_carries_units_and_rejects_a_contradicting_one():
    from lmpc.result import SimulationResult

    r = SimulationResult(t=np.arange(3.0), signals={"p_im_kpa": np.ones(3), "my_signal": np.zeros(3)},
                         units={"my_signal": "V"})
    assert r.units == {"p_im_kpa": "kPa", "my_signal": "V"}
    assert r.unit("p_im_kpa") == "kPa"
    with pytest.raises(ConfigurationError, match="p_im_kpa.*'Pa'.*'kPa'"):
        SimulationResult(t=np.arange(3.0), signals={"p_im_kpa": np.ones(3)}, units={"p_im_kpa": "Pa"})


def test_every_column_the_data_generators_write_is_in_the_vocabulary():
    """Scan the generators for ``df["name"] = ...`` and the frame constructors' keys (a new column needs an entry)."""
    import re

    names = set()
    for p in (ROOT / "lmpc" / "data" / "generate").glob("*.py"):
        text = p.read_text(encoding="utf-8")
        names |= set(re.findall(r'df\["([A-Za-z_0-9]+)"\]\s*=', text))
    from lmpc.data.generate.common import fnn_columns
    from lmpc.engine.fuelpath import FuelPath
    from lmpc.engine.model import OUTPUT_NAMES
    from lmpc.engine.plant import EnginePlant

    plant = EnginePlant()
    plant.reset(u0=(100.0, 30.0, 60.0, 1500.0), steady=True)
    names |= set(fnn_columns(np.array([plant.output_vector()] * 2), OUTPUT_NAMES, FuelPath()))
    assert {"nox_ppm_true", "w_dem_mg", "u_delta_mg", "p_im_ref_kpa", "chi_egr_trg"} <= names
    signals.check(names, where="lmpc.data.generate columns")
