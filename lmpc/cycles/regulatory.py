r"""The regulatory cycles: the WHTC (shipped) and the US heavy-duty FTP (supplied by the user).

Their normalised tables and the denormalisation rules.

Denormalisation
---------------
WHTC (UN GTR No. 4; ``lmpc/resources/cycles/PROVENANCE.md`` section 1.4), with speeds in % and torque in % of the
maximum torque at the reference speed:

.. math::

    n_{ref} = \frac{n_{norm}}{100}\,(0.45\,n_{lo} + 0.45\,n_{pref} + 0.1\,n_{hi} - n_{idle})\cdot 2.0327
              + n_{idle},\qquad
    M_{ref} = \frac{M_{norm}}{100}\,M_{max}(n_{ref})

US heavy-duty FTP (40 CFR 1065.610; PROVENANCE section 2.2):

.. math::

    f_{nref} = \frac{\%speed}{100}\,(f_{ntest} - f_{nidle}) + f_{nidle},\qquad
    M_{ref} = \frac{\%torque}{100}\,M_{max}(f_{nref})

with :math:`f_{ntest}` from the power curve (:func:`ftp_test_speed`).  Motoring points (``m``/``M``) get
the mapped motoring torque at their speed (WHTC option (b) of PROVENANCE section 1.4, the default; options
(a) and (c) are available through ``motoring_rule``) and the fuel target 0 mg (fuel cut-off; the plant
saturates ``u_delta`` at 1 mg).  Reference speeds are clipped to the plant's 500–2000 rpm range and the
number of clipped samples is recorded in ``provenance``.
"""

from __future__ import annotations

import csv
import io
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigurationError, DataError
from .drive_cycle import PLANT_N_MAX, PLANT_N_MIN, DriveCycle
from .envelope import Envelope, envelope_eval, fuel_targets, resolve_envelope
from .files import check_increasing_time, check_range, parse_number, read_text

__all__ = ["WHTC_SPEED_FACTOR", "FTP_HELP", "MOTORING_RULES", "NTEST_RULES", "NormalizedTable", "whtc_reference_speed",
           "motoring_reference_torque", "denormalize_whtc", "ftp_test_speed", "denormalize_ftp", "read_whtc_table",
           "read_ftp_table", "load_whtc", "default_ftp_path", "load_ftp"]

WHTC_SPEED_FACTOR = 2.0327

FTP_HELP = (
    "The US heavy-duty FTP table is not shipped with lmpc (no redistributable copy was found; see "
    "lmpc/resources/cycles/PROVENANCE.md section 2). To supply it: (1) get the table 'EPA Engine Dynamometer Schedule for "
    "Heavy-Duty Diesel Engines' from eCFR, 40 CFR part 86, Appendix I, paragraph (f)(2) "
    "(https://www.ecfr.gov/current/title-40/chapter-I/subchapter-C/part-86/appendix-Appendix%20I%20to%20Part%2086; "
    "or 40 CFR 1036 Appendix B, or govinfo's annual CFR XML); (2) save it as a text file with one record per "
    "line and three columns: time [s], normalized speed [%], normalized torque [%] with 'M' for motoring "
    "(1199 records, t = 1..1199 s), separated by whitespace, commas, semicolons or tabs; header lines before "
    "the data are skipped; (3) save it as $LMPC_HOME/cycles/ftp_hd.csv, LMPC_HOME being an environment variable naming a folder of yours (looked for: {default}), or pass its path: load_cycle('ftp', ftp_path=PATH) / "
    "load_ftp(PATH) in Python, or 'lmpc cycle show ftp --ftp-file PATH' on the command line."
)


def whtc_reference_speed(speed_pct, envelope: Envelope) -> np.ndarray:
    r"""Return the GTR No. 4 reference speed [rpm].

    :math:`n_{norm}/100\,(0.45 n_{lo} + 0.45 n_{pref} + 0.1 n_{hi} - n_{idle})\cdot 2.0327 + n_{idle}`.
    """
    e = envelope
    span = (0.45 * e.n_lo + 0.45 * e.n_pref + 0.1 * e.n_hi - e.n_idle) * WHTC_SPEED_FACTOR
    return np.asarray(speed_pct, dtype=float) / 100.0 * span + e.n_idle


MOTORING_RULES = ("mapped", "minus40", "idle-nhi")


def motoring_reference_torque(n_e, envelope: Envelope, rule: str = "mapped") -> np.ndarray:
    """Return the reference torque at motoring points [N·m] (PROVENANCE section 1.4; from memory there, see it).

    ``rule``: ``'mapped'`` (b, default) the mapped motoring torque at that speed; ``'minus40'`` (a)
    −40 % of the positive torque available at that speed; ``'idle-nhi'`` (c) the motoring torque at
    n_idle and at n_hi, linearly interpolated in speed (held outside).
    """
    n = np.asarray(n_e, dtype=float)
    if rule == "mapped":
        return envelope_eval(envelope.motoring_torque, n)
    if rule == "minus40":
        return -0.4 * envelope_eval(envelope.max_torque, n)
    if rule == "idle-nhi":
        m = envelope_eval(envelope.motoring_torque, np.array([envelope.n_idle, envelope.n_hi]))
        return np.interp(n, [envelope.n_idle, envelope.n_hi], m)
    raise ConfigurationError(f"motoring_rule must be one of {MOTORING_RULES}, got {rule!r}")


def _clip_speed(n: np.ndarray) -> tuple[np.ndarray, int]:
    clipped = int(np.count_nonzero((n < PLANT_N_MIN) | (n > PLANT_N_MAX)))
    return np.clip(n, PLANT_N_MIN, PLANT_N_MAX), clipped


def denormalize_whtc(t, speed_pct, torque_pct, motoring, envelope: Envelope | None, *,
                     motoring_rule: str = "mapped", name: str = "whtc",
                     provenance: Mapping[str, Any] | None = None) -> DriveCycle:
    """Denormalise a WHTC-style table (GTR No. 4 rules, module docstring) into a :class:`DriveCycle`.

    Reference speeds are clipped to the plant's 500–2000 rpm range (count in
    ``provenance['speed_clipped_samples']``); ``torque_pct`` is ignored on motoring rows.
    """
    env = resolve_envelope(envelope)
    motoring = np.asarray(motoring, dtype=bool)
    n, clipped = _clip_speed(whtc_reference_speed(speed_pct, env))
    tq = np.nan_to_num(np.asarray(torque_pct, dtype=float), nan=0.0) / 100.0 * envelope_eval(env.max_torque, n)
    tq = np.where(motoring, motoring_reference_torque(n, env, motoring_rule), tq)
    fuel = fuel_targets(env, n, tq, motoring)
    prov = dict(provenance or {})
    prov.update({
        "denormalization": "UN GTR No. 4: n_ref = n_norm/100*(0.45 n_lo + 0.45 n_pref + 0.1 n_hi - n_idle)"
                           "*2.0327 + n_idle; M_ref = M_norm/100*M_max(n_ref)",
        "motoring_rule": motoring_rule,
        "motoring_fuel_mg": 0.0,
        "characteristic_speeds_rpm": {k: float(getattr(env, k)) for k in ("n_idle", "n_lo", "n_pref", "n_hi",
                                                                           "n_95h")},
        "speed_clip_rpm": [PLANT_N_MIN, PLANT_N_MAX],
        "speed_clipped_samples": clipped,
    })
    return DriveCycle(np.asarray(t, dtype=float), n, tq, motoring, fuel, name=name, provenance=prov)


NTEST_RULES = ("max-sum-squares", "98pct")


def ftp_test_speed(envelope: Envelope, rule: str = "max-sum-squares", *, n_max: float | None = None,
                   step_rpm: float = 0.5) -> float:
    r"""Maximum test speed :math:`f_{ntest}` [rpm] from the envelope's power curve (40 CFR 1065.610).

    Power :math:`P(n) = M_{max}(n)\,\pi n/30` on a grid from ``n_idle`` to ``n_max`` (the envelope's
    ``n_max`` attribute or :data:`PLANT_N_MAX`).  With :math:`\hat n = n/n_{Pmax}`,
    :math:`\hat P = P/P_{max}`:

    * ``'max-sum-squares'`` (default; the older text, PROVENANCE section 2.2): the lowest speed that
      maximises :math:`\hat n^2 + \hat P^2`;
    * ``'98pct'`` (the current text as far as it could be read): the average of the lowest and highest
      speeds where :math:`\hat n^2 + \hat P^2 \ge 0.98 \max` — "average" is unchecked.

    On the open plant the power still rises at 2000 rpm, so both rules give (nearly) the top of the
    plant range.
    """
    env = resolve_envelope(envelope)
    hi = float(n_max if n_max is not None else getattr(env, "n_max", PLANT_N_MAX))
    lo = float(env.n_idle)
    if not hi > lo:
        raise ConfigurationError(f"ftp_test_speed: n_max = {hi} must exceed n_idle = {lo}")
    n = np.linspace(lo, hi, int(math.ceil((hi - lo) / step_rpm)) + 1)
    P = envelope_eval(env.max_torque, n) * np.pi * n / 30.0
    i_p = int(np.argmax(P))
    s = (n / n[i_p]) ** 2 + (P / P[i_p]) ** 2
    if rule == "max-sum-squares":
        return float(n[int(np.argmax(s))])  # argmax returns the first (lowest) maximiser
    if rule == "98pct":
        ok = np.flatnonzero(s >= 0.98 * s.max())
        return float(0.5 * (n[ok[0]] + n[ok[-1]]))
    raise ConfigurationError(f"ntest_rule must be one of {NTEST_RULES}, got {rule!r}")


def denormalize_ftp(t, speed_pct, torque_pct, motoring, envelope: Envelope | None, *, n_test: float | None = None,
                    ntest_rule: str = "max-sum-squares", name: str = "ftp",
                    provenance: Mapping[str, Any] | None = None) -> DriveCycle:
    """Denormalise an FTP-style table (40 CFR 1065.610 rules, module docstring) into a :class:`DriveCycle`.

    ``n_test`` overrides the maximum test speed computed by :func:`ftp_test_speed`.  Motoring points get
    the mapped motoring torque at their speed and 0 mg of fuel.
    """
    env = resolve_envelope(envelope)
    f_ntest = float(n_test) if n_test is not None else ftp_test_speed(env, ntest_rule)
    if not f_ntest > env.n_idle:
        raise ConfigurationError(f"n_test = {f_ntest} rpm must exceed n_idle = {env.n_idle} rpm")
    motoring = np.asarray(motoring, dtype=bool)
    n_ref = np.asarray(speed_pct, dtype=float) / 100.0 * (f_ntest - env.n_idle) + env.n_idle
    n, clipped = _clip_speed(n_ref)
    tq = np.nan_to_num(np.asarray(torque_pct, dtype=float), nan=0.0) / 100.0 * envelope_eval(env.max_torque, n)
    tq = np.where(motoring, motoring_reference_torque(n, env, "mapped"), tq)
    fuel = fuel_targets(env, n, tq, motoring)
    prov = dict(provenance or {})
    prov.update({
        "denormalization": "40 CFR 1065.610: f_nref = %speed*(f_ntest - f_nidle) + f_nidle; torque in % of the "
                           "maximum mapped torque at f_nref; motoring -> mapped motoring torque",
        "f_ntest_rpm": f_ntest,
        "f_nidle_rpm": float(env.n_idle),
        "ntest_rule": "given" if n_test is not None else ntest_rule,
        "motoring_rule": "mapped",
        "motoring_fuel_mg": 0.0,
        "speed_clip_rpm": [PLANT_N_MIN, PLANT_N_MAX],
        "speed_clipped_samples": clipped,
    })
    return DriveCycle(np.asarray(t, dtype=float), n, tq, motoring, fuel, name=name, provenance=prov)


def _sha256_documented(provenance_md: Path, filename: str) -> str | None:
    try:
        text = provenance_md.read_text(encoding="utf-8")
    except OSError:
        return None
    m = re.search(r"SHA-256 of `" + re.escape(filename) + r"`:\s*`([0-9a-f]{64})`", text)
    return m.group(1) if m else None


@dataclass(frozen=True)
class NormalizedTable:
    """A normalised cycle table as read from a file: time [s], speed [%], torque [%] (NaN on motoring)."""

    t: np.ndarray
    speed_pct: np.ndarray
    torque_pct: np.ndarray
    motoring: np.ndarray
    path: Path
    sha256: str


def read_whtc_table(path: str | PathLike | None = None) -> NormalizedTable:
    """Read the shipped ``whtc.csv`` (columns ``t_s, speed_pct, torque_pct, motoring``; PROVENANCE section 1.2)."""
    from ..io import sha256_file

    if path is None:
        from ..paths import cycle_file

        path = cycle_file("whtc.csv")
    path = Path(path)
    text = read_text(path)
    reader = csv.reader(io.StringIO(text))
    rows = [(i + 1, r) for i, r in enumerate(reader)]
    rows = [(ln, r) for ln, r in rows if r and not r[0].lstrip().startswith("#")]
    if not rows:
        raise DataError(f"{path}: empty file")
    header = [h.strip() for h in rows[0][1]]
    need = ["t_s", "speed_pct", "torque_pct", "motoring"]
    for c in need:
        if c not in header:
            raise DataError(f"{path}: row 0 (line {rows[0][0]}), column {c!r}: missing column; header is {header}")
    ix = {c: header.index(c) for c in need}
    t: list[float] = []
    sp: list[float] = []
    tq: list[float] = []
    mot: list[bool] = []
    lines: list[int] = []
    for r, (ln, cells) in enumerate(rows[1:], start=1):
        if len(cells) < len(header):
            raise DataError(f"{path}: row {r} (line {ln}), column {header[len(cells)]!r}: missing value")
        m = parse_number(path, r, ln, "motoring", cells[ix["motoring"]])
        if m not in (0.0, 1.0):
            raise DataError(f"{path}: row {r} (line {ln}), column 'motoring': expected 0 or 1, got {m}")
        t.append(parse_number(path, r, ln, "t_s", cells[ix["t_s"]]))
        sp.append(parse_number(path, r, ln, "speed_pct", cells[ix["speed_pct"]]))
        tq.append(parse_number(path, r, ln, "torque_pct", cells[ix["torque_pct"]], allow_empty=bool(m)))
        mot.append(bool(m))
        lines.append(ln)
    check_increasing_time(path, t, lines, "t_s")
    check_range(path, sp, lines, "speed_pct", 0.0, 105.0)
    check_range(path, tq, lines, "torque_pct", 0.0, 100.0)
    return NormalizedTable(np.array(t), np.array(sp), np.array(tq), np.array(mot), path, sha256_file(path))


_SPLIT = re.compile(r"[,;\s]+")


def read_ftp_table(path: str | PathLike) -> NormalizedTable:
    """Read a table in the layout of 40 CFR 86 Appendix I (f)(2): time [s], % speed, % torque.

    One record per line; separators: whitespace, commas, semicolons or tabs.  Lines before the first
    numeric record (headers, titles) and lines starting with ``#`` are skipped; ``M``/``m`` in the torque
    column marks motoring.  Ranges checked: speed −5…110 %, torque 0…100 %, time strictly increasing.
    """
    from ..io import sha256_file

    path = Path(path)
    text = read_text(path)
    t: list[float] = []
    sp: list[float] = []
    tq: list[float] = []
    mot: list[bool] = []
    lines: list[int] = []
    cols = ("time_s", "speed_pct", "torque_pct")
    started = False
    for ln, raw in enumerate(text.splitlines(), start=1):
        s = raw.strip()
        if not s or s.startswith("#"):
            continue
        tokens = [x for x in _SPLIT.split(s) if x]
        if not started:
            try:
                float(tokens[0])
            except ValueError:
                continue  # header line
            started = True
        r = len(t) + 1
        if len(tokens) != 3:
            col = cols[len(tokens)] if len(tokens) < 3 else "(extra)"
            raise DataError(f"{path}: row {r} (line {ln}), column {col!r}: expected 3 values (time, % speed, "
                            f"% torque or M), got {len(tokens)}: {s!r}")
        t.append(parse_number(path, r, ln, "time_s", tokens[0]))
        sp.append(parse_number(path, r, ln, "speed_pct", tokens[1]))
        if tokens[2] in ("M", "m"):
            tq.append(math.nan)
            mot.append(True)
        else:
            tq.append(parse_number(path, r, ln, "torque_pct", tokens[2]))
            mot.append(False)
        lines.append(ln)
    if len(t) < 2:
        raise DataError(f"{path}: row 1, column 'time_s': fewer than 2 numeric records found")
    check_increasing_time(path, t, lines, "time_s")
    check_range(path, sp, lines, "speed_pct", -5.0, 110.0)
    check_range(path, tq, lines, "torque_pct", 0.0, 100.0)
    return NormalizedTable(np.array(t), np.array(sp), np.array(tq), np.array(mot), path, sha256_file(path))


def _prepend_idle(tab: NormalizedTable) -> NormalizedTable:
    if tab.t[0] <= 0:
        return tab
    return NormalizedTable(np.r_[0.0, tab.t], np.r_[0.0, tab.speed_pct], np.r_[0.0, tab.torque_pct],
                           np.r_[False, tab.motoring], tab.path, tab.sha256)


def load_whtc(envelope: Envelope | None = None, *, path: str | PathLike | None = None,
              motoring_rule: str = "mapped", prepend_t0: bool = True) -> DriveCycle:
    """Load the WHTC (UN GTR No. 4) denormalised for ``envelope`` (provenance: ``lmpc/resources/cycles/PROVENANCE.md``).

    Parameters
    ----------
    envelope : Envelope, optional
        Engine envelope; ``None`` = the default engine envelope.
    path : path, optional
        Another copy of the table in the ``whtc.csv`` layout; default the shipped ``whtc.csv`` (:func:`lmpc.paths.cycle_file`).
    motoring_rule : {'mapped', 'minus40', 'idle-nhi'}
        Torque at the 401 motoring points (:func:`motoring_reference_torque`).
    prepend_t0 : bool
        The table starts at t = 1 s; prepend an idle sample ``0, 0 %, 0 %`` at t = 0 (a convention, not
        source data: PROVENANCE section 1.2).
    """
    tab = read_whtc_table(path)
    documented = _sha256_documented(tab.path.parent / "PROVENANCE.md", tab.path.name)
    if prepend_t0:
        tab = _prepend_idle(tab)
    prov = {
        "source": "WHTC, UN GTR No. 4 Annex 1 (numbers via VECTO Declaration/WHTC.csv and mpc_thesis "
                  "WHTC/WHTC.txt, cross-checked; see lmpc/resources/cycles/PROVENANCE.md section 1)",
        "file": str(tab.path),
        "sha256": tab.sha256,
        "sha256_documented": documented,
        "sha256_matches_provenance": documented is not None and documented == tab.sha256,
        "prepended_t0_idle": bool(prepend_t0),
    }
    return denormalize_whtc(tab.t, tab.speed_pct, tab.torque_pct, tab.motoring, envelope,
                            motoring_rule=motoring_rule, name="whtc", provenance=prov)


def default_ftp_path() -> Path:
    """Where :func:`load_cycle` looks for the FTP table: ``$LMPC_HOME/cycles/ftp_hd.csv`` (see :mod:`lmpc.paths`)."""
    from ..paths import cycle_file

    return cycle_file("ftp_hd.csv")


def load_ftp(path: str | PathLike | None = None, envelope: Envelope | None = None, *,
             n_test: float | None = None, ntest_rule: str = "max-sum-squares",
             prepend_t0: bool = True) -> DriveCycle:
    """Load the US heavy-duty FTP from a table in the 40 CFR 86 Appendix I (f)(2) layout, denormalised.

    ``path=None`` looks for :func:`default_ftp_path`; when it is missing a :class:`ConfigurationError` says
    how to supply the table (:data:`FTP_HELP`).  ``prepend_t0``: as in :func:`load_whtc`.
    """
    p = Path(path) if path is not None else default_ftp_path()
    if not p.is_file():
        raise ConfigurationError(f"FTP table not found at {str(p)!r}. " + FTP_HELP.format(default=default_ftp_path()))
    tab = read_ftp_table(p)
    if prepend_t0:
        tab = _prepend_idle(tab)
    prov = {
        "source": "US heavy-duty FTP table in the layout of 40 CFR 86 Appendix I (f)(2), supplied by the user",
        "file": str(p),
        "sha256": tab.sha256,
        "prepended_t0_idle": bool(prepend_t0),
    }
    return denormalize_ftp(tab.t, tab.speed_pct, tab.torque_pct, tab.motoring, envelope, n_test=n_test,
                           ntest_rule=ntest_rule, name="ftp", provenance=prov)
