"""A tiny `reproduce --quick`-like run: surrogate plant (the RNN itself), very short traces; tables + report."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lmpc.cycles import DriveCycle
from lmpc.studies.reproduce import PAPER, comparison, format_tables, reproduce, run_case, rnn_surrogate_runner
from test_empc import FlatMaps, toy_rnn


def _tiny_cycle(name: str, T: float = 4.0) -> DriveCycle:
    t = np.arange(0.0, T + 1e-9, 0.1)
    w = np.where(t < T / 2, 80.0, 140.0)
    return DriveCycle(time=t, n_e=np.full(t.size, 1400.0), torque=None, motoring=np.zeros(t.size, bool),
                      w_inj_trg=w, name=name)


def test_reproduce_smoke(tmp_path, monkeypatch):
    import lmpc.cycles as cycles

    monkeypatch.setattr(cycles, "load_cycle", lambda n, **kw: _tiny_cycle(n))
    printed = []
    study = reproduce(tmp_path / "out", quick=False, plant="surrogate", model=toy_rnn(), maps=FlatMaps(),
                      cycles=["case-study", "whtc", "ftp"], ftp_path=tmp_path / "missing.csv", progress=False,
                      print_fn=printed.append, figures=True)
    text = "\n".join(printed)
    for t in ("Table I", "Table II", "Table III", "Table IV"):
        assert t in text
    assert "FTP skipped" in text and "ftp_hd.csv" in text
    out = tmp_path / "out"
    rep = (out / "report.md").read_text()
    assert "Comparison with the paper" in rep and "holds" in rep
    assert (out / "case-study_emissions.png").is_file() and (out / "whtc_EMPC-B_inputs.png").is_file()
    tab = json.loads((out / "tables.json").read_text())
    assert set(tab["runs"]) == {f"{c}/{s}" for c in ("case-study", "whtc") for s in ("baseline", "A", "B", "C", "D")}
    assert (out / "runs" / "whtc_B.parquet").is_file() and (out / "runs" / "whtc_B.json").is_file()
    # the soot limit was re-derived from the WHTC baseline (5.22 % exceedance)
    base_R = study.runs[("whtc", "baseline")].metrics.soot_above_limit_pct
    assert 0.0 <= base_R <= 12.0
    # the paper's numbers are printed beside ours in the report
    assert "↓ 12.921%" in rep
    assert any("B cuts cumulative NOx more than A" in line for line in comparison(study))
    # statuses of every EMPC run recorded, no NaN in the runs
    for (c, s), r in study.runs.items():
        assert np.all(np.isfinite(r.table[["nox_ppm", "soot_pct", "p_im_adj_kpa", "chi_adj", "w_inj_mg"]].to_numpy()))
        if s != "baseline":
            assert r.stats["supervisor"].steps == len(r.table)


def test_run_case_metrics_move_with_eta():
    cyc = _tiny_cycle("case-study", 3.0)
    runner = rnn_surrogate_runner(toy_rnn())
    base = run_case(cyc, "baseline", model=toy_rnn(), maps=FlatMaps(), runner=runner)
    hi = run_case(cyc, "B", model=toy_rnn(), maps=FlatMaps(), runner=runner, eta=0.003)
    assert hi.metrics.cum_nox_g < base.metrics.cum_nox_g
    assert abs(hi.metrics.fuel_g / base.metrics.fuel_g - 1.0) < 0.1
    assert set(PAPER) == {"case-study", "ftp", "whtc"}
