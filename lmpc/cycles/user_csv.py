"""User traces from CSV: named columns (``time_s``, ``speed_rpm`` and torque or fuel), checked cell by cell."""

from __future__ import annotations

import csv
import io
import math
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DataError
from .drive_cycle import PLANT_N_MAX, PLANT_N_MIN, DriveCycle
from .envelope import (
    Envelope,
    EnvelopeNotAvailable,
    default_envelope,
    envelope_eval,
    fuel_targets,
    resolve_envelope,
    torque_for_fuel,
)
from .files import check_increasing_time, check_range, parse_number, read_text

__all__ = ["load_user_csv"]


def load_user_csv(path: str | PathLike, envelope: Envelope | None = None, *, name: str | None = None,
                  torque_tolerance: float = 0.01) -> DriveCycle:
    """Load a user trace from CSV.

    Columns (header required, any order, extra columns ignored): ``time_s`` [s, strictly increasing],
    ``speed_rpm`` [rpm, 500–2000, the plant's range], and one of ``torque_nm`` [N·m], ``torque_pct``
    [% of the full-load torque at that speed, 0–100] or ``fuel_mg`` [mg/stroke, 0–250]; optional
    ``motoring`` (0/1: torque := mapped motoring torque, fuel := 0; the torque cell may be empty).  If
    both ``fuel_mg`` and a torque column are present, ``fuel_mg`` is taken as the fuel target and the
    torque as given.  Torque in N·m must lie within the envelope's [motoring, full-load] band
    (± ``torque_tolerance`` relative); the envelope is needed for ``torque_nm``/``torque_pct`` and used
    if available for ``fuel_mg``.

    Raises
    ------
    DataError
        Missing column, non-numeric/NaN value, non-increasing time, value out of range; the message
        names the file, the row (1 = first data row) and line, and the column.
    """
    path = Path(path)
    text = read_text(path)
    rows = [(i + 1, r) for i, r in enumerate(csv.reader(io.StringIO(text)))]
    rows = [(ln, r) for ln, r in rows if r and any(c.strip() for c in r) and not r[0].lstrip().startswith("#")]
    if not rows:
        raise DataError(f"{path}: row 0, column 'time_s': empty file (no header)")
    hdr_line, header = rows[0][0], [h.strip() for h in rows[0][1]]
    for c in ("time_s", "speed_rpm"):
        if c not in header:
            raise DataError(f"{path}: row 0 (line {hdr_line}), column {c!r}: missing column; header is {header}; "
                            "expected time_s, speed_rpm and one of torque_nm, torque_pct, fuel_mg")
    kinds = [c for c in ("torque_nm", "torque_pct", "fuel_mg") if c in header]
    if not kinds:
        raise DataError(f"{path}: row 0 (line {hdr_line}), column 'torque_nm': missing column; need one of "
                        f"torque_nm, torque_pct, fuel_mg; header is {header}")
    torque_col = next((c for c in ("torque_nm", "torque_pct") if c in header), None)
    has_fuel = "fuel_mg" in header
    has_mot = "motoring" in header
    ix = {c: header.index(c) for c in header}
    data: dict[str, list[float]] = {c: [] for c in ("time_s", "speed_rpm", "torque", "fuel_mg", "motoring")}
    lines: list[int] = []
    for r, (ln, cells) in enumerate(rows[1:], start=1):
        def cell(c: str, cells: list[str] = cells) -> str:
            j = ix[c]
            return cells[j] if j < len(cells) else ""

        mot = 0.0
        if has_mot:
            mot = parse_number(path, r, ln, "motoring", cell("motoring"))
            if mot not in (0.0, 1.0):
                raise DataError(f"{path}: row {r} (line {ln}), column 'motoring': expected 0 or 1, got {mot}")
        data["motoring"].append(mot)
        data["time_s"].append(parse_number(path, r, ln, "time_s", cell("time_s")))
        data["speed_rpm"].append(parse_number(path, r, ln, "speed_rpm", cell("speed_rpm")))
        data["torque"].append(parse_number(path, r, ln, torque_col, cell(torque_col), allow_empty=bool(mot))
                              if torque_col else math.nan)
        data["fuel_mg"].append(parse_number(path, r, ln, "fuel_mg", cell("fuel_mg"), allow_empty=bool(mot))
                               if has_fuel else math.nan)
        lines.append(ln)
    if len(lines) < 2:
        raise DataError(f"{path}: row 1, column 'time_s': need at least 2 data rows, got {len(lines)}")
    check_increasing_time(path, data["time_s"], lines)
    check_range(path, data["speed_rpm"], lines, "speed_rpm", PLANT_N_MIN, PLANT_N_MAX, " (the plant's speed range)")
    if torque_col == "torque_pct":
        check_range(path, data["torque"], lines, "torque_pct", 0.0, 100.0)
    elif torque_col == "torque_nm":
        check_range(path, data["torque"], lines, "torque_nm", -5000.0, 5000.0)
    if has_fuel:
        check_range(path, data["fuel_mg"], lines, "fuel_mg", 0.0, 250.0, " (the plant's fuel range)")
    t = np.array(data["time_s"])
    n = np.array(data["speed_rpm"])
    motoring = np.array(data["motoring"], dtype=bool)
    raw_tq = np.array(data["torque"])
    prov: dict[str, Any] = {"source": f"user CSV {path}", "file": str(path), "columns": header}
    from ..io import sha256_file

    prov["sha256"] = sha256_file(path)

    env: Envelope | None
    if torque_col is not None:
        env = resolve_envelope(envelope)
    elif envelope is not None:
        env = resolve_envelope(envelope)
    else:
        try:
            env = default_envelope()
        except EnvelopeNotAvailable:
            env = None

    torque: np.ndarray | None
    if torque_col is not None and env is not None:
        m_max = envelope_eval(env.max_torque, n)
        m_mot = envelope_eval(env.motoring_torque, n)
        if torque_col == "torque_pct":
            torque = raw_tq / 100.0 * m_max
        else:
            torque = raw_tq.copy()
            tol = torque_tolerance
            bad_hi = ~motoring & (torque > m_max * (1 + tol) + 1.0)
            bad_lo = ~motoring & (torque < m_mot * (1 + tol) - 1.0)
            bad = np.flatnonzero(bad_hi | bad_lo)
            if bad.size:
                i = int(bad[0])
                raise DataError(f"{path}: row {i + 1} (line {lines[i]}), column 'torque_nm': value {torque[i]} N*m "
                                f"is outside the engine's band [{m_mot[i]:.1f}, {m_max[i]:.1f}] N*m at "
                                f"{n[i]:.0f} rpm")
            torque = np.clip(torque, m_mot, m_max)
        torque = np.where(motoring, m_mot, torque)
        fuel = np.array(data["fuel_mg"]) if has_fuel else fuel_targets(env, n, torque, motoring)
        prov["torque"] = f"from column {torque_col!r}"
    else:
        fuel = np.array(data["fuel_mg"])
        torque = None
        if env is not None:
            torque = torque_for_fuel(env, n, fuel)
            torque = np.where(motoring, envelope_eval(env.motoring_torque, n), torque)
        prov["torque"] = "from fuel via the envelope" if torque is not None else "not available (no envelope)"
    fuel = np.where(motoring, 0.0, np.nan_to_num(fuel, nan=0.0))
    return DriveCycle(t, n, torque, motoring, fuel, name=name or path.stem, provenance=prov)
