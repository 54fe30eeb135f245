r"""Drive cycles: the cycle type, the regulatory cycles, the case study, seeded traces and user CSV.

:class:`DriveCycle`, WHTC and US heavy-duty FTP import and denormalisation, the paper's case-study trace
and user traces from CSV.

A cycle is what the controllers follow: engine speed :math:`n_e(t)` [rpm], torque demand :math:`M(t)`
[N·m], a motoring flag and the fuel target :math:`w_{inj}^{trg}(t)` [mg/stroke] that gives the demanded
torque (from the engine envelope).  Normalised cycles (WHTC, FTP) need the engine's full-load curve,
motoring curve, torque-to-fuel inversion and characteristic speeds; they are passed in as an object that
satisfies the :class:`Envelope` protocol (``envelope=None`` means the default engine envelope
``lmpc.engine.envelope.default_envelope()``, imported lazily).

The package, one module per concept:

* :mod:`~lmpc.cycles.drive_cycle` -- the cycle type :class:`DriveCycle` (resampling, preview, summary,
  export) and the plant's speed range;
* :mod:`~lmpc.cycles.envelope` -- the :class:`Envelope` protocol, the default envelope, torque <-> fuel;
* :mod:`~lmpc.cycles.regulatory` -- the WHTC and the US heavy-duty FTP: tables, denormalisation rules;
* :mod:`~lmpc.cycles.case_study` -- the paper's case-study trace;
* :mod:`~lmpc.cycles.seeded` -- seeded held-out traces;
* :mod:`~lmpc.cycles.user_csv` -- user traces from CSV (cell checks in :mod:`~lmpc.cycles.files`);
* :mod:`~lmpc.cycles.load` -- :func:`load_cycle`, the one entry point.

This package's namespace is the public API (``lmpc.cycles.load_cycle``, ``lmpc.cycles.DriveCycle``, ...).
Only NumPy is imported at import time (pandas and matplotlib lazily).
"""

from __future__ import annotations

from .case_study import CaseStudySpec, case_study
from .drive_cycle import PLANT_N_MAX, PLANT_N_MIN, CyclePreview, DriveCycle
from .envelope import Envelope, EnvelopeNotAvailable, default_envelope, torque_for_fuel
from .load import NAMED_CYCLES, load_cycle
from .regulatory import (
    FTP_HELP,
    MOTORING_RULES,
    NTEST_RULES,
    NormalizedTable,
    default_ftp_path,
    denormalize_ftp,
    denormalize_whtc,
    ftp_test_speed,
    load_ftp,
    load_whtc,
    motoring_reference_torque,
    read_ftp_table,
    read_whtc_table,
    whtc_reference_speed,
)
from .seeded import seeded_trace
from .user_csv import load_user_csv

__all__ = [
    "CaseStudySpec",
    "CyclePreview",
    "DriveCycle",
    "Envelope",
    "EnvelopeNotAvailable",
    "FTP_HELP",
    "MOTORING_RULES",
    "NAMED_CYCLES",
    "NTEST_RULES",
    "NormalizedTable",
    "PLANT_N_MAX",
    "PLANT_N_MIN",
    "case_study",
    "default_envelope",
    "default_ftp_path",
    "denormalize_ftp",
    "denormalize_whtc",
    "ftp_test_speed",
    "load_cycle",
    "load_ftp",
    "load_user_csv",
    "load_whtc",
    "motoring_reference_torque",
    "read_ftp_table",
    "read_whtc_table",
    "seeded_trace",
    "torque_for_fuel",
    "whtc_reference_speed",
]
