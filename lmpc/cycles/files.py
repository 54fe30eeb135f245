"""Reading cycle files: the text, numeric cells and the checks of time and ranges.

The messages name the file, the row, the line and the column (shared by the regulatory tables and the user
CSV).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

from ..errors import ConfigurationError, DataError

__all__ = ["read_text", "parse_number", "check_increasing_time", "check_range"]


def read_text(path: Path) -> str:
    """Return the UTF-8 text of a cycle file (a BOM is dropped); a missing or binary file is a clear error."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise ConfigurationError(f"cycle file {str(path)!r} does not exist") from None
    except UnicodeDecodeError as exc:
        raise DataError(f"{path}: not a UTF-8 text file ({exc})") from None
    return text


def parse_number(path: Path, row: int, line: int, col: str, cell: str, *, allow_empty: bool = False) -> float:
    """Return the finite number in ``cell`` (NaN for an empty cell if ``allow_empty``), else a DataError."""
    cell = cell.strip()
    if cell == "":
        if allow_empty:
            return math.nan
        raise DataError(f"{path}: row {row} (line {line}), column {col!r}: empty value")
    try:
        v = float(cell)
    except ValueError:
        raise DataError(f"{path}: row {row} (line {line}), column {col!r}: {cell!r} is not a number") from None
    if not math.isfinite(v):
        raise DataError(f"{path}: row {row} (line {line}), column {col!r}: value {cell!r} is not finite")
    return v


def check_increasing_time(path: Path, t: Sequence[float], lines: Sequence[int], col: str = "time_s") -> None:
    """Raise a DataError at the first time that is not greater than the one before."""
    for i in range(1, len(t)):
        if not t[i] > t[i - 1]:
            raise DataError(f"{path}: row {i + 1} (line {lines[i]}), column {col!r}: time {t[i]} is not "
                            f"greater than the previous time {t[i - 1]} (time must be strictly increasing)")


def check_range(path: Path, values: Sequence[float], lines: Sequence[int], col: str, lo: float, hi: float,
                what: str = "") -> None:
    """Raise a DataError at the first value outside ``[lo, hi]`` (NaN cells are skipped)."""
    for i, v in enumerate(values):
        if not math.isnan(v) and not lo <= v <= hi:
            raise DataError(f"{path}: row {i + 1} (line {lines[i]}), column {col!r}: value {v} is out of range "
                            f"[{lo}, {hi}]{what}")
