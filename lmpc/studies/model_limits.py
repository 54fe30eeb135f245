r"""The limits of the model goals: how much of an error or a sign miss the data can resolve at all.

The checks of :mod:`lmpc.studies.diagnostics` compare the FNN and the RNN with the truth (EM-1, the generator of
the **ASSUMED** dyno data).  Where they miss a goal, the functions here measure the limit that the data
themselves set, on the same rows and moves:

* :func:`training_data` -- regenerates the FNN's training table with the generator and seed of the shipped
  pipeline (:func:`lmpc.data.generate.generate_dyno`, :func:`lmpc.training.fnn.split_fnn`); the generated frames
  carry the noise-free engine-out emissions ``nox_ppm_true`` / ``soot_pct_true`` of every row, and
  ``clean=True`` also generates the same data without measurement noise (same seed, same states).
* :func:`fnn_noise_floor` -- on the held-out test rows: the MAE of the recorded (noisy, time-aligned) targets
  against the noise-free truth (the **noise floor**: no model fitted to these targets is scored below it on
  average by more than it), the FNN's MAE against the targets (the reported figure) and against the truth,
  with ``clean`` the FNN on noise-free inputs and the alignment residual without noise; and the **coverage**
  of the test rows by the training rows (nearest-neighbour distance in the FNN's standardised inputs) next to
  the FNN's MAE on the random held-out validation rows.
* :func:`sign_agreement_split` -- splits the off-map FNN/EM-1 sign agreement
  (:func:`~lmpc.studies.diagnostics.fnn_sign_agreement`) into moves whose EM-1 response is above the
  resolution of the steady-state data (``k`` standard deviations of the difference of two recorded steady points,
  :class:`lmpc.data.generate.NoiseModel`) and moves below it.
* :func:`rnn_sign_informative` -- the same for the RNN sign test
  (:func:`~lmpc.studies.diagnostics.rnn_sign_agreement`): per lever/excerpt pair and output, the plant's change
  in units of the transient noise floor, the failing pairs, and the agreement on the informative ones.
* :func:`rich_band_coverage` -- how many training rows the FNN had at :math:`\lambda_O` below a bound (the rich
  band of the closed-loop soot comparison), the steady points the merge rule removed there, the FNN's fit on
  them, and how far the closed loop's rich samples lie from any training row.
* :func:`fnn_learning_curve` -- the FNN trained on the same pipeline's data plus the dyno data of further
  generator seeds, with the same hyper-parameters and gradient samples, scored on the same test rows: does more
  data of the same design close the gap to the paper's MAE, and how far do the test rows then lie from the
  training rows.

Everything is deterministic (the generator's seeds); the functions return JSON-ready dicts.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from ..errors import ConfigurationError

__all__ = ["OUTPUTS", "training_data", "fnn_noise_floor", "sign_agreement_split", "rnn_sign_informative",
           "rich_band_coverage", "nn_distance", "fnn_learning_curve", "plot_learning_curve"]

#: the emission outputs (dyno column names)
OUTPUTS: tuple[str, ...] = ("nox_ppm", "soot_pct")


def _mae(a, b) -> float:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return float(np.mean(np.abs(a - b))) if a.size else float("nan")


def training_data(dyno=None, fnn_config=None, *, clean: bool = False) -> dict[str, Any]:
    """Regenerate the FNN's training table and its split (see the module docstring).

    Parameters
    ----------
    dyno : lmpc.data.generate.DynoConfig, optional
        Default ``DynoConfig(progress=False)``: the configuration and seed of the shipped models' data.
    fnn_config : lmpc.training.fnn.FNNTrainConfig, optional
        Its ``seed``, ``test_fraction``, ``val_fraction``, ``transient_split`` and ``soot_max_steady`` give the split;
        default ``FNNTrainConfig()`` (the shipped FNN's).
    clean : bool
        Also generate the same data without measurement noise (the same states; about twice the time).

    Returns
    -------
    dict
        ``data`` (the validated merged table as :func:`~lmpc.training.fnn.train_fnn` splits it, with the truth
        columns), ``split`` (:class:`~lmpc.training.fnn.FNNSplit`), ``steady`` and ``transient`` (the generated
        frames before the merge rule), ``soot_max_steady``; with ``clean`` also ``clean`` (``{"steady",
        "transient"}`` without noise).
    """
    from dataclasses import replace

    from ..data.generate import DynoConfig, NoiseModel, generate_dyno
    from ..data.schema import validate_dyno
    from ..training.fnn import FNNTrainConfig, split_fnn

    cfg = dyno if dyno is not None else DynoConfig(progress=False)
    fc = fnn_config if fnn_config is not None else FNNTrainConfig()
    ds = generate_dyno(cfg)
    df = validate_dyno(ds.merged, source="training_data", require="fnn")
    if fc.soot_max_steady is not None:                      # as train_fnn does
        keep = ~((df["kind"] == "steady") & (df["soot_pct"] > fc.soot_max_steady))
        df = df[keep].reset_index(drop=True)
    out: dict[str, Any] = {"data": df, "split": split_fnn(df, fc), "steady": ds.steady, "transient": ds.transient,
                           "soot_max_steady": fc.soot_max_steady}
    if clean:
        c = generate_dyno(replace(cfg, noise=NoiseModel(enabled=False)))
        out["clean"] = {"steady": c.steady, "transient": c.transient}
    return out


def nn_distance(Z_ref: np.ndarray, Z: np.ndarray, *, exclude_self: bool = False) -> np.ndarray:
    """Euclidean distance of every row of ``Z`` to its nearest row of ``Z_ref`` (``exclude_self``: the second nearest)."""
    from scipy.spatial import cKDTree

    Z_ref, Z = np.asarray(Z_ref, dtype=float), np.asarray(Z, dtype=float)
    if Z_ref.ndim != 2 or Z.ndim != 2 or Z_ref.shape[1] != Z.shape[1]:
        raise ConfigurationError(f"nn_distance: expected two 2-D arrays with the same columns, got {Z_ref.shape} "
                                 f"and {Z.shape}")
    if Z.shape[0] == 0:
        return np.empty(0)
    if Z_ref.shape[0] < (2 if exclude_self else 1):
        raise ConfigurationError("nn_distance: not enough reference rows")
    d, _ = cKDTree(Z_ref).query(Z, k=2 if exclude_self else 1)
    return d[:, 1] if exclude_self else d


def _standardise(df, train_rows):
    from ..data.schema import FNN_INPUTS

    X = df[list(FNN_INPUTS)].to_numpy(dtype=float)
    mu, sd = X[train_rows].mean(axis=0), X[train_rows].std(axis=0)
    sd = np.where(sd > 1e-9 * np.maximum(1.0, np.abs(mu)), sd, 1.0)
    return (X - mu) / sd, mu, sd


def _rows_of(frame, kind: str, times: np.ndarray):
    """Rows of a generated frame (steady or transient) at the given ``time_s`` (the row key of the merged table)."""
    t = np.round(frame["time_s"].to_numpy(dtype=float), 6)
    pos = {v: i for i, v in enumerate(t.tolist())}
    idx = [pos.get(v) for v in np.round(times, 6).tolist()]
    if any(i is None for i in idx):
        raise ConfigurationError(f"fnn_noise_floor: the {kind} frame lacks some of the test rows' time_s")
    return frame.iloc[np.asarray(idx, dtype=int)]


def fnn_noise_floor(fnn, data: Mapping[str, Any], *, heldout=None, paper: Mapping[str, float] | None = None,
                    coverage: bool = True) -> dict[str, Any]:
    """Measure the noise floor of the FNN's held-out test rows and the FNN's error against the truth.

    Parameters
    ----------
    fnn : the FNN (``predict(V)`` on the 10 dyno inputs).
    data : dict from :func:`training_data` (``data`` with the columns ``nox_ppm_true`` / ``soot_pct_true``,
        ``split``; optional ``clean``).
    heldout : DataFrame, optional
        The models' ``heldout/fnn_test.parquet``; the regenerated test rows are compared with it
        (``heldout_max_abs_diff``; 0 means the figures are for exactly the rows the report scores).
    paper : mapping, optional
        The paper's MAE per ``fnn_mae_<output>_<kind>`` (default :data:`lmpc.studies.models_report.PAPER`).

    Returns
    -------
    dict
        ``by_kind``: ``{kind: {output: {"noise_floor_mae", "fnn_mae", "fnn_mae_vs_truth", "paper",
        "floor_below_paper", ...}}}`` (with clean data also ``alignment_residual_mae``,
        ``fnn_mae_vs_truth_clean_inputs``, ``fnn_input_noise_mae``; transient also ``raw_analyser_mae``),
        ``rows`` per kind, ``heldout_max_abs_diff``, and with ``coverage`` the ``coverage`` per kind
        (median / 90th-percentile nearest-neighbour distance of the test and validation rows to the training rows,
        leave-one-out for the training rows, standardised inputs; the FNN's MAE on the validation rows).
    """
    from ..data.schema import FNN_INPUTS, FNN_OUTPUTS

    if paper is None:
        from .models_report import PAPER

        paper = PAPER
    df, split = data["data"], data["split"]
    for o in OUTPUTS:
        if f"{o}_true" not in df.columns:
            raise ConfigurationError(f"fnn_noise_floor: the data have no '{o}_true' column (the noise-free truth); "
                                     "use generated data (training_data)")
    kinds = df["kind"].astype(str).to_numpy()
    X = df[list(FNN_INPUTS)].to_numpy(dtype=float)
    P = np.asarray(fnn.predict(X), dtype=float)
    out: dict[str, Any] = {"by_kind": {}, "rows": {}}
    Z = None
    if coverage:
        Z, _, _ = _standardise(df, split.train)
        out["coverage"] = {}
    clean = data.get("clean")
    for kind in ("transient", "steady"):
        r = split.test[kinds[split.test] == kind]
        out["rows"][kind] = int(r.size)
        if r.size == 0:
            continue
        T = df.iloc[r]
        Pc = None
        C = None
        if clean is not None:
            C = _rows_of(clean[kind], kind, T["time_s"].to_numpy(dtype=float))
            Pc = np.asarray(fnn.predict(C[list(FNN_INPUTS)].to_numpy(dtype=float)), dtype=float)
        res: dict[str, Any] = {}
        for j, o in enumerate(OUTPUTS):
            truth = T[f"{o}_true"].to_numpy(dtype=float)
            meas = T[o].to_numpy(dtype=float)
            floor = _mae(meas, truth)
            pk = paper.get(f"fnn_mae_{o}_{kind}", float("nan"))
            row = {"noise_floor_mae": floor, "fnn_mae": _mae(P[r, j], meas), "fnn_mae_vs_truth": _mae(P[r, j], truth),
                   "paper": pk, "floor_below_paper": bool(floor < pk) if math.isfinite(pk) else None,
                   "truth_mean": float(truth.mean())}
            if f"{o}_analyser" in T.columns and np.all(np.isfinite(T[f"{o}_analyser"].to_numpy(dtype=float))):
                row["raw_analyser_mae"] = _mae(T[f"{o}_analyser"], truth)
            if C is not None and Pc is not None:
                row["alignment_residual_mae"] = _mae(C[o], truth)
                row["fnn_mae_vs_truth_clean_inputs"] = _mae(Pc[:, j], truth)
                row["fnn_input_noise_mae"] = _mae(P[r, j], Pc[:, j])
            res[o] = row
        out["by_kind"][kind] = res
        if Z is not None:
            tr = split.train
            v = split.val[kinds[split.val] == kind]
            t_k = tr[kinds[tr] == kind]
            d_test = nn_distance(Z[tr], Z[r])
            d_val = nn_distance(Z[tr], Z[v]) if v.size else np.empty(0)
            d_tr = nn_distance(Z[tr], Z[t_k], exclude_self=True) if t_k.size > 1 else np.empty(0)

            def q(d, p):
                return float(np.percentile(d, p)) if d.size else float("nan")

            Y = df[list(FNN_OUTPUTS)].to_numpy(dtype=float)
            out["coverage"][kind] = {
                "nn_distance_median": {"test": q(d_test, 50), "val": q(d_val, 50), "train": q(d_tr, 50)},
                "nn_distance_p90": {"test": q(d_test, 90), "val": q(d_val, 90), "train": q(d_tr, 90)},
                "fnn_mae_val": {o: _mae(P[v, j], Y[v, j]) for j, o in enumerate(OUTPUTS)},
                "fnn_mae_train": {o: _mae(P[t_k, j], Y[t_k, j]) for j, o in enumerate(OUTPUTS)},
                "rows": {"test": int(r.size), "val": int(v.size), "train": int(t_k.size)}}
    if heldout is not None:
        cols = ["time_s", *FNN_INPUTS, *FNN_OUTPUTS]
        A = df.iloc[split.test][cols].to_numpy(dtype=float)
        B = heldout[cols].to_numpy(dtype=float)
        out["heldout_max_abs_diff"] = float(np.max(np.abs(A - B))) if A.shape == B.shape else float("inf")
    return out


# ---------------------------------------------------------------------------------------------------------
# sign agreement, split by the resolution of the data
# ---------------------------------------------------------------------------------------------------------
def _sigma(noise, name: str, v: np.ndarray, scale: float) -> np.ndarray:
    a, r = noise.levels.get(name, (0.0, 0.0))
    return scale * (a + r * np.abs(v)) if noise.enabled else np.zeros_like(v)


def _count(dT, dF, m) -> dict[str, Any]:
    n = int(m.sum())
    agree = int(np.sum(np.sign(dT[m]) == np.sign(dF[m])))
    return {"n": n, "agree": agree, "fraction": agree / n if n else float("nan")}


def sign_agreement_split(grid_result: Mapping[str, Any], *, noise=None, k: float = 2.0,
                         model_mae: Mapping[str, float] | None = None) -> dict[str, Any]:
    """Split the off-map sign agreement by the data's resolution of each move (module docstring).

    ``grid_result``: :func:`~lmpc.studies.diagnostics.fnn_sign_agreement` run with ``details=True``.  A move
    (two grid neighbours along EGR or VGT) is *counted* as there (``|Delta EM-1| > tol``); it is **informative**
    when ``|Delta EM-1| > k * sqrt(s_1^2 + s_2^2)``, ``s_i`` the standard deviation of a recorded steady point
    at the two EM-1 values (``noise``, default :class:`lmpc.data.generate.NoiseModel`, times its ``steady_scale``),
    i.e. when two steady-state measurements would resolve the change.  ``model_mae`` (per output, e.g. the FNN's
    steady test MAE against the truth) adds the count of informative disagreements whose ``|Delta EM-1|`` is below it.

    Returns
    -------
    dict
        ``all`` (the headline count, as ``fnn_sign_agreement``), ``informative`` and ``below_resolution``
        (``{"n", "agree", "fraction"}``), the same per ``<lever>_<output>`` under ``by_move``,
        ``disagreements`` and ``disagreements_below_resolution``, ``k``; with ``model_mae`` also
        ``informative_disagreements_below_model_mae``.
    """
    if "grid" not in grid_result:
        raise ConfigurationError("sign_agreement_split: run fnn_sign_agreement(..., details=True) (no 'grid')")
    if not (math.isfinite(k) and k >= 0):
        raise ConfigurationError(f"sign_agreement_split: k must be >= 0, got {k!r}")
    if noise is None:
        from ..data.generate import NoiseModel

        noise = NoiseModel()
    tol = {"nox_ppm": float(grid_result["tol_nox_ppm"]), "soot_pct": float(grid_result["tol_soot_pct"])}
    acc: dict[str, list[np.ndarray]] = {}
    for g in grid_result["grid"]:
        for o in OUTPUTS:
            T = np.asarray(g[f"em1_{o}"], dtype=float)
            F = np.asarray(g[f"fnn_{o}"], dtype=float)
            s = _sigma(noise, o, T, float(noise.steady_scale))
            for lever, axis in (("egr", 0), ("vgt", 1)):
                dT, dF = np.diff(T, axis=axis), np.diff(F, axis=axis)
                s1 = np.take(s, range(T.shape[axis] - 1), axis=axis)
                s2 = np.take(s, range(1, T.shape[axis]), axis=axis)
                res = k * np.sqrt(s1 ** 2 + s2 ** 2)
                ok = np.isfinite(dT) & np.isfinite(dF)
                key = f"{lever}_{o.split('_')[0]}"
                acc.setdefault(key, []).append(np.stack([dT[ok], dF[ok], res[ok], np.full(ok.sum(), tol[o])]))
    by_move: dict[str, Any] = {}
    tot = {"all": [0, 0], "informative": [0, 0], "below_resolution": [0, 0]}
    small = 0
    out_of = {"nox": "nox_ppm", "soot": "soot_pct"}
    for key, parts in acc.items():
        dT, dF, res, tl = np.concatenate(parts, axis=1)
        counted = np.abs(dT) > tl
        inf = counted & (np.abs(dT) > res)
        below = counted & ~inf
        row: dict[str, Any] = {"all": _count(dT, dF, counted), "informative": _count(dT, dF, inf),
               "below_resolution": _count(dT, dF, below),
               "median_abs_em1_change_disagreeing": float(np.median(np.abs(dT[counted & (np.sign(dT) != np.sign(dF))])))
               if np.any(counted & (np.sign(dT) != np.sign(dF))) else float("nan"),
               "median_resolution": float(np.median(res[counted])) if counted.any() else float("nan")}
        if model_mae is not None and out_of[key.split("_")[1]] in model_mae:
            miss = inf & (np.sign(dT) != np.sign(dF))
            n_small = int(np.sum(miss & (np.abs(dT) < float(model_mae[out_of[key.split("_")[1]]]))))
            row["informative_disagreements_below_model_mae"] = n_small
            small += n_small
        by_move[key] = row
        for name in tot:
            tot[name][0] += row[name]["n"]
            tot[name][1] += row[name]["agree"]
    out: dict[str, Any] = {name: {"n": n, "agree": a, "fraction": a / n if n else float("nan")}
                           for name, (n, a) in tot.items()}
    out.update(by_move=by_move, k=float(k), steady_scale=float(noise.steady_scale),
               disagreements=tot["all"][0] - tot["all"][1],
               disagreements_below_resolution=tot["below_resolution"][0] - tot["below_resolution"][1])
    if model_mae is not None:
        out["informative_disagreements_below_model_mae"] = small
        out["model_mae"] = {o: float(v) for o, v in model_mae.items()}
    return out


def rnn_sign_informative(rnn_result: Mapping[str, Any], floor: Mapping[str, float], *,
                         model_error: Mapping[str, float] | None = None) -> dict[str, Any]:
    """Split the RNN sign test by how far the plant's change is above the noise floor (module docstring).

    ``rnn_result``: :func:`~lmpc.studies.diagnostics.rnn_sign_agreement`.  ``floor``: per output the resolution
    [ppm, %] -- the transient noise floor of :func:`fnn_noise_floor` (MAE of the recorded targets against the truth).
    A (pair, output) is informative when ``|plant change| > floor[output]``; ``model_error`` (e.g. the RNN's
    held-out MAE against the FNN) adds the change in units of it.

    Returns
    -------
    dict
        ``entries`` (per pair and output: excerpt, lever, plant and RNN change, ``above_floor`` = ``|plant
        change| / floor``, agree), ``failing`` (the disagreeing entries), ``informative`` (``{"n", "agree",
        "fraction"}`` over the informative entries), ``pairs_informative`` (pairs whose outputs are all
        informative and agree / of those pairs), ``floor``.  Levers in ``+``/``-`` couples (``"chi +0.1"``,
        ``"chi -0.1"``) get ``even_response``: the plant's change has the same sign for both directions (a response
        even in the lever, which a model whose response is monotone in the lever matches for at most one of the two);
        ``failing_even_response`` and ``failing_below_floor`` count the failing entries of each kind, and
        ``informative_odd`` is the agreement on the informative entries without an even response.
    """
    pairs = rnn_result.get("pairs")
    if not pairs:
        raise ConfigurationError("rnn_sign_informative: rnn_result has no 'pairs' (run rnn_sign_agreement)")
    import re

    # levers in +/- couples ("chi +0.1" / "chi -0.1"): is the plant's change of the same sign for both directions?
    change = {(tuple(p["excerpt"]), p["lever"], o): p[o]["plant_change"] for p in pairs for o in p
              if isinstance(p[o], dict) and "plant_change" in p[o]}

    def partner(lever: str) -> str | None:
        m = re.fullmatch(r"(.*\S)\s*([+-])(\d.*)", lever)
        return None if m is None else f"{m.group(1)} {'-' if m.group(2) == '+' else '+'}{m.group(3)}"

    entries, failing = [], []
    n_inf = a_inf = 0
    pair_inf = pair_agree = 0
    for p in pairs:
        outs = [o for o in p if isinstance(p[o], dict) and "plant_change" in p[o]]
        all_inf = True
        for o in outs:
            if o not in floor or not floor[o] > 0:
                raise ConfigurationError(f"rnn_sign_informative: floor needs a positive value for {o!r}, got "
                                         f"{floor.get(o)!r}")
            d = p[o]
            e = {"excerpt": list(p["excerpt"]), "lever": p["lever"], "output": o, "plant_change": d["plant_change"],
                 "rnn_change": d["rnn_change"], "above_floor": abs(d["plant_change"]) / float(floor[o]),
                 "agree": bool(d["agree"])}
            if model_error and o in model_error and model_error[o] > 0:
                e["above_model_error"] = abs(d["plant_change"]) / float(model_error[o])
            inf = e["above_floor"] > 1.0
            e["informative"] = inf
            other = change.get((tuple(p["excerpt"]), partner(p["lever"]), o)) if partner(p["lever"]) else None
            e["even_response"] = None if other is None else bool(np.sign(other) == np.sign(d["plant_change"]))
            all_inf = all_inf and inf
            if inf:
                n_inf += 1
                a_inf += int(e["agree"])
            entries.append(e)
            if not e["agree"]:
                failing.append(e)
        if all_inf:
            pair_inf += 1
            pair_agree += int(p["agree"])
    odd = [e for e in entries if e["informative"] and not e["even_response"]]
    n_odd, a_odd = len(odd), sum(e["agree"] for e in odd)
    return {"entries": entries, "failing": failing, "floor": {k: float(v) for k, v in floor.items()},
            "failing_even_response": sum(bool(e["even_response"]) for e in failing),
            "failing_below_floor": sum(not e["informative"] for e in failing),
            "informative_odd": {"n": n_odd, "agree": a_odd, "fraction": a_odd / n_odd if n_odd else float("nan")},
            "informative": {"n": n_inf, "agree": a_inf, "fraction": a_inf / n_inf if n_inf else float("nan")},
            "pairs_informative": {"n": pair_inf, "agree": pair_agree,
                                  "fraction": pair_agree / pair_inf if pair_inf else float("nan")},
            "n_pairs": len(pairs)}


# ---------------------------------------------------------------------------------------------------------
# coverage of the rich band
# ---------------------------------------------------------------------------------------------------------
def rich_band_coverage(data: Mapping[str, Any], *, fnn=None, signals: Mapping[str, Any] | None = None,
                       lambda_max: float = 1.2, lean_min: float = 2.0, min_fuel_mg: float = 5.0,
                       truth=None) -> dict[str, Any]:
    r"""How well the training data cover :math:`\lambda_O < ` ``lambda_max`` (module docstring).

    Parameters
    ----------
    data : dict from :func:`training_data` (``data`` with ``lambda_o``, ``split``; ``steady`` for the merge rule's
        count, ``soot_max_steady``).
    fnn : optional; adds the FNN's fit on the rich training rows (MAE, mean ratio to the recorded soot) and, with
        ``signals``, the FNN/EM-1 mean-soot ratio of the closed loop's rich samples nearer and farther than their
        median distance to the training rows, and within the 90th percentile of the rich training rows' own spacing;
        ``nearest_rich_training_offset`` is the median absolute standardised difference per input between a rich
        closed-loop sample and its nearest rich training row.
    signals : plant outputs along a closed loop (``closed_loop_trace(...)["signals"]``), optional; adds the
        closed loop's fuelled rich samples: count, share, EM-1 soot, and their nearest-neighbour distance to the
        training rows (standardised FNN inputs) against that of the lean (``lambda_O >= lean_min``) samples.

    Returns
    -------
    dict
        ``training`` (rich rows per kind, share of the training rows, soot mean / max), ``steady_set`` (rich
        points generated, dropped by the merge rule), optionally ``fnn_fit`` and ``closed_loop``.
    """
    from ..data.schema import FNN_INPUTS

    if not (math.isfinite(lambda_max) and lambda_max > 0):
        raise ConfigurationError(f"rich_band_coverage: lambda_max must be > 0, got {lambda_max!r}")
    df, split = data["data"], data["split"]
    if "lambda_o" not in df.columns:
        raise ConfigurationError("rich_band_coverage: the data have no 'lambda_o' column (use generated data)")
    lam = df["lambda_o"].to_numpy(dtype=float)
    kinds = df["kind"].astype(str).to_numpy()
    soot = df["soot_pct"].to_numpy(dtype=float)
    tr = split.train
    rich_tr = tr[lam[tr] < lambda_max]
    out: dict[str, Any] = {"lambda_max": float(lambda_max), "training": {
        "rows": int(rich_tr.size), "share": rich_tr.size / tr.size if tr.size else float("nan"),
        "by_kind": {kd: int(np.sum(kinds[rich_tr] == kd)) for kd in ("transient", "steady")},
        "soot_mean": float(soot[rich_tr].mean()) if rich_tr.size else float("nan"),
        "soot_max": float(soot[rich_tr].max()) if rich_tr.size else float("nan"),
        "train_rows": int(tr.size)}}
    st = data.get("steady")
    if st is not None and "lambda_o" in st.columns:
        lim = data.get("soot_max_steady")
        r = st["lambda_o"].to_numpy(dtype=float) < lambda_max
        s = st["soot_pct"].to_numpy(dtype=float)
        dropped = r & (s > lim) if lim is not None else np.zeros_like(r)
        out["steady_set"] = {"rich_points": int(r.sum()), "dropped_by_merge_rule": int(dropped.sum()),
                             "kept": int(r.sum() - dropped.sum()), "soot_max_steady": lim,
                             "soot_mean_rich": float(s[r].mean()) if r.any() else float("nan")}
    if fnn is not None and hasattr(fnn, "predict") and rich_tr.size:
        pred = np.clip(np.asarray(fnn.predict(df[list(FNN_INPUTS)].to_numpy(dtype=float)[rich_tr]), dtype=float)[:, 1],
                       0.0, None)
        out["fnn_fit"] = {"soot_mae": _mae(pred, soot[rich_tr]),
                          "mean_ratio": float(pred.mean() / soot[rich_tr].mean()) if soot[rich_tr].mean() > 0
                          else float("nan")}
    if signals is not None:
        from ..engine.hifi import evaluate_head, fnn_input_matrix

        if truth is None:
            from ..engine.emissions import EM1

            truth = EM1()
        lam_c = np.asarray(signals["lambda_O"], dtype=float)
        fu = np.asarray(signals["u_delta"], dtype=float) > min_fuel_mg
        rich, lean = fu & (lam_c < lambda_max), fu & (lam_c >= lean_min)
        em1 = np.clip(np.asarray(evaluate_head(truth, signals)["soot_pct"], dtype=float), 0.0, None)
        Z, mu, sd = _standardise(df, tr)
        Zc = (fnn_input_matrix(signals) - mu) / sd
        d_rich = nn_distance(Z[tr], Zc[rich]) if rich.any() else np.empty(0)
        d_lean = nn_distance(Z[tr], Zc[lean]) if lean.any() else np.empty(0)
        # the same distances restricted to the rich training rows: how far a rich closed-loop sample is from rich data
        d_rich_rich = nn_distance(Z[rich_tr], Zc[rich]) if rich.any() and rich_tr.size else np.empty(0)

        def med(d):
            return float(np.median(d)) if d.size else float("nan")

        offset = {}
        if rich.any() and rich_tr.size:           # which inputs separate a rich sample from its nearest rich row
            from scipy.spatial import cKDTree

            _, j = cKDTree(Z[rich_tr]).query(Zc[rich])
            dz = np.median(np.abs(Zc[rich] - Z[rich_tr][j]), axis=0)
            offset = {name: float(v) for name, v in zip(FNN_INPUTS, dz)}

        ratio = {}
        if fnn is not None and d_rich.size:
            fs = np.clip(np.asarray(evaluate_head(fnn, signals)["soot_pct"], dtype=float), 0.0, None)[rich]
            es = em1[rich]
            spacing = (float(np.percentile(nn_distance(Z[rich_tr], Z[rich_tr], exclude_self=True), 90))
                       if rich_tr.size > 1 else float("nan"))

            def r_of(m):
                return {"n": int(m.sum()), "fnn_mean": float(fs[m].mean()) if m.any() else float("nan"),
                        "em1_mean": float(es[m].mean()) if m.any() else float("nan"),
                        "ratio": float(fs[m].mean() / es[m].mean()) if m.any() and es[m].mean() > 0 else float("nan")}

            half = float(np.median(d_rich))
            ratio = {"all": r_of(np.ones(d_rich.size, dtype=bool)), "near_half": r_of(d_rich <= half),
                     "far_half": r_of(d_rich > half), "split_distance": half,
                     "within_training_spacing": r_of(d_rich <= spacing) if math.isfinite(spacing) else None,
                     "training_spacing_p90": spacing}
        out["closed_loop"] = {
            "fnn_em1_ratio_by_distance": ratio,
            "rich_samples": int(rich.sum()), "fuelled_samples": int(fu.sum()),
            "share": float(rich.sum() / fu.sum()) if fu.any() else float("nan"),
            "em1_soot_mean": float(em1[rich].mean()) if rich.any() else float("nan"),
            "em1_soot_above_20pct": float(np.mean(em1[rich] > 20.0)) if rich.any() else float("nan"),
            "nn_distance_median": {"rich": med(d_rich), "lean": med(d_lean), "rich_to_rich_training": med(d_rich_rich)},
            "training_rows_per_rich_sample": rich_tr.size / rich.sum() if rich.any() else float("nan"),
            "nearest_rich_training_offset": offset}
    return out


# ---------------------------------------------------------------------------------------------------------
# learning curve: the same held-out rows, more training data
# ---------------------------------------------------------------------------------------------------------
def _hyper(fnn, fnn_config) -> tuple[float, float]:
    """Return the momentum and learning rate to keep: ``fnn``'s chosen ones (its manifest), else ``fnn_config``'s."""
    if fnn is not None:
        cfg = ((getattr(fnn, "info", None) or {}).get("training") or {}).get("config") or {}
        if "chosen_momentum" in cfg and "chosen_lr" in cfg:
            return float(cfg["chosen_momentum"]), float(cfg["chosen_lr"])
        raise ConfigurationError("fnn_learning_curve: the FNN's manifest has no training.config.chosen_momentum/"
                                 "chosen_lr; pass fnn=None and set momentum / lr in fnn_config")
    return float(fnn_config.momentum), float(fnn_config.lr)


def fnn_learning_curve(extra_seeds=(1, 2), *, data: Mapping[str, Any] | None = None, dyno=None, fnn_config=None,
                       fnn=None, sign: bool = True, progress: bool = True) -> dict[str, Any]:
    """Train the FNN on more generated dyno data and score it on the same held-out rows.

    Point 0 trains on the training rows of ``data`` (:func:`training_data`: the shipped pipeline's table and
    split); point ``i`` adds every row of the dyno data generated with seeds ``extra_seeds[:i]`` (the same
    generator configuration ``dyno``, so the same design at other random draws).  The validation and test rows
    stay those of ``data`` at every point.  Every point uses the same hyper-parameters (``fnn``'s chosen
    momentum and learning rate when given, e.g. the shipped FNN, else ``fnn_config``'s; no grid search) and the
    same number of gradient samples: ``epochs`` and ``lr_step_epochs`` scaled by the ratio of training rows,
    so a point differs from the previous one in its data only.  At point 0 with the shipped FNN's
    hyper-parameters this is the shipped FNN's own final training (same seed, same rows, same epochs).

    ``coverage`` is the median nearest-neighbour distance of the test rows to the training rows in inputs
    standardised by point 0's training rows (one scale for all points, so it can only fall as rows are
    added).  ``sign``: also the off-map FNN/EM-1 sign agreement of each point's FNN
    (:func:`~lmpc.studies.diagnostics.fnn_sign_agreement`).

    Returns
    -------
    dict
        ``points``: per point ``extra_seeds``, ``train_rows``, ``epochs``, ``lr_step_epochs``, ``mae``
        (``fnn_mae_<output>_<kind>`` on the test rows, and the validation MAE), ``coverage`` per kind,
        ``train_time_s``, with ``sign`` also ``sign_agreement``; ``momentum``, ``lr``, ``paper`` (the paper's test
        MAE).
    """
    from dataclasses import replace

    import pandas as pd
    from tqdm.auto import tqdm

    from ..data.generate import DynoConfig, generate_dyno
    from ..data.schema import FNN_INPUTS, validate_dyno
    from ..training.fnn import FNNSplit, FNNTrainConfig, train_fnn
    from .diagnostics import fnn_sign_agreement
    from .models_report import PAPER

    seeds = [int(s) for s in extra_seeds]
    cfg = dyno if dyno is not None else DynoConfig(progress=False)
    fc = fnn_config if fnn_config is not None else FNNTrainConfig(progress=False)
    if cfg.seed in seeds or len(set(seeds)) != len(seeds):
        raise ConfigurationError(f"fnn_learning_curve: extra_seeds must be distinct and differ from the base data's "
                                 f"seed {cfg.seed}, got {seeds}")
    base = data if data is not None else training_data(cfg, fc)
    momentum, lr = _hyper(fnn, fc)
    df0, sp0 = base["data"], base["split"]          # (training_data already applied the merge rule)
    kinds0 = df0["kind"].astype(str)
    frames = [df0.assign(segment="seed" + str(cfg.seed) + "-" + kinds0)]
    _, mu, sd = _standardise(df0, sp0.train)
    Z_test = {k: (df0.iloc[r][list(FNN_INPUTS)].to_numpy(dtype=float) - mu) / sd
              for k in ("transient", "steady") if (r := sp0.test[kinds0.to_numpy()[sp0.test] == k]).size}
    points: list[dict[str, Any]] = []
    for i in tqdm(range(len(seeds) + 1), desc="FNN learning curve", disable=not progress):
        if i:
            ds = generate_dyno(replace(cfg, seed=seeds[i - 1], progress=False))
            d = validate_dyno(ds.merged, source=f"fnn_learning_curve(seed {seeds[i - 1]})", require="fnn")
            if fc.soot_max_steady is not None:             # the merge rule, as train_fnn applies it
                d = d[~((d["kind"] == "steady") & (d["soot_pct"] > fc.soot_max_steady))]
            frames.append(d.assign(segment=f"seed{seeds[i - 1]}-" + d["kind"].astype(str)))
        df = pd.concat(frames, ignore_index=True)
        train = np.concatenate([sp0.train, np.arange(len(df0), len(df))])
        ratio = sp0.train.size / train.size
        epochs = max(1, int(round(fc.epochs * ratio)))
        step = max(1, int(round(fc.lr_step_epochs * ratio)))
        res = train_fnn(df, replace(fc, grid=False, momentum=momentum, lr=lr, epochs=epochs, lr_step_epochs=step,
                                    eval_every=min(fc.eval_every, epochs), progress=False),
                        split=FNNSplit(train=train, val=sp0.val, test=sp0.test))
        Z_train = (df[list(FNN_INPUTS)].to_numpy(dtype=float)[train] - mu) / sd
        points.append({"extra_seeds": seeds[:i], "train_rows": int(train.size), "epochs": epochs,
                       "lr_step_epochs": step, "train_time_s": float(res.train_time_s),
                       "mae": {k: float(v) for k, v in res.metrics.items() if k.startswith(("fnn_mae_", "fnn_val_mae_"))},
                       "coverage": {k: float(np.median(nn_distance(Z_train, Z))) for k, Z in Z_test.items()}})
        if sign:
            points[-1]["sign_agreement"] = float(fnn_sign_agreement(res.model)["fraction"])
    return {"points": points, "momentum": momentum, "lr": lr, "base_seed": int(cfg.seed),
            "paper": {k: float(v) for k, v in PAPER.items() if k.startswith("fnn_mae_")}}


def plot_learning_curve(result: Mapping[str, Any], path=None):
    """Plot the test MAE of :func:`fnn_learning_curve` against the training rows, with the paper's MAE; return the figure."""
    from .plots import pyplot, save_figure

    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    n = [p["train_rows"] for p in result["points"]]
    for ax, o, unit in zip(axes, OUTPUTS, ("ppm", "%")):
        for kind, colour in (("transient", "C0"), ("steady", "C1")):
            key = f"fnn_mae_{o}_{kind}"
            ax.plot(n, [p["mae"].get(key, float("nan")) for p in result["points"]], "o-", color=colour, label=kind)
            pk = result["paper"].get(key)
            if pk is not None:
                ax.axhline(pk, color=colour, ls="--", lw=1, label=f"paper, {kind}")
        ax.set_xlabel("training rows")
        ax.set_ylabel(f"test MAE {o} [{unit}]")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("FNN test MAE with more generated dyno data (same test rows, same gradient samples)", fontsize=9)
    fig.tight_layout()
    if path is not None:
        save_figure(fig, path)
    return fig
