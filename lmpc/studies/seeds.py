r"""``lmpc study seeds``: the closed-loop study (:func:`lmpc.studies.reproduce.reproduce`) once per trained model set.

Issue 11, item 5 asks that the paper's directions hold "for three seeds of the data and training pipeline".
A *model set* is a folder with ``fnn/`` and ``rnn/`` as written by ``lmpc models train --seed N --out DIR``
(the shipped set is ``lmpc/resources/models``, seed 0).  For each set this study

1. runs :func:`~lmpc.studies.reproduce.reproduce` into ``OUT/<label>/`` with the set's FNN as the plant's
   emission head and its RNN as the EMPC's model -- baseline and EMPC-A..D over the case study and the WHTC
   (``cycles``), with the options of a default ``lmpc reproduce`` (:func:`lmpc.case.reproduce_options`).
   During the run ``LMPC_HOME`` points at a temporary folder whose ``models`` links to the set, so every
   component that looks up "the shipped models" gets this set's networks (a user's ``$LMPC_HOME/cycles``
   stays in use); the soot limit is re-derived from this set's WHTC baseline, as ``lmpc reproduce`` does;
2. reads the run's ``tables.json`` into one row (:func:`seed_row`): cumulative NOx and fuel change against
   the baseline per cycle and scenario, peak soot and R(Soot > lim) per cycle and scenario, and the
   direction checks of the issue (:func:`directions`);
3. writes ``OUT/seeds.json`` (all rows and :func:`summarize` across them) atomically.

``collect`` (``lmpc study seeds --runs DIR ...``) builds the same table from finished ``lmpc reproduce``
folders without simulating (e.g. two seeds run in parallel into their own ``--out``, plus the full run of the
shipped models).

The directions (per cycle; the soot ones are required on every cycle except the case study, where the paper
runs no EMPC-C):

- ``C_cuts_peak_soot_vs_A`` / ``C_cuts_R_vs_A``: EMPC-C's peak soot and its share of time above the limit are
  below EMPC-A's (strictly); ``D_cuts_peak_soot_vs_B`` / ``D_cuts_R_vs_B`` the same for D against B;
- ``B_cuts_nox_more_than_A``: B's cumulative NOx change against the baseline is below A's;
- ``fuel_within_1pct``: every EMPC run's fuel is within 1 % of the baseline's.

``B_nox_le_minus_10pct`` (the issue's size goal on the WHTC, paper -12.9 %) is reported under ``goals`` and is
not one of the directions.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import tempfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from ..errors import ConfigurationError

_log = logging.getLogger(__name__)

__all__ = ["run_seeds", "collect", "seed_row", "directions", "summarize", "format_seeds", "models_home", "EMPC", "DEFAULT_CYCLES",
           "FUEL_TOL_PCT", "B_NOX_GOAL_PCT"]

EMPC = ("A", "B", "C", "D")
DEFAULT_CYCLES = ("case-study", "whtc")
#: fuel band of the directions [% of the baseline's fuel]
FUEL_TOL_PCT = 1.0
#: the issue's size goal for EMPC-B's cumulative NOx change on the WHTC [%]
B_NOX_GOAL_PCT = -10.0
#: cycles on which the soot directions are not required (the paper runs no EMPC-C on its case study)
_NO_SOOT_CHECK = ("case-study",)


def _num(v: Any) -> float | None:
    """Return a finite float, or None (JSON has no NaN)."""
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _pct(a: Any, b: Any) -> float | None:
    a, b = _num(a), _num(b)
    if a is None or b is None or b == 0.0:
        return None
    return 100.0 * (a - b) / abs(b)


def _lt(a: float | None, b: float | None) -> bool:
    return a is not None and b is not None and a < b


def _metrics(tables: Mapping[str, Any], cycle: str, scenario: str, where: str) -> Mapping[str, Any]:
    try:
        m = tables["runs"][f"{cycle}/{scenario}"]["metrics"]
    except (KeyError, TypeError):
        raise ConfigurationError(f"{where}: no run '{cycle}/{scenario}' with 'metrics' in 'runs'; expected the "
                                 "tables.json of an lmpc reproduce with the baseline and EMPC-A..D") from None
    for k in ("cum_nox_g", "peak_soot_pct", "soot_above_limit_pct", "fuel_g"):
        if k not in m:
            raise ConfigurationError(f"{where}: run '{cycle}/{scenario}' metrics: field {k!r} missing")
    return m


def seed_row(tables: Mapping[str, Any], *, label: str, models: str | None = None,
             cycles: Sequence[str] | None = None, where: str = "tables.json") -> dict[str, Any]:
    """One row of the seeds table from an ``lmpc reproduce`` ``tables.json`` (as a dict).

    ``cycles``: default every cycle with a baseline run in ``tables["runs"]``.  Changes are
    :math:`100 (m - m_{base}) / |m_{base}|` (None for a zero or non-finite baseline; the baseline's own row
    is 0); peak soot and R are the runs' values.
    """
    runs = tables.get("runs") if isinstance(tables, Mapping) else None
    if not isinstance(runs, Mapping):
        raise ConfigurationError(f"{where}: field 'runs' missing or not an object")
    if cycles is None:
        cycles = [k.split("/")[0] for k in runs if k.endswith("/baseline")]
    if not cycles:
        raise ConfigurationError(f"{where}: no baseline run in 'runs'")
    scen = ("baseline", *EMPC)
    row: dict[str, Any] = {"label": label, "models": models, "soot_limit_pct": _num(tables.get("soot_limit_pct")),
                           "variant": tables.get("variant"), "solver": tables.get("solver"),
                           "quick": tables.get("quick"), "cycles": list(cycles)}
    nox: dict[str, dict[str, float | None]] = {}
    fuel: dict[str, dict[str, float | None]] = {}
    peak: dict[str, dict[str, float | None]] = {}
    share: dict[str, dict[str, float | None]] = {}
    for c in cycles:
        base = _metrics(tables, c, "baseline", where)
        ms = {s: _metrics(tables, c, s, where) for s in scen}
        nox[c] = {s: _pct(ms[s]["cum_nox_g"], base["cum_nox_g"]) for s in EMPC}
        fuel[c] = {s: _pct(ms[s]["fuel_g"], base["fuel_g"]) for s in EMPC}
        # the baseline against itself: 0 by definition (also for a zero baseline), None when not finite
        nox[c] = {"baseline": None if _num(base["cum_nox_g"]) is None else 0.0, **nox[c]}
        fuel[c] = {"baseline": None if _num(base["fuel_g"]) is None else 0.0, **fuel[c]}
        peak[c] = {s: _num(ms[s]["peak_soot_pct"]) for s in scen}
        share[c] = {s: _num(ms[s]["soot_above_limit_pct"]) for s in scen}
    row.update(nox_change_pct=nox, fuel_change_pct=fuel, peak_soot_pct=peak, soot_above_limit_pct=share)
    row["directions"] = directions(row)
    row["directions_hold"] = all(all(v for k, v in d.items() if k in _required(c)) for c, d in row["directions"].items())
    w = nox.get("whtc", {}).get("B")
    row["goals"] = {"B_nox_le_minus_10pct": None if w is None else bool(w <= B_NOX_GOAL_PCT)}
    return row


def _required(cycle: str) -> tuple[str, ...]:
    soot = ("C_cuts_peak_soot_vs_A", "C_cuts_R_vs_A", "D_cuts_peak_soot_vs_B", "D_cuts_R_vs_B")
    return ("B_cuts_nox_more_than_A", "fuel_within_1pct") + (() if cycle in _NO_SOOT_CHECK else soot)


def directions(row: Mapping[str, Any]) -> dict[str, dict[str, bool]]:
    """Compute the issue's direction checks per cycle from a row's numbers (module docstring); a missing value is False."""
    out: dict[str, dict[str, bool]] = {}
    for c in row["nox_change_pct"]:
        nox, fuel = row["nox_change_pct"][c], row["fuel_change_pct"][c]
        peak, share = row["peak_soot_pct"][c], row["soot_above_limit_pct"][c]
        out[c] = {
            "C_cuts_peak_soot_vs_A": _lt(peak.get("C"), peak.get("A")),
            "C_cuts_R_vs_A": _lt(share.get("C"), share.get("A")),
            "D_cuts_peak_soot_vs_B": _lt(peak.get("D"), peak.get("B")),
            "D_cuts_R_vs_B": _lt(share.get("D"), share.get("B")),
            "B_cuts_nox_more_than_A": _lt(nox.get("B"), nox.get("A")),
            "fuel_within_1pct": all(fuel.get(s) is not None and abs(fuel[s]) <= FUEL_TOL_PCT for s in EMPC),
        }
    return out


def summarize(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Across rows: for each cycle and direction the labels where it holds and whether it holds for all."""
    if not rows:
        raise ConfigurationError("seeds: no rows to summarize")
    cycles = [c for c in rows[0]["directions"] if all(c in r["directions"] for r in rows)]
    per: dict[str, dict[str, Any]] = {}
    for c in cycles:
        per[c] = {}
        for k in rows[0]["directions"][c]:
            held = [r["label"] for r in rows if r["directions"][c].get(k)]
            per[c][k] = {"holds_for": held, "all": len(held) == len(rows)}
    return {"n": len(rows), "labels": [r["label"] for r in rows], "directions": per,
            "directions_hold_all": all(bool(r["directions_hold"]) for r in rows),
            "B_nox_le_minus_10pct_all": all(bool(r["goals"]["B_nox_le_minus_10pct"]) for r in rows)}


# ================================================================================================ running
def _check_models(d: Path) -> Path:
    for name in ("fnn", "rnn"):
        if not (d / name / "manifest.json").is_file():
            raise ConfigurationError(f"--models {d}: no {name}/manifest.json there; expected a folder with fnn/ and "
                                     "rnn/ as written by 'lmpc models train --out'")
    return d


def _label(d: Path, used: set[str]) -> str:
    """``seed-N`` from the folder's ``pipeline.json`` (its config seed), else the folder name; made unique."""
    label = d.resolve().name
    try:
        seed = json.loads((d / "pipeline.json").read_text())["config"]["seed"]
        label = f"seed-{int(seed)}"
    except (OSError, ValueError, KeyError, TypeError):
        pass
    base, i = label, 2
    while label in used:
        label, i = f"{base}-{i}", i + 1
    used.add(label)
    return label


@contextlib.contextmanager
def models_home(models: str | os.PathLike) -> Iterator[Path]:
    """``LMPC_HOME`` pointing at a temporary folder whose ``models`` links to ``models`` (restored on exit).

    A ``cycles/`` of the user's own ``LMPC_HOME`` is linked as well, so user cycles stay in use.
    """
    from ..paths import models_dir, user_home

    src = _check_models(Path(models)).resolve()
    old = os.environ.get("LMPC_HOME")
    user = user_home()
    with tempfile.TemporaryDirectory(prefix="lmpc-seed-home-") as tmp:
        (Path(tmp) / "models").symlink_to(src, target_is_directory=True)
        if user is not None and (user / "cycles").is_dir():
            (Path(tmp) / "cycles").symlink_to(user.resolve() / "cycles", target_is_directory=True)
        os.environ["LMPC_HOME"] = tmp
        try:
            if models_dir().resolve() != src:          # pragma: no cover - guards the override itself
                raise ConfigurationError(f"LMPC_HOME override did not take effect for {src}")
            yield src
        finally:
            if old is None:
                os.environ.pop("LMPC_HOME", None)
            else:
                os.environ["LMPC_HOME"] = old


def _manifest_hashes(d: Path) -> dict[str, str]:
    from ..io import sha256_file

    return {name: sha256_file(d / name / "manifest.json") for name in ("fnn", "rnn")}


def run_seeds(models: Sequence[str | os.PathLike], out: str | os.PathLike = "out/seeds", *,
              cycles: Sequence[str] = DEFAULT_CYCLES, quick: bool = False,
              whtc_window: tuple[float, float] | None = None,
              case_study_window: tuple[float, float] | None = None, resume: bool = False,
              progress: bool = False, figures: bool = False, print_fn: Callable[[str], Any] | None = None,
              **reproduce_kw: Any) -> dict[str, Any]:
    """Run the study of the module docstring for each model folder; returns (and writes) ``OUT/seeds.json``.

    ``reproduce_kw`` override the options of a default ``lmpc reproduce`` (:func:`lmpc.case.reproduce_options`),
    e.g. ``variant``; ``emission_head`` and ``model`` are the set's and cannot be given.  ``resume`` continues
    each set's interrupted study (:func:`~lmpc.studies.reproduce.reproduce`).
    """
    from ..case import parse_case, reproduce_options
    from ..io import write_json_atomic
    from ..sim.compose import EmissionHead, default_rnn
    from .reproduce import reproduce

    if not models:
        raise ConfigurationError("seeds: give at least one model folder (--models DIR ...)")
    for k in ("emission_head", "model", "cycles", "out_dir"):
        if k in reproduce_kw:
            raise ConfigurationError(f"seeds: option {k!r} is set by the study itself")
    dirs = [_check_models(Path(m)) for m in models]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    opts = reproduce_options(parse_case({"cycle": {"name": "whtc"}}))
    opts.update(reproduce_kw)
    rows: list[dict[str, Any]] = []
    used: set[str] = set()
    for d, given in zip(dirs, models):
        label = _label(d, used)
        (print_fn or _log.info)(f"seeds: {label} ({given}) -> {out / label}")
        with models_home(d):
            head = EmissionHead("fnn")          # the set's FNN (LMPC_HOME/models/fnn)
            rnn = default_rnn()                 # the set's RNN with the EMPC's input partition
            study = reproduce(out / label, quick=quick, cycles=list(cycles), whtc_window=whtc_window,
                              case_study_window=case_study_window, resume=resume, progress=progress,
                              figures=figures, print_fn=print_fn, model=rnn,
                              **{**opts, "emission_head": head})
        tables = json.loads((out / label / "tables.json").read_text())
        row = seed_row(tables, label=label, models=str(given), cycles=study.cycles, where=str(out / label / "tables.json"))
        row["manifest_sha256"] = _manifest_hashes(d)
        row["study_dir"] = label
        write_json_atomic(out / label / "seed.json", row)
        rows.append(row)
    res = {"rows": rows, "summary": summarize(rows), "fuel_tol_pct": FUEL_TOL_PCT}
    write_json_atomic(out / "seeds.json", res)
    return res


def collect(runs: Sequence[str | os.PathLike], out: str | os.PathLike | None = None, *,
            labels: Sequence[str] | None = None) -> dict[str, Any]:
    """Build the seeds table from finished ``lmpc reproduce`` (or ``lmpc study seeds``) folders, no simulation.

    Each folder's label is ``labels[i]``, else its ``seed.json`` label, else the folder name; ``out`` (optional)
    receives ``seeds.json``.
    """
    from ..io import write_json_atomic

    if not runs:
        raise ConfigurationError("seeds: give at least one finished study folder (--runs DIR ...)")
    if labels is not None and len(labels) != len(runs):
        raise ConfigurationError(f"--labels: expected {len(runs)} labels (one per --runs folder), got {len(labels)}")
    rows = []
    for i, r in enumerate(runs):
        d = Path(r)
        f = d / "tables.json"
        if not f.is_file():
            raise ConfigurationError(f"--runs {d}: no tables.json there; expected the output folder of a finished "
                                     "lmpc reproduce")
        try:
            tables = json.loads(f.read_text())
        except ValueError as e:
            raise ConfigurationError(f"{f}: not valid JSON ({e})") from None
        prev: dict[str, Any] = {}
        if (d / "seed.json").is_file():
            prev = json.loads((d / "seed.json").read_text())
        label = labels[i] if labels is not None else prev.get("label", d.resolve().name)
        row = seed_row(tables, label=label, models=prev.get("models"), where=str(f))
        if "manifest_sha256" in prev:
            row["manifest_sha256"] = prev["manifest_sha256"]
        row["study_dir"] = str(r)
        rows.append(row)
    if len({r["label"] for r in rows}) != len(rows):
        raise ConfigurationError(f"seeds: labels must be unique, got {[r['label'] for r in rows]} (use --labels)")
    res = {"rows": rows, "summary": summarize(rows), "fuel_tol_pct": FUEL_TOL_PCT}
    if out is not None:
        Path(out).mkdir(parents=True, exist_ok=True)
        write_json_atomic(Path(out) / "seeds.json", res)
    return res


def format_seeds(res: Mapping[str, Any]) -> str:
    """Format the rows as a compact Markdown table (NOx/fuel change, WHTC peak soot and R, directions)."""
    lines = ["| set | Soot_lim % | cycle | NOx A/B/C/D % | fuel max abs % | peak soot A/B/C/D % | R A/B/C/D % | "
             "directions |", "|---|---|---|---|---|---|---|---|"]

    def f(v: Any, d: int = 2) -> str:
        return "-" if v is None else f"{v:.{d}f}"

    for r in res["rows"]:
        for c in r["cycles"]:
            nox = "/".join(f(r["nox_change_pct"][c][s]) for s in EMPC)
            fu = max((abs(v) for s in EMPC if (v := r["fuel_change_pct"][c][s]) is not None), default=None)
            pk = "/".join(f(r["peak_soot_pct"][c][s], 1) for s in EMPC)
            sh = "/".join(f(r["soot_above_limit_pct"][c][s]) for s in EMPC)
            dr = ", ".join(f"{k}={'y' if v else 'n'}" for k, v in r["directions"][c].items() if k in _required(c))
            lines.append(f"| {r['label']} | {f(r['soot_limit_pct'])} | {c} | {nox} | {f(fu)} | {pk} | {sh} | {dr} |")
    s = res["summary"]
    lines.append("")
    lines.append(f"directions hold for all sets: {s['directions_hold_all']}; B <= {B_NOX_GOAL_PCT:g} % NOx on the "
                 f"WHTC for all sets: {s['B_nox_le_minus_10pct_all']}")
    return "\n".join(lines)
