r"""The dynamometer data schema and its validating loader.

A dynamometer data set is a table with **one row per sample** stored as CSV (``.csv``, comma separated,
one header line, ``.`` as decimal separator) or Parquet (``.parquet`` / ``.pq``).  Column names are fixed
and carry their unit; extra columns are allowed and kept.  The same schema serves the steady-state mapping
points (one row per stabilised operating point, ``kind = steady``), the transient recordings
(``kind = transient``, 10 Hz) and the time series the control-oriented RNN is trained on.

Columns
-------

=============  =========  ================  =========================================================
column         unit       allowed range     meaning
=============  =========  ================  =========================================================
time_s         s          [0, 1e7]          time stamp; strictly increasing within a segment
kind           --         steady|transient  how the row was recorded
segment        --         any (optional)    recording id; rows of one segment form one time series
p_rail_bar     bar        [0, 3000]         common-rail (injection) pressure
soi_deg        deg CA     [-60, 40]         main injection timing, degrees crank angle **after** TDC
                                            (negative = before TDC)
u_delta_mg     mg/stroke  [0, 400]          main injected fuel quantity per cylinder and cycle
torque_nm      N m        [-1500, 5000]     engine brake torque (negative when motored)
speed_rpm      rpm        [0, 4000]         engine speed
p_im_kpa       kPa        [30, 1000]        intake manifold pressure (absolute)
p_em_kpa       kPa        [30, 2000]        exhaust manifold pressure (absolute)
maf_kgh        kg/h       [0, 5000]         fresh-air mass flow (compressor flow W_c * 3600)
egr_pos_pct    %          [0, 100]          EGR valve position, 0 = closed
vgt_pos_pct    %          [0, 100]          VGT position, 100 = fully open
nox_ppm        ppm        [0, 5000]         engine-out NOx (molar, wet, as NO2)
soot_pct       %          [0, 100]          engine-out soot as opacity
chi_egr        --         [0, 1]            EGR rate W_egr / (W_egr + W_c)       (RNN data)
w_inj_mg       mg/stroke  [0, 400]          injected fuel quantity (= u_delta)   (RNN data)
=============  =========  ================  =========================================================

Which columns are required depends on the use (argument ``require`` of :func:`load_dyno`):

* ``"fnn"`` (default): ``time_s``, ``kind``, the ten FNN inputs :data:`FNN_INPUTS` and the two outputs
  :data:`FNN_OUTPUTS`;
* ``"rnn"``: ``time_s``, ``nox_ppm``, ``soot_pct`` and the RNN inputs :data:`RNN_INPUTS`
  (``p_im_kpa``, ``chi_egr``, ``speed_rpm``, ``w_inj_mg``);
* ``"all"``: every column of the table above except the optional ``segment``;
* or an explicit sequence of column names.

Every schema column that is present is validated, required or not.

Rules
-----
* no missing value (empty cell, NaN, inf) in a schema column;
* every value inside its allowed range (the ranges are physical plausibility limits, wide enough for any
  heavy-duty diesel; they catch unit mistakes such as Pa instead of kPa or a fraction instead of %);
* ``kind`` is ``steady`` or ``transient`` (case-insensitive, stored lower case);
* ``time_s`` strictly increasing within each segment (no duplicated time stamps).  A *segment* is the set
  of rows with the same value of ``segment`` if that column exists, otherwise each contiguous run of rows
  with the same ``kind``.

A violation raises :class:`lmpc.errors.DataError` whose message names the file, the data row (0-based, header
excluded; for CSV also the line number in the file), the column, the expected and the actual value.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ConfigurationError, DataError
from ..io import atomic_path

__all__ = [
    "Column",
    "SCHEMA",
    "FNN_INPUTS",
    "FNN_OUTPUTS",
    "RNN_STATES",
    "RNN_INPUTS",
    "KINDS",
    "column",
    "required_columns",
    "validate_dyno",
    "load_dyno",
    "save_dyno",
    "schema_markdown",
]


@dataclass(frozen=True)
class Column:
    """One schema column: name, unit, allowed closed range ``[lo, hi]`` and meaning."""

    name: str
    unit: str
    lo: float
    hi: float
    description: str
    numeric: bool = True


KINDS: tuple[str, ...] = ("steady", "transient")

SCHEMA: tuple[Column, ...] = (
    Column("time_s", "s", 0.0, 1e7, "time stamp; strictly increasing within a segment"),
    Column("kind", "-", np.nan, np.nan, "how the row was recorded: steady or transient", numeric=False),
    Column("p_rail_bar", "bar", 0.0, 3000.0, "common-rail (injection) pressure"),
    Column("soi_deg", "deg CA ATDC", -60.0, 40.0, "main injection timing after TDC (negative = before TDC)"),
    Column("u_delta_mg", "mg/stroke", 0.0, 400.0, "main injected fuel quantity per cylinder and cycle"),
    Column("torque_nm", "N m", -1500.0, 5000.0, "engine brake torque"),
    Column("speed_rpm", "rpm", 0.0, 4000.0, "engine speed"),
    Column("p_im_kpa", "kPa", 30.0, 1000.0, "intake manifold pressure (absolute)"),
    Column("p_em_kpa", "kPa", 30.0, 2000.0, "exhaust manifold pressure (absolute)"),
    Column("maf_kgh", "kg/h", 0.0, 5000.0, "fresh-air mass flow W_c * 3600"),
    Column("egr_pos_pct", "%", 0.0, 100.0, "EGR valve position, 0 = closed"),
    Column("vgt_pos_pct", "%", 0.0, 100.0, "VGT position, 100 = fully open"),
    Column("nox_ppm", "ppm", 0.0, 5000.0, "engine-out NOx (molar, wet, as NO2)"),
    Column("soot_pct", "%", 0.0, 100.0, "engine-out soot opacity"),
    Column("chi_egr", "-", 0.0, 1.0, "EGR rate W_egr / (W_egr + W_c)"),
    Column("w_inj_mg", "mg/stroke", 0.0, 400.0, "injected fuel quantity (= u_delta)"),
)

_BY_NAME = {c.name: c for c in SCHEMA}

#: The paper's ten FNN inputs y_0, in network order.
FNN_INPUTS: tuple[str, ...] = (
    "p_rail_bar", "soi_deg", "u_delta_mg", "torque_nm", "speed_rpm",
    "p_im_kpa", "p_em_kpa", "maf_kgh", "egr_pos_pct", "vgt_pos_pct",
)
#: The FNN outputs y_4 (and the RNN states x), in network order.
FNN_OUTPUTS: tuple[str, ...] = ("nox_ppm", "soot_pct")
RNN_STATES: tuple[str, ...] = FNN_OUTPUTS
#: The RNN inputs u = [p_im, chi_egr, N_e, w_inj], in the paper's order.
RNN_INPUTS: tuple[str, ...] = ("p_im_kpa", "chi_egr", "speed_rpm", "w_inj_mg")

_REQUIRE = {
    "fnn": ("time_s", "kind", *FNN_INPUTS, *FNN_OUTPUTS),
    "rnn": ("time_s", *RNN_STATES, *RNN_INPUTS),
    "all": tuple(c.name for c in SCHEMA),
}


def column(name: str) -> Column:
    """Return the schema entry of ``name`` (ConfigurationError if unknown)."""
    try:
        return _BY_NAME[name]
    except KeyError:
        raise ConfigurationError(f"unknown dyno column {name!r}; expected one of {list(_BY_NAME)}") from None


def required_columns(require: str | Sequence[str] = "fnn") -> tuple[str, ...]:
    """Resolve ``require`` (``"fnn"``, ``"rnn"``, ``"all"`` or a sequence of names) to column names."""
    if isinstance(require, str):
        if require not in _REQUIRE:
            raise ConfigurationError(
                f"require={require!r}: expected one of {sorted(_REQUIRE)} or a sequence of column names")
        return _REQUIRE[require]
    cols = tuple(require)
    for c in cols:
        column(c)
    return cols


def _where(source: str, row: int, csv: bool) -> str:
    line = f" (line {row + 2} of the file)" if csv else ""
    return f"{source}: row {row}{line}"


def validate_dyno(df, source: str = "<DataFrame>", require: str | Sequence[str] = "fnn", *,
                  csv_lines: bool = False):
    """Validate a dyno table against the schema and return a cleaned copy.

    Parameters
    ----------
    df : pandas.DataFrame
        The table, one row per sample.
    source : str
        Name used in error messages (the file name when called by :func:`load_dyno`).
    require : {"fnn", "rnn", "all"} or sequence of str
        Columns that must be present (see the module docstring).
    csv_lines : bool
        Also report the line number of a CSV file in error messages.

    Returns
    -------
    pandas.DataFrame
        A copy with a fresh ``RangeIndex``, numeric schema columns as float64 and ``kind`` lower case.

    Raises
    ------
    DataError
        Missing column, non-numeric value, NaN / inf, value out of range, unknown kind, duplicated or
        non-increasing time within a segment.  The message names ``source``, row and column.
    """
    import pandas as pd

    if not isinstance(df, pd.DataFrame):
        raise DataError(f"{source}: expected a pandas DataFrame, got {type(df).__name__}")
    req = required_columns(require)
    missing = [c for c in req if c not in df.columns]
    if missing:
        raise DataError(f"{source}: missing column(s) {missing}; required for require={require!r}: {list(req)}; "
                        f"found {list(map(str, df.columns))}")
    if len(df) == 0:
        raise DataError(f"{source}: the table has no rows")
    out = df.reset_index(drop=True).copy()
    for col in SCHEMA:
        if col.name not in out.columns:
            continue
        values = out[col.name]
        if not col.numeric:
            s = values.astype("string").str.strip().str.lower()
            bad = s.isna() | ~s.isin(KINDS)
            if bad.any():
                i = int(np.flatnonzero(bad.to_numpy())[0])
                raise DataError(f"{_where(source, i, csv_lines)}, column {col.name!r}: expected one of "
                                f"{list(KINDS)}, got {df[col.name].iloc[i]!r}")
            out[col.name] = s.astype(object)
            continue
        num = pd.to_numeric(values, errors="coerce")
        nonnum = num.isna() & values.notna()
        if nonnum.any():
            i = int(np.flatnonzero(nonnum.to_numpy())[0])
            raise DataError(f"{_where(source, i, csv_lines)}, column {col.name!r}: expected a number "
                            f"[{col.unit}], got {values.iloc[i]!r}")
        a = num.to_numpy(dtype=float)
        nan = ~np.isfinite(a)
        if nan.any():
            i = int(np.flatnonzero(nan)[0])
            raise DataError(f"{_where(source, i, csv_lines)}, column {col.name!r}: expected a finite value "
                            f"[{col.unit}], got {a[i]!r} (NaN, inf or empty cell)")
        oor = (a < col.lo) | (a > col.hi)
        if oor.any():
            i = int(np.flatnonzero(oor)[0])
            raise DataError(f"{_where(source, i, csv_lines)}, column {col.name!r}: value {a[i]:g} {col.unit} "
                            f"outside the allowed range [{col.lo:g}, {col.hi:g}] {col.unit} "
                            f"({np.count_nonzero(oor)} row(s) out of range)")
        out[col.name] = a
    if "time_s" in out.columns:
        _check_time(out, source, csv_lines)
    return out


def segments(df) -> np.ndarray:
    """Segment id (0, 1, ...) of every row: by ``segment`` if present, else by contiguous runs of ``kind``."""
    import pandas as pd

    n = len(df)
    if "segment" in df.columns:
        codes, _ = pd.factorize(df["segment"], sort=False)
        return codes.astype(np.int64)
    if "kind" in df.columns:
        k = df["kind"].to_numpy()
        change = np.empty(n, dtype=bool)
        change[0] = False
        change[1:] = k[1:] != k[:-1]
        return np.cumsum(change)
    return np.zeros(n, dtype=np.int64)


def _check_time(df, source: str, csv_lines: bool) -> None:
    t = df["time_s"].to_numpy(dtype=float)
    seg = segments(df)
    order = np.argsort(seg, kind="stable")
    ts, ss = t[order], seg[order]
    same = ss[1:] == ss[:-1]
    bad = same & (ts[1:] <= ts[:-1])
    if bad.any():
        j = int(np.flatnonzero(bad)[0])
        i_prev, i = int(order[j]), int(order[j + 1])
        what = "duplicated" if ts[j + 1] == ts[j] else "non-increasing"
        raise DataError(f"{_where(source, i, csv_lines)}, column 'time_s': {what} time within a segment: "
                        f"expected > {ts[j]:g} s (row {i_prev}), got {ts[j + 1]:g} s")


def _fmt(path: Path) -> str:
    ext = path.suffix.lower()
    if ext == ".csv":
        return "csv"
    if ext in (".parquet", ".pq"):
        return "parquet"
    raise DataError(f"{path}: unsupported file extension {ext!r}; expected '.csv', '.parquet' or '.pq'")


def load_dyno(path: str | os.PathLike, require: str | Sequence[str] = "fnn"):
    """Load and validate a dynamometer data file (CSV or Parquet by extension).

    Parameters
    ----------
    path : path-like
        ``.csv`` or ``.parquet`` / ``.pq`` file in the schema of this module.
    require : {"fnn", "rnn", "all"} or sequence of str
        Columns that must be present.

    Returns
    -------
    pandas.DataFrame
        The validated table (see :func:`validate_dyno`).

    Raises
    ------
    DataError
        The file does not exist or cannot be parsed, or the table violates the schema.
    """
    import pandas as pd

    path = Path(path)
    fmt = _fmt(path)
    if not path.is_file():
        raise DataError(f"{path}: no such data file")
    try:
        if fmt == "csv":
            df = pd.read_csv(path, skipinitialspace=True)
        else:
            df = pd.read_parquet(path)
    except Exception as exc:  # parser errors of pandas / pyarrow
        raise DataError(f"{path}: cannot read as {fmt}: {exc}") from exc
    return validate_dyno(df, source=str(path), require=require, csv_lines=(fmt == "csv"))


def save_dyno(df, path: str | os.PathLike, require: str | Sequence[str] = "fnn") -> Path:
    """Validate ``df`` and write it atomically as CSV or Parquet (by extension); return the path."""
    path = Path(path)
    fmt = _fmt(path)
    clean = validate_dyno(df, source=f"save_dyno({path})", require=require)
    with atomic_path(path) as tmp:
        if fmt == "csv":
            clean.to_csv(tmp, index=False, float_format="%.10g")
        else:
            clean.to_parquet(tmp, index=False)
    return path


def schema_markdown() -> str:
    """Return the column table of the schema as Markdown (used for docs/data-format.md)."""
    lines = ["| column | unit | allowed range | meaning |", "|---|---|---|---|"]
    for c in SCHEMA:
        rng = "steady \\| transient" if not c.numeric else f"[{c.lo:g}, {c.hi:g}]"
        lines.append(f"| `{c.name}` | {c.unit} | {rng} | {c.description} |")
    lines.append("| `segment` | - | any (optional) | recording id; rows with the same id form one time series |")
    return "\n".join(lines) + "\n"
