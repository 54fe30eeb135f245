"""One entry point: :func:`load_cycle` by name (WHTC, FTP, case study, seeded trace) or from a file."""

from __future__ import annotations

import re
from os import PathLike
from pathlib import Path
from typing import Any

from ..errors import ConfigurationError
from .case_study import case_study
from .drive_cycle import DriveCycle
from .envelope import Envelope
from .files import read_text
from .regulatory import load_ftp, load_whtc
from .seeded import seeded_trace
from .user_csv import load_user_csv

__all__ = ["NAMED_CYCLES", "load_cycle"]

NAMED_CYCLES = ("whtc", "ftp", "case-study")


def load_cycle(name_or_path: str | PathLike, envelope: Envelope | None = None, *,
               ftp_path: str | PathLike | None = None, **options: Any) -> DriveCycle:
    """Load a cycle by name (``'whtc'``, ``'ftp'``, ``'case-study'``, ``'seeded-SEED'``) or from a file path.

    Parameters
    ----------
    name_or_path : str or path
        A name of :data:`NAMED_CYCLES`, ``'seeded-SEED'`` (:func:`seeded_trace`, 600 s) or a CSV path: the user layout (a header with ``time_s``;
        :func:`load_user_csv`) or else the FTP layout (:func:`read_ftp_table`).
    envelope : Envelope, optional
        Engine envelope; ``None`` = the default engine envelope.
    ftp_path : path, optional
        For ``'ftp'``: the table file (default :func:`default_ftp_path`).
    **options
        Passed to :func:`load_whtc`, :func:`load_ftp`, :func:`case_study` or :func:`load_user_csv`.
    """
    key = str(name_or_path).strip().lower() if isinstance(name_or_path, str) else None
    if key == "whtc":
        return load_whtc(envelope, **options)
    if key == "ftp":
        return load_ftp(ftp_path, envelope, **options)
    if key in ("case-study", "case_study", "casestudy"):
        return case_study(envelope, **options)
    seeded = re.fullmatch(r"seeded-(\d+)", key or "")
    if seeded:
        return seeded_trace(int(seeded.group(1)), envelope=envelope, **options)
    path = Path(name_or_path)
    if not path.is_file():
        raise ConfigurationError(f"unknown cycle {str(name_or_path)!r}: not one of {list(NAMED_CYCLES)} and "
                                 "not an existing file")
    first = next((ln for ln in read_text(path).splitlines() if ln.strip() and not ln.lstrip().startswith("#")),
                 "")
    # the user layout is recognised by its named columns (a time column called e.g. "t" is then reported as
    # a missing 'time_s' column by load_user_csv, not as an FTP table with a bad 'speed_pct')
    header = {c.strip().lower() for c in re.split(r"[,;\t]", first)}
    if "time_s" in header or header & {"speed_rpm", "torque_nm", "torque_pct", "fuel_mg", "motoring"} \
            and "speed_pct" not in header:
        return load_user_csv(path, envelope, **options)
    return load_ftp(path, envelope, **options)
