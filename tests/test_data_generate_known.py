"""Same seed, same data across the split of ``lmpc/data/generate`` into one module per generator.

The numbers below were recorded with the pre-split single module (commit ef0a010, ``lmpc/data/generate.py``)
on tiny seeded configurations: row counts, column order, column sums and a few samples of each generator
(steady-state mapping, transient dyno recording, RNN traces in the three modes).  The emission head of the
RNN traces is EM-1 (deterministic; the shipped FNN could be retrained).  Known answers, not a regenerated
fixture: a change of any generator's numbers fails here.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from lmpc.data.generate import (
    RNNDataConfig,
    SteadyConfig,
    TransientConfig,
    default_calibration,
    generate_rnn_traces,
    generate_steady,
    generate_transient,
)

#: relative tolerance of the known answers (the generators are deterministic; this only absorbs the last bits
#: of floating point that another BLAS/libm may give)
RTOL = 1e-9
#: rows whose samples are recorded (steady, transient, RNN trace 1)
ROWS = {"steady": [0, 3, 5], "transient": [0, 30, 60], "rnn": [0, 20, 40]}
RNN_KW = dict(cycles=("whtc",), n_extra=1, extra_duration_s=4.0, max_duration_s=4.0, seed=11)

KNOWN: dict[str, Any] = {
    "steady": {
        "n": 6,
        "columns": "time_s,kind,p_rail_bar,soi_deg,u_delta_mg,torque_nm,speed_rpm,p_im_kpa,p_em_kpa,maf_kgh,egr_pos_pct,vgt_pos_pct,nox_ppm,soot_pct,chi_egr,w_inj_mg,lambda_o,dp_rail_bar,dsoi_deg,group,nox_ppm_true,soot_pct_true,segment",
        "sums": {"speed_rpm": 10029.99436957861, "u_delta_mg": 946.2209503955033, "egr_pos_pct": 308.9113226019858, "vgt_pos_pct": 328.8615001642037, "p_im_kpa": 1356.0123348994666, "nox_ppm": 2596.8188210258495, "soot_pct": 14.218280925808005},
        "values": {"speed_rpm": [833.4896571445854, 1840.138307323238, 1838.6766899750942], "u_delta_mg": [230.64073322480453, 143.585609547657, 143.72534219215893], "egr_pos_pct": [1.7048807527637841, 89.32142479962086, 27.71067912934897]},
    },
    "transient": {
        "n": 61,
        "columns": "time_s,kind,p_rail_bar,soi_deg,u_delta_mg,torque_nm,speed_rpm,p_im_kpa,p_em_kpa,maf_kgh,egr_pos_pct,vgt_pos_pct,chi_egr,nox_ppm,soot_pct,nox_ppm_true,soot_pct_true,p_im_trg_kpa,chi_egr_trg,w_dem_mg,lambda_o,w_inj_mg,segment,nox_ppm_analyser,soot_pct_analyser",
        "sums": {"speed_rpm": 92936.11750367486, "u_delta_mg": 7145.904496393364, "egr_pos_pct": 4698.6734573033755, "p_im_kpa": 12583.801979372787, "chi_egr": 11.912824310773297, "nox_ppm": 12121.729668986607, "soot_pct": 20.684022375098877},
        "values": {"speed_rpm": [1853.5221851675462, 1611.8908772907992, 863.0728103160095], "u_delta_mg": [117.78024166888615, 120.1591298959849, 112.37194970271243], "egr_pos_pct": [76.71950958402915, 76.45780723388891, 80.04774092096629]},
    },
    "actuator_excited": [
        {
            "n": 41,
            "columns": "time_s,kind,segment,trace,p_rail_bar,soi_deg,u_delta_mg,torque_nm,speed_rpm,p_im_kpa,p_em_kpa,maf_kgh,egr_pos_pct,vgt_pos_pct,chi_egr,w_inj_mg,nox_ppm,soot_pct,p_im_trg_kpa,chi_egr_trg,u_egr_cmd,u_vgt_cmd,egr_offset_pct,vgt_offset_pct,fuel_factor",
            "sums": {"p_im_kpa": 4161.290887177481, "chi_egr": 4.154797537902063, "nox_ppm": 1197.2586756149033, "soot_pct": 0.5341865470406604, "w_inj_mg": 242.12348962359403, "u_egr_cmd": 1466.5694945189523, "u_vgt_cmd": 1825.183154363941},
        },
        {
            "n": 41,
            "columns": "time_s,kind,segment,trace,p_rail_bar,soi_deg,u_delta_mg,torque_nm,speed_rpm,p_im_kpa,p_em_kpa,maf_kgh,egr_pos_pct,vgt_pos_pct,chi_egr,w_inj_mg,nox_ppm,soot_pct,p_im_trg_kpa,chi_egr_trg,u_egr_cmd,u_vgt_cmd,egr_offset_pct,vgt_offset_pct,fuel_factor",
            "sums": {"p_im_kpa": 5932.36037952453, "chi_egr": 6.739893249430241, "nox_ppm": 11246.755209275441, "soot_pct": 31.574348387463523, "w_inj_mg": 3895.6004834907894, "u_egr_cmd": 3219.345656552794, "u_vgt_cmd": 1433.3282280682374},
            "values": {"p_im_kpa": [147.44039734662903, 144.83701635856286, 136.09263666554565], "chi_egr": [0.20818622655660815, 0.05579588341140782, 0.07565017204734592], "nox_ppm": [173.12022690239422, 391.0214783798224, 379.9925556247432]},
        },
    ],
    "map_driven": [
        {
            "n": 41,
            "columns": "time_s,kind,segment,trace,p_rail_bar,soi_deg,u_delta_mg,torque_nm,speed_rpm,p_im_kpa,p_em_kpa,maf_kgh,egr_pos_pct,vgt_pos_pct,chi_egr,w_inj_mg,nox_ppm,soot_pct,p_im_trg_kpa,chi_egr_trg,u_egr_cmd,u_vgt_cmd",
            "sums": {"p_im_kpa": 4158.973567119585, "chi_egr": 4.773702369725667, "nox_ppm": 1202.9040180075854, "soot_pct": 0.540195244151731, "w_inj_mg": 244.68571915632208, "u_egr_cmd": 2610.5087410960173, "u_vgt_cmd": 2083.472812036566},
        },
        {
            "n": 41,
            "columns": "time_s,kind,segment,trace,p_rail_bar,soi_deg,u_delta_mg,torque_nm,speed_rpm,p_im_kpa,p_em_kpa,maf_kgh,egr_pos_pct,vgt_pos_pct,chi_egr,w_inj_mg,nox_ppm,soot_pct,p_im_trg_kpa,chi_egr_trg,u_egr_cmd,u_vgt_cmd",
            "sums": {"p_im_kpa": 6085.044360861697, "chi_egr": 8.503590644135201, "nox_ppm": 7146.36416475099, "soot_pct": 31.735333280668765, "w_inj_mg": 3984.7506487465866, "u_egr_cmd": 2942.1906177518126, "u_vgt_cmd": 1152.2860900886342},
            "values": {"p_im_kpa": [148.415716118578, 148.415716118578, 148.415716118578], "chi_egr": [0.2074046498569561, 0.2074046498569561, 0.2074046498569561], "nox_ppm": [174.3015649939266, 174.3015649939266, 174.3015649939266]},
        },
    ],
    "closed_loop": [
        {
            "n": 41,
            "columns": "time_s,kind,segment,trace,p_rail_bar,soi_deg,u_delta_mg,torque_nm,speed_rpm,p_im_kpa,p_em_kpa,maf_kgh,egr_pos_pct,vgt_pos_pct,chi_egr,w_inj_mg,nox_ppm,soot_pct,p_im_trg_kpa,chi_egr_trg,u_egr_cmd,u_vgt_cmd,p_im_ref_kpa,chi_ref,fuel_factor,w_inj_trg_mg",
            "sums": {"p_im_kpa": 4162.240210397319, "chi_egr": 5.998616535139727, "nox_ppm": 1181.0256671345148, "soot_pct": 0.5391274801289536, "w_inj_mg": 244.34349704043723, "u_egr_cmd": 2869.416836957577, "u_vgt_cmd": 1697.8726367126249},
        },
        {
            "n": 41,
            "columns": "time_s,kind,segment,trace,p_rail_bar,soi_deg,u_delta_mg,torque_nm,speed_rpm,p_im_kpa,p_em_kpa,maf_kgh,egr_pos_pct,vgt_pos_pct,chi_egr,w_inj_mg,nox_ppm,soot_pct,p_im_trg_kpa,chi_egr_trg,u_egr_cmd,u_vgt_cmd,p_im_ref_kpa,chi_ref,fuel_factor,w_inj_trg_mg",
            "sums": {"p_im_kpa": 6206.871567524967, "chi_egr": 6.872280384475693, "nox_ppm": 9401.926699377116, "soot_pct": 15.665950658696083, "w_inj_mg": 3752.090805920025, "u_egr_cmd": 1094.6783006133433, "u_vgt_cmd": 1078.3856823089939},
            "values": {"p_im_kpa": [148.415716118578, 151.4771322002488, 155.47042156799498], "chi_egr": [0.2074046498569561, 0.14750101118858752, 0.20546616593953243], "nox_ppm": [174.3015649939266, 254.69773055750255, 177.40628931789803]},
        },
    ],
}


def _check(df, known: dict[str, Any], rows: list[int]) -> None:
    assert len(df) == known["n"]
    assert ",".join(df.columns) == known["columns"]
    for col, total in known["sums"].items():
        assert float(df[col].sum()) == pytest.approx(total, rel=RTOL), col
    for col, vals in known.get("values", {}).items():
        np.testing.assert_allclose(df[col].to_numpy()[rows], vals, rtol=RTOL, err_msg=col)


@pytest.fixture(scope="module")
def calib():
    return default_calibration()


def test_steady_mapping_set_is_unchanged(calib):
    df = generate_steady(SteadyConfig(n_points=6, smoke_candidates=2), seed=11, maps=calib[0], envelope=calib[1])
    _check(df, KNOWN["steady"], ROWS["steady"])


def test_transient_set_is_unchanged(calib):
    df = generate_transient(TransientConfig(duration_s=6.0), seed=11, maps=calib[0], envelope=calib[1])
    _check(df, KNOWN["transient"], ROWS["transient"])


@pytest.mark.parametrize("mode", ["actuator_excited", "map_driven"])
def test_open_loop_rnn_traces_are_unchanged(calib, mode):
    from lmpc.engine.emissions import EM1

    traces = generate_rnn_traces(EM1(), RNNDataConfig(mode=mode, **RNN_KW), maps=calib[0], envelope=calib[1])
    assert len(traces) == len(KNOWN[mode])
    for df, known in zip(traces, KNOWN[mode], strict=True):
        _check(df, known, ROWS["rnn"])


def test_closed_loop_rnn_traces_are_unchanged(calib, monkeypatch):
    """The closed-loop mode runs the airpath MPC (QP, OSQP) in the loop: it also pins that controller's moves, those
    of the paper's composition (``LMPC_AIRPATH_PRESET=paper``; the known values predate the fast default)."""
    from lmpc.engine.emissions import EM1

    monkeypatch.setenv("LMPC_AIRPATH_PRESET", "paper")

    traces = generate_rnn_traces(EM1(), RNNDataConfig(mode="closed_loop", **RNN_KW), maps=calib[0],
                                 envelope=calib[1])
    assert len(traces) == len(KNOWN["closed_loop"])
    for df, known in zip(traces, KNOWN["closed_loop"], strict=True):
        _check(df, known, ROWS["rnn"])
