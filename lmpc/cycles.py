r"""Drive cycles: :class:`DriveCycle`, WHTC and US heavy-duty FTP import, denormalisation, the paper's
case-study trace and user traces from CSV.

A cycle is what the controllers follow: engine speed :math:`n_e(t)` [rpm], torque demand :math:`M(t)`
[N·m], a motoring flag and the fuel target :math:`w_{inj}^{trg}(t)` [mg/stroke] that gives the demanded
torque (from the engine envelope).  Normalised cycles (WHTC, FTP) need the engine's full-load curve,
motoring curve, torque-to-fuel inversion and characteristic speeds; they are passed in as an object that
satisfies the :class:`Envelope` protocol (``envelope=None`` means the default engine envelope
``lmpc.engine.envelope.default_envelope()``, imported lazily).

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

Only NumPy is imported at import time (pandas and matplotlib lazily).
"""

from __future__ import annotations

import csv
import io
import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from .errors import ConfigurationError, DataError, DimensionError
from .signals import SignalSpec

#: Engine speed range of the plant [rpm] (plant spec section 2.2).
PLANT_N_MIN = 500.0
PLANT_N_MAX = 2000.0
#: Number of cylinders (fuel mass flow of a trace), plant parameter n_cyl.
N_CYL = 6

#: Signals of a cycle.
SIGNALS: tuple[SignalSpec, ...] = (
    SignalSpec("time_s", "s", 1.0),
    SignalSpec("speed_rpm", "rpm", 1500.0),
    SignalSpec("torque_nm", "N*m", 1000.0),
    SignalSpec("motoring", "-", 1.0),
    SignalSpec("fuel_mg", "mg/stroke", 100.0),
)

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


# ================================================================================================
# the envelope protocol


@runtime_checkable
class Envelope(Protocol):
    """What cycle denormalisation needs from the engine (implemented by ``lmpc.engine.envelope``).

    Attributes
    ----------
    n_idle, n_lo, n_pref, n_hi, n_95h : float
        Characteristic speeds [rpm] (PROVENANCE section 1.4 definitions).

    Methods take and return arrays (vectorised): ``max_torque(n_e)`` full-load torque [N·m],
    ``motoring_torque(n_e)`` motoring (drag) torque [N·m, negative], ``fuel_for_torque(n_e, torque)``
    injected fuel [mg/stroke] that gives ``torque`` at the calibrated airpath state (non-decreasing in
    torque).  An optional attribute ``n_max`` [rpm] bounds the power-curve search of the FTP test speed
    (default :data:`PLANT_N_MAX`).
    """

    n_idle: float
    n_lo: float
    n_pref: float
    n_hi: float
    n_95h: float

    def max_torque(self, n_e) -> np.ndarray: ...

    def motoring_torque(self, n_e) -> np.ndarray: ...

    def fuel_for_torque(self, n_e, torque) -> np.ndarray: ...


_ENVELOPE_MEMBERS = ("n_idle", "n_lo", "n_pref", "n_hi", "n_95h", "max_torque", "motoring_torque",
                     "fuel_for_torque")


class EnvelopeNotAvailable(ConfigurationError):
    """The default engine envelope (``lmpc.engine.envelope``) does not exist (yet) in this install."""


def default_envelope() -> Envelope:
    """The default engine envelope, ``lmpc.engine.envelope.default_envelope()`` (lazy import).

    Raises
    ------
    EnvelopeNotAvailable
        If that module or function does not exist.
    """
    import importlib

    try:
        _envelope_module = importlib.import_module("lmpc.engine.envelope")
    except ModuleNotFoundError as exc:
        if exc.name not in ("lmpc.engine.envelope",):
            raise
        raise EnvelopeNotAvailable(
            "envelope not available: the default engine envelope lmpc.engine.envelope.default_envelope() "
            "does not exist in this install yet; pass envelope=<an object with n_idle, n_lo, n_pref, n_hi, "
            "n_95h, max_torque(n), motoring_torque(n), fuel_for_torque(n, M)> (see lmpc.cycles.Envelope)"
        ) from None
    factory = getattr(_envelope_module, "default_envelope", None)
    if factory is None:
        raise EnvelopeNotAvailable("envelope not available: lmpc.engine.envelope has no default_envelope()")
    return factory()


def _resolve_envelope(envelope: Envelope | None) -> Envelope:
    env = default_envelope() if envelope is None else envelope
    missing = [m for m in _ENVELOPE_MEMBERS if not hasattr(env, m)]
    if missing:
        raise ConfigurationError(
            f"envelope of type {type(env).__name__} lacks {missing}; see lmpc.cycles.Envelope")
    return env


def _env_eval(fn: Callable, *args) -> np.ndarray:
    arrays = [np.asarray(a, dtype=float) for a in args]
    shape = np.broadcast_shapes(*(a.shape for a in arrays))
    out = np.asarray(fn(*arrays), dtype=float)
    if out.shape != shape:
        try:
            out = np.broadcast_to(out, shape).copy()
        except ValueError:
            raise DimensionError(f"envelope function {getattr(fn, '__name__', fn)!r} returned shape "
                                 f"{out.shape} for inputs of shape {shape}") from None
    return out


def torque_for_fuel(envelope: Envelope, n_e, fuel_mg, *, iterations: int = 60) -> np.ndarray:
    """Invert ``envelope.fuel_for_torque`` by bisection on [motoring torque, max torque] (vectorised).

    Fuel above the full-load fuel gives the full-load torque, fuel below the fuel at the motoring torque
    gives the motoring torque.
    """
    n = np.asarray(n_e, dtype=float)
    f = np.asarray(fuel_mg, dtype=float)
    n, f = np.broadcast_arrays(n, f)
    lo = _env_eval(envelope.motoring_torque, n)
    hi = _env_eval(envelope.max_torque, n)
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        above = _env_eval(envelope.fuel_for_torque, n, mid) >= f
        hi = np.where(above, mid, hi)
        lo = np.where(above, lo, mid)
    return 0.5 * (lo + hi)


# ================================================================================================
# DriveCycle


@dataclass(frozen=True)
class CyclePreview:
    """The next ``N`` samples of a cycle (held at the last value past its end); arrays of shape ``(N,)``."""

    time: np.ndarray
    n_e: np.ndarray
    torque: np.ndarray | None
    motoring: np.ndarray
    w_inj_trg: np.ndarray


@dataclass
class DriveCycle:
    """A speed/torque/fuel trace on a strictly increasing time grid.

    Attributes
    ----------
    time : ndarray, shape (T,)
        Time [s], strictly increasing.
    n_e : ndarray, shape (T,)
        Engine speed [rpm].
    torque : ndarray, shape (T,) or None
        Torque demand [N·m] (negative at motoring points); ``None`` for traces defined in fuel without
        an envelope to convert fuel to torque.
    motoring : ndarray of bool, shape (T,)
        Motoring points (no fuel, the engine is dragged).
    w_inj_trg : ndarray, shape (T,)
        Fuel target [mg/stroke] for the demanded torque (0 at motoring points).
    name : str
        Short name.
    provenance : dict
        Where the data came from and what was done to it (source, file hashes, rules, clipping).
    """

    time: np.ndarray
    n_e: np.ndarray
    torque: np.ndarray | None
    motoring: np.ndarray
    w_inj_trg: np.ndarray
    name: str = "cycle"
    provenance: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.time = np.asarray(self.time, dtype=float)
        if self.time.ndim != 1 or self.time.size < 2:
            raise DimensionError(f"DriveCycle {self.name!r}: time must be 1-D with >= 2 samples, "
                                 f"got shape {self.time.shape}")
        T = self.time.size
        self.n_e = np.asarray(self.n_e, dtype=float)
        self.w_inj_trg = np.asarray(self.w_inj_trg, dtype=float)
        self.motoring = np.asarray(self.motoring, dtype=bool)
        if self.torque is not None:
            self.torque = np.asarray(self.torque, dtype=float)
        for label, arr in (("n_e", self.n_e), ("w_inj_trg", self.w_inj_trg), ("motoring", self.motoring),
                           ("torque", self.torque)):
            if arr is not None and arr.shape != (T,):
                raise DimensionError(f"DriveCycle {self.name!r}: {label} has shape {arr.shape}, "
                                     f"expected ({T},) like time")
        for label, arr in (("time", self.time), ("n_e", self.n_e), ("w_inj_trg", self.w_inj_trg),
                           ("torque", self.torque)):
            if arr is not None and not np.all(np.isfinite(arr)):
                i = int(np.flatnonzero(~np.isfinite(arr))[0])
                raise ConfigurationError(f"DriveCycle {self.name!r}: {label}[{i}] is not finite")
        if np.any(np.diff(self.time) <= 0):
            i = int(np.flatnonzero(np.diff(self.time) <= 0)[0]) + 1
            raise ConfigurationError(f"DriveCycle {self.name!r}: time must be strictly increasing; "
                                     f"time[{i}] = {self.time[i]} <= time[{i - 1}] = {self.time[i - 1]}")
        self.provenance = dict(self.provenance)

    # basic properties -------------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.time.size)

    @property
    def duration(self) -> float:
        """``time[-1] - time[0]`` [s]."""
        return float(self.time[-1] - self.time[0])

    @property
    def dt(self) -> float:
        """Median sample interval [s]."""
        return float(np.median(np.diff(self.time)))

    # resampling -------------------------------------------------------------------------------------
    def resample(self, dt: float) -> DriveCycle:
        """The cycle on the uniform grid ``time[0] + k*dt`` up to ``time[-1]`` (e.g. 0.1, 0.02, 0.005 s).

        Interpolation: linear for ``n_e``, ``torque`` and ``w_inj_trg``; previous-sample hold for
        ``motoring`` (the flag changes at the source sample where it changes).  A grid point closer than
        1e-9·dt to ``time[-1]`` is taken as the end.
        """
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise ConfigurationError(f"resample: dt must be a positive number of seconds, got {dt!r}")
        if dt > self.duration:
            raise ConfigurationError(f"resample: dt = {dt} s is longer than the cycle ({self.duration} s)")
        n = int(math.floor(self.duration / dt + 1e-9)) + 1
        t = self.time[0] + dt * np.arange(n)
        t[-1] = min(t[-1], self.time[-1])
        idx = np.searchsorted(self.time, t + 1e-9 * dt, side="right") - 1
        idx = np.clip(idx, 0, self.time.size - 1)
        prov = dict(self.provenance)
        prov["resampled"] = {"dt_s": float(dt), "from_dt_s": self.dt,
                             "interpolation": "linear (n_e, torque, w_inj_trg); previous-sample hold "
                                              "(motoring)"}
        return DriveCycle(
            time=t,
            n_e=np.interp(t, self.time, self.n_e),
            torque=None if self.torque is None else np.interp(t, self.time, self.torque),
            motoring=self.motoring[idx],
            w_inj_trg=np.interp(t, self.time, self.w_inj_trg),
            name=self.name,
            provenance=prov,
        )

    def preview(self, k: int, N: int) -> CyclePreview:
        """Samples ``k, k+1, ..., k+N-1`` (the current one and the next ``N-1``), held at the last sample
        past the end; times past the end continue with the last interval."""
        if not isinstance(k, (int, np.integer)) or k < 0:
            raise ConfigurationError(f"preview: k must be an integer >= 0, got {k!r}")
        if not isinstance(N, (int, np.integer)) or N < 1:
            raise ConfigurationError(f"preview: N must be an integer >= 1, got {N!r}")
        j = np.arange(k, k + N)
        last = self.time.size - 1
        jc = np.minimum(j, last)
        t = np.where(j <= last, self.time[jc], self.time[-1] + (j - last) * (self.time[-1] - self.time[-2]))
        return CyclePreview(
            time=t,
            n_e=self.n_e[jc],
            torque=None if self.torque is None else self.torque[jc],
            motoring=self.motoring[jc],
            w_inj_trg=self.w_inj_trg[jc],
        )

    # export -----------------------------------------------------------------------------------------
    def to_pandas(self):
        """A DataFrame with columns ``time_s, speed_rpm, torque_nm, motoring, fuel_mg`` (pandas, lazily).

        The column names are those of the user-CSV layout, so ``to_pandas().to_csv(path, index=False)``
        can be read back with :func:`load_cycle`.
        """
        import pandas as pd

        data = {"time_s": self.time, "speed_rpm": self.n_e}
        if self.torque is not None:
            data["torque_nm"] = self.torque
        data["motoring"] = self.motoring.astype(int)
        data["fuel_mg"] = self.w_inj_trg
        df = pd.DataFrame(data)
        df.attrs["name"] = self.name
        df.attrs["provenance"] = self.provenance
        return df

    def to_csv(self, path: str | PathLike) -> Path:
        """Write the user-CSV layout (``time_s, speed_rpm, [torque_nm,] motoring, fuel_mg``) atomically."""
        from .io import write_text_atomic

        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        cols = ["time_s", "speed_rpm"] + (["torque_nm"] if self.torque is not None else []) + ["motoring",
                                                                                             "fuel_mg"]
        w.writerow(cols)
        for i in range(len(self)):
            row = [repr(float(self.time[i])), repr(float(self.n_e[i]))]
            if self.torque is not None:
                row.append(repr(float(self.torque[i])))
            row += [int(self.motoring[i]), repr(float(self.w_inj_trg[i]))]
            w.writerow(row)
        return write_text_atomic(path, buf.getvalue())

    def summary(self, n_cyl: int = N_CYL) -> dict[str, Any]:
        r"""Key figures of the trace (a JSON-friendly dict).

        Work and fuel are trapezoidal integrals over time: brake work
        :math:`\int M\,\pi n_e/30\,dt` split in positive and negative parts [kWh]; fuel
        :math:`\int 10^{-3} w_{inj}\,n_e/120\,n_{cyl}\,dt` [g].  Motoring share is time-weighted
        (each sample weighs the interval to the next one, previous-sample hold).
        """
        t = self.time
        w = np.diff(t)
        w = np.append(w, 0.0)
        out: dict[str, Any] = {
            "name": self.name,
            "n_samples": len(self),
            "dt_s": self.dt,
            "t_start_s": float(t[0]),
            "duration_s": self.duration,
            "speed_mean_rpm": _tmean(t, self.n_e),
            "speed_min_rpm": float(self.n_e.min()),
            "speed_max_rpm": float(self.n_e.max()),
            "motoring_share": float(np.sum(w * self.motoring) / max(self.duration, 1e-300)),
            "fuel_mean_mg": _tmean(t, self.w_inj_trg),
            "fuel_max_mg": float(self.w_inj_trg.max()),
            "fuel_total_g": _trapz(1e-3 * self.w_inj_trg * self.n_e / 120.0 * n_cyl, t),
        }
        if self.torque is not None:
            P = self.torque * np.pi * self.n_e / 30.0  # W
            out.update({
                "torque_mean_nm": _tmean(t, self.torque),
                "torque_min_nm": float(self.torque.min()),
                "torque_max_nm": float(self.torque.max()),
                "power_max_kw": float(P.max() / 1e3),
                "work_positive_kwh": _trapz(np.maximum(P, 0.0), t) / 3.6e6,
                "work_negative_kwh": _trapz(np.minimum(P, 0.0), t) / 3.6e6,
            })
        else:
            out.update({"torque_mean_nm": None, "torque_min_nm": None, "torque_max_nm": None,
                        "power_max_kw": None, "work_positive_kwh": None, "work_negative_kwh": None})
        src = self.provenance.get("source")
        if src:
            out["source"] = src
        for key in ("speed_clipped_samples", "assumption"):
            if key in self.provenance:
                out[key] = self.provenance[key]
        return out


def _trapz(y: np.ndarray, x: np.ndarray) -> float:
    return float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(x)))


def _tmean(t: np.ndarray, y: np.ndarray) -> float:
    return _trapz(y, t) / float(t[-1] - t[0])


# ================================================================================================
# denormalisation


def whtc_reference_speed(speed_pct, envelope: Envelope) -> np.ndarray:
    r"""GTR No. 4 reference speed [rpm]:
    :math:`n_{norm}/100\,(0.45 n_{lo} + 0.45 n_{pref} + 0.1 n_{hi} - n_{idle})\cdot 2.0327 + n_{idle}`."""
    e = envelope
    span = (0.45 * e.n_lo + 0.45 * e.n_pref + 0.1 * e.n_hi - e.n_idle) * WHTC_SPEED_FACTOR
    return np.asarray(speed_pct, dtype=float) / 100.0 * span + e.n_idle


MOTORING_RULES = ("mapped", "minus40", "idle-nhi")


def motoring_reference_torque(n_e, envelope: Envelope, rule: str = "mapped") -> np.ndarray:
    """Reference torque at motoring points [N·m] (PROVENANCE section 1.4; from memory there, see it).

    ``rule``: ``'mapped'`` (b, default) the mapped motoring torque at that speed; ``'minus40'`` (a)
    −40 % of the positive torque available at that speed; ``'idle-nhi'`` (c) the motoring torque at
    n_idle and at n_hi, linearly interpolated in speed (held outside).
    """
    n = np.asarray(n_e, dtype=float)
    if rule == "mapped":
        return _env_eval(envelope.motoring_torque, n)
    if rule == "minus40":
        return -0.4 * _env_eval(envelope.max_torque, n)
    if rule == "idle-nhi":
        m = _env_eval(envelope.motoring_torque, np.array([envelope.n_idle, envelope.n_hi]))
        return np.interp(n, [envelope.n_idle, envelope.n_hi], m)
    raise ConfigurationError(f"motoring_rule must be one of {MOTORING_RULES}, got {rule!r}")


def _clip_speed(n: np.ndarray) -> tuple[np.ndarray, int]:
    clipped = int(np.count_nonzero((n < PLANT_N_MIN) | (n > PLANT_N_MAX)))
    return np.clip(n, PLANT_N_MIN, PLANT_N_MAX), clipped


def _fuel_targets(envelope: Envelope, n: np.ndarray, torque: np.ndarray, motoring: np.ndarray) -> np.ndarray:
    fired = ~motoring
    fuel = np.zeros_like(n)
    if np.any(fired):
        fuel[fired] = _env_eval(envelope.fuel_for_torque, n[fired], torque[fired])
    return fuel


def denormalize_whtc(t, speed_pct, torque_pct, motoring, envelope: Envelope, *, motoring_rule: str = "mapped",
                     name: str = "whtc", provenance: Mapping[str, Any] | None = None) -> DriveCycle:
    """Denormalise a WHTC-style table (GTR No. 4 rules, module docstring) into a :class:`DriveCycle`.

    Reference speeds are clipped to the plant's 500–2000 rpm range (count in
    ``provenance['speed_clipped_samples']``); ``torque_pct`` is ignored on motoring rows.
    """
    env = _resolve_envelope(envelope)
    motoring = np.asarray(motoring, dtype=bool)
    n, clipped = _clip_speed(whtc_reference_speed(speed_pct, env))
    tq = np.nan_to_num(np.asarray(torque_pct, dtype=float), nan=0.0) / 100.0 * _env_eval(env.max_torque, n)
    tq = np.where(motoring, motoring_reference_torque(n, env, motoring_rule), tq)
    fuel = _fuel_targets(env, n, tq, motoring)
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
    env = _resolve_envelope(envelope)
    hi = float(n_max if n_max is not None else getattr(env, "n_max", PLANT_N_MAX))
    lo = float(env.n_idle)
    if not hi > lo:
        raise ConfigurationError(f"ftp_test_speed: n_max = {hi} must exceed n_idle = {lo}")
    n = np.linspace(lo, hi, int(math.ceil((hi - lo) / step_rpm)) + 1)
    P = _env_eval(env.max_torque, n) * np.pi * n / 30.0
    i_p = int(np.argmax(P))
    s = (n / n[i_p]) ** 2 + (P / P[i_p]) ** 2
    if rule == "max-sum-squares":
        return float(n[int(np.argmax(s))])  # argmax returns the first (lowest) maximiser
    if rule == "98pct":
        ok = np.flatnonzero(s >= 0.98 * s.max())
        return float(0.5 * (n[ok[0]] + n[ok[-1]]))
    raise ConfigurationError(f"ntest_rule must be one of {NTEST_RULES}, got {rule!r}")


def denormalize_ftp(t, speed_pct, torque_pct, motoring, envelope: Envelope, *, n_test: float | None = None,
                    ntest_rule: str = "max-sum-squares", name: str = "ftp",
                    provenance: Mapping[str, Any] | None = None) -> DriveCycle:
    """Denormalise an FTP-style table (40 CFR 1065.610 rules, module docstring) into a :class:`DriveCycle`.

    ``n_test`` overrides the maximum test speed computed by :func:`ftp_test_speed`.  Motoring points get
    the mapped motoring torque at their speed and 0 mg of fuel.
    """
    env = _resolve_envelope(envelope)
    f_ntest = float(n_test) if n_test is not None else ftp_test_speed(env, ntest_rule)
    if not f_ntest > env.n_idle:
        raise ConfigurationError(f"n_test = {f_ntest} rpm must exceed n_idle = {env.n_idle} rpm")
    motoring = np.asarray(motoring, dtype=bool)
    n_ref = np.asarray(speed_pct, dtype=float) / 100.0 * (f_ntest - env.n_idle) + env.n_idle
    n, clipped = _clip_speed(n_ref)
    tq = np.nan_to_num(np.asarray(torque_pct, dtype=float), nan=0.0) / 100.0 * _env_eval(env.max_torque, n)
    tq = np.where(motoring, motoring_reference_torque(n, env, "mapped"), tq)
    fuel = _fuel_targets(env, n, tq, motoring)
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


# ================================================================================================
# file readers


def _read_text(path: Path) -> str:
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise ConfigurationError(f"cycle file {str(path)!r} does not exist") from None
    except UnicodeDecodeError as exc:
        raise DataError(f"{path}: not a UTF-8 text file ({exc})") from None
    return text


def _num(path: Path, row: int, line: int, col: str, cell: str, *, allow_empty: bool = False) -> float:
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


def _check_time(path: Path, t: Sequence[float], lines: Sequence[int], col: str = "time_s") -> None:
    for i in range(1, len(t)):
        if not t[i] > t[i - 1]:
            raise DataError(f"{path}: row {i + 1} (line {lines[i]}), column {col!r}: time {t[i]} is not "
                            f"greater than the previous time {t[i - 1]} (time must be strictly increasing)")


def _check_range(path: Path, values: Sequence[float], lines: Sequence[int], col: str, lo: float, hi: float,
                 what: str = "") -> None:
    for i, v in enumerate(values):
        if not math.isnan(v) and not lo <= v <= hi:
            raise DataError(f"{path}: row {i + 1} (line {lines[i]}), column {col!r}: value {v} is out of range "
                            f"[{lo}, {hi}]{what}")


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
    from .io import sha256_file

    if path is None:
        from .paths import cycle_file

        path = cycle_file("whtc.csv")
    path = Path(path)
    text = _read_text(path)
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
    t, sp, tq, mot, lines = [], [], [], [], []
    for r, (ln, cells) in enumerate(rows[1:], start=1):
        if len(cells) < len(header):
            raise DataError(f"{path}: row {r} (line {ln}), column {header[len(cells)]!r}: missing value")
        m = _num(path, r, ln, "motoring", cells[ix["motoring"]])
        if m not in (0.0, 1.0):
            raise DataError(f"{path}: row {r} (line {ln}), column 'motoring': expected 0 or 1, got {m}")
        t.append(_num(path, r, ln, "t_s", cells[ix["t_s"]]))
        sp.append(_num(path, r, ln, "speed_pct", cells[ix["speed_pct"]]))
        tq.append(_num(path, r, ln, "torque_pct", cells[ix["torque_pct"]], allow_empty=bool(m)))
        mot.append(bool(m))
        lines.append(ln)
    _check_time(path, t, lines, "t_s")
    _check_range(path, sp, lines, "speed_pct", 0.0, 105.0)
    _check_range(path, tq, lines, "torque_pct", 0.0, 100.0)
    return NormalizedTable(np.array(t), np.array(sp), np.array(tq), np.array(mot), path, sha256_file(path))


_SPLIT = re.compile(r"[,;\s]+")


def read_ftp_table(path: str | PathLike) -> NormalizedTable:
    """Read a table in the layout of 40 CFR 86 Appendix I (f)(2): time [s], % speed, % torque.

    One record per line; separators: whitespace, commas, semicolons or tabs.  Lines before the first
    numeric record (headers, titles) and lines starting with ``#`` are skipped; ``M``/``m`` in the torque
    column marks motoring.  Ranges checked: speed −5…110 %, torque 0…100 %, time strictly increasing.
    """
    from .io import sha256_file

    path = Path(path)
    text = _read_text(path)
    t, sp, tq, mot, lines = [], [], [], [], []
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
        t.append(_num(path, r, ln, "time_s", tokens[0]))
        sp.append(_num(path, r, ln, "speed_pct", tokens[1]))
        if tokens[2] in ("M", "m"):
            tq.append(math.nan)
            mot.append(True)
        else:
            tq.append(_num(path, r, ln, "torque_pct", tokens[2]))
            mot.append(False)
        lines.append(ln)
    if len(t) < 2:
        raise DataError(f"{path}: row 1, column 'time_s': fewer than 2 numeric records found")
    _check_time(path, t, lines, "time_s")
    _check_range(path, sp, lines, "speed_pct", -5.0, 110.0)
    _check_range(path, tq, lines, "torque_pct", 0.0, 100.0)
    return NormalizedTable(np.array(t), np.array(sp), np.array(tq), np.array(mot), path, sha256_file(path))


def _prepend_idle(tab: NormalizedTable) -> NormalizedTable:
    if tab.t[0] <= 0:
        return tab
    return NormalizedTable(np.r_[0.0, tab.t], np.r_[0.0, tab.speed_pct], np.r_[0.0, tab.torque_pct],
                           np.r_[False, tab.motoring], tab.path, tab.sha256)


def load_whtc(envelope: Envelope | None = None, *, path: str | PathLike | None = None,
              motoring_rule: str = "mapped", prepend_t0: bool = True) -> DriveCycle:
    """The WHTC (UN GTR No. 4) denormalised for ``envelope`` (provenance: ``lmpc/resources/cycles/PROVENANCE.md``).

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
    from .paths import cycle_file

    return cycle_file("ftp_hd.csv")


def load_ftp(path: str | PathLike | None = None, envelope: Envelope | None = None, *,
             n_test: float | None = None, ntest_rule: str = "max-sum-squares",
             prepend_t0: bool = True) -> DriveCycle:
    """The US heavy-duty FTP from a table in the 40 CFR 86 Appendix I (f)(2) layout, denormalised.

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


# ================================================================================================
# the case-study trace


@dataclass(frozen=True)
class CaseStudySpec:
    """The paper's section IV-A trace (a fuel tip-in, a tip-out, then a speed ramp), **our numbers**.

    The paper gives no values.  Defaults: 1200 rpm at 100 mg/stroke (a steady state of plant spec
    section 5.3, ≈ 760 N·m); tip-in to 150 mg at 5 s (the §5.4 fuel step, λ_O dips to ≈ 1.42: the
    transient smoke puff); tip-out back to 100 mg at 15 s; at 25–35 s a speed ramp 1200 → 1500 rpm at
    100 mg; hold to 50 s.  Tip-in and tip-out are 0.2 s linear ramps (no discontinuity to resample).
    """

    n_base_rpm: float = 1200.0
    n_end_rpm: float = 1500.0
    fuel_base_mg: float = 100.0
    fuel_tip_mg: float = 150.0
    t_tip_in_s: float = 5.0
    t_tip_out_s: float = 15.0
    t_ramp_start_s: float = 25.0
    t_ramp_end_s: float = 35.0
    duration_s: float = 50.0
    edge_s: float = 0.2
    dt_s: float = 0.1

    def breakpoints(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Piecewise-linear breakpoints ``(t, n_e, fuel)``."""
        s = self
        times = [0.0, s.t_tip_in_s, s.t_tip_in_s + s.edge_s, s.t_tip_out_s, s.t_tip_out_s + s.edge_s,
                 s.t_ramp_start_s, s.t_ramp_end_s, s.duration_s]
        if any(b <= a for a, b in zip(times, times[1:])) or s.edge_s <= 0:
            raise ConfigurationError(f"case-study breakpoints must be strictly increasing, got {times}")
        n = [s.n_base_rpm] * 6 + [s.n_end_rpm, s.n_end_rpm]
        f = [s.fuel_base_mg, s.fuel_base_mg, s.fuel_tip_mg, s.fuel_tip_mg] + [s.fuel_base_mg] * 4
        return np.array(times), np.array(n), np.array(f)


def case_study(envelope: Envelope | None = None, spec: CaseStudySpec | None = None, *,
               use_default_envelope: bool = True) -> DriveCycle:
    """The paper's case-study trace (:class:`CaseStudySpec`), defined in speed and fuel directly.

    The torque demand is derived from the fuel by inverting ``envelope.fuel_for_torque``
    (:func:`torque_for_fuel`).  With ``envelope=None`` the default envelope is used when it exists
    (``use_default_envelope``); otherwise ``torque`` is ``None`` (the trace needs no envelope).
    """
    spec = spec or CaseStudySpec()
    for name in ("n_base_rpm", "n_end_rpm"):
        v = getattr(spec, name)
        if not PLANT_N_MIN <= v <= PLANT_N_MAX:
            raise ConfigurationError(f"CaseStudySpec.{name} = {v} is outside {PLANT_N_MIN}-{PLANT_N_MAX} rpm")
    for name in ("fuel_base_mg", "fuel_tip_mg"):
        v = getattr(spec, name)
        if not 0 <= v <= 250:
            raise ConfigurationError(f"CaseStudySpec.{name} = {v} is outside 0-250 mg/stroke")
    if not spec.dt_s > 0:
        raise ConfigurationError(f"CaseStudySpec.dt_s must be > 0, got {spec.dt_s}")
    tb, nb, fb = spec.breakpoints()
    K = int(round(spec.duration_s / spec.dt_s))
    t = np.arange(K + 1) * spec.dt_s
    n = np.interp(t, tb, nb)
    fuel = np.interp(t, tb, fb)
    env = envelope
    if env is None and use_default_envelope:
        try:
            env = default_envelope()
        except EnvelopeNotAvailable:
            env = None
    torque = None if env is None else torque_for_fuel(_resolve_envelope(env), n, fuel)
    prov = {
        "source": "case-study trace of Zhang et al. ACC 2024 section IV-A (tip-in, tip-out, speed ramp); "
                  "numbers chosen by lmpc (see lmpc.cycles.CaseStudySpec)",
        "spec": {k: getattr(spec, k) for k in spec.__dataclass_fields__},
        "torque": "from fuel via the envelope" if torque is not None else "not available (no envelope)",
    }
    return DriveCycle(t, n, torque, np.zeros(t.size, bool), fuel, name="case-study", provenance=prov)


# ================================================================================================
# a seeded held-out trace


def seeded_trace(seed: int, duration_s: float = 600.0, *, envelope: Envelope | None = None,
                 dt_s: float = 1.0, speed_rpm: tuple[float, float] = (650.0, 1850.0),
                 hold_s: tuple[float, float] = (2.0, 12.0), ramp_s: tuple[float, float] = (1.0, 6.0),
                 motoring_share: float = 0.12) -> DriveCycle:
    """A seeded random speed/load trace for held-out closed-loop tests (no tuning has seen it).

    Segments of a hold (``hold_s``) after a linear ramp (``ramp_s``) to a new speed drawn uniformly in
    ``speed_rpm`` and a new load drawn from a mix of part load (torque 5–60 % of full load), high load
    (60–100 %) and motoring (``motoring_share``).  The torque in % of the full-load torque at that speed
    is turned into N·m and fuel through the envelope, as in the user-CSV layout (``to_csv`` writes it).
    The same ``seed`` always gives the same trace.
    """
    if not (isinstance(seed, (int, np.integer)) and seed >= 0):
        raise ConfigurationError(f"seeded_trace: seed must be an integer >= 0, got {seed!r}")
    if not (math.isfinite(duration_s) and 10.0 <= duration_s <= 7200.0):
        raise ConfigurationError(f"seeded_trace: duration_s must be within 10-7200 s, got {duration_s!r}")
    if not (PLANT_N_MIN <= speed_rpm[0] < speed_rpm[1] <= PLANT_N_MAX):
        raise ConfigurationError(f"seeded_trace: speed_rpm must be an increasing pair within "
                                 f"{PLANT_N_MIN}-{PLANT_N_MAX} rpm, got {speed_rpm!r}")
    rng = np.random.default_rng(int(seed))
    tb, nb, qb, mb = [0.0], [800.0], [10.0], [False]
    while tb[-1] < duration_s:
        ramp = rng.uniform(*ramp_s)
        hold = rng.uniform(*hold_s)
        n_new = rng.uniform(*speed_rpm)
        draw = rng.uniform()
        mot = draw < motoring_share
        q_new = 0.0 if mot else (rng.uniform(60.0, 100.0) if draw > 0.8 else rng.uniform(5.0, 60.0))
        tb += [tb[-1] + ramp, tb[-1] + ramp + hold]
        nb += [n_new, n_new]
        qb += [q_new, q_new]
        mb += [mot, mot]
    t = np.arange(0.0, duration_s + 1e-9, dt_s)
    n = np.interp(t, tb, nb)
    q = np.interp(t, tb, qb)
    mot_idx = np.searchsorted(np.array(tb), t, side="right") - 1
    motoring = np.array(mb)[np.clip(mot_idx, 0, len(mb) - 1)] & (q <= 0.0)
    env = _resolve_envelope(envelope)
    m_max = _env_eval(env.max_torque, n)
    m_mot = _env_eval(env.motoring_torque, n)
    torque = np.where(motoring, m_mot, q / 100.0 * m_max)
    fuel = _fuel_targets(env, n, torque, motoring)
    prov = {"source": f"lmpc.cycles.seeded_trace(seed={int(seed)}, duration_s={duration_s})",
            "note": "a random speed/load trace made by lmpc for held-out tests; not a regulatory cycle"}
    return DriveCycle(t, n, torque, motoring, fuel, name=f"seeded-{int(seed)}", provenance=prov)


# ================================================================================================
# user CSV


def load_user_csv(path: str | PathLike, envelope: Envelope | None = None, *, name: str | None = None,
                  torque_tolerance: float = 0.01) -> DriveCycle:
    """A user trace from CSV.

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
    text = _read_text(path)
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
            mot = _num(path, r, ln, "motoring", cell("motoring"))
            if mot not in (0.0, 1.0):
                raise DataError(f"{path}: row {r} (line {ln}), column 'motoring': expected 0 or 1, got {mot}")
        data["motoring"].append(mot)
        data["time_s"].append(_num(path, r, ln, "time_s", cell("time_s")))
        data["speed_rpm"].append(_num(path, r, ln, "speed_rpm", cell("speed_rpm")))
        data["torque"].append(_num(path, r, ln, torque_col, cell(torque_col), allow_empty=bool(mot))
                              if torque_col else math.nan)
        data["fuel_mg"].append(_num(path, r, ln, "fuel_mg", cell("fuel_mg"), allow_empty=bool(mot))
                               if has_fuel else math.nan)
        lines.append(ln)
    if len(lines) < 2:
        raise DataError(f"{path}: row 1, column 'time_s': need at least 2 data rows, got {len(lines)}")
    _check_time(path, data["time_s"], lines)
    _check_range(path, data["speed_rpm"], lines, "speed_rpm", PLANT_N_MIN, PLANT_N_MAX, " (the plant's speed range)")
    if torque_col == "torque_pct":
        _check_range(path, data["torque"], lines, "torque_pct", 0.0, 100.0)
    elif torque_col == "torque_nm":
        _check_range(path, data["torque"], lines, "torque_nm", -5000.0, 5000.0)
    if has_fuel:
        _check_range(path, data["fuel_mg"], lines, "fuel_mg", 0.0, 250.0, " (the plant's fuel range)")
    t = np.array(data["time_s"])
    n = np.array(data["speed_rpm"])
    motoring = np.array(data["motoring"], dtype=bool)
    raw_tq = np.array(data["torque"])
    prov: dict[str, Any] = {"source": f"user CSV {path}", "file": str(path), "columns": header}
    from .io import sha256_file

    prov["sha256"] = sha256_file(path)

    env: Envelope | None
    if torque_col is not None:
        env = _resolve_envelope(envelope)
    elif envelope is not None:
        env = _resolve_envelope(envelope)
    else:
        try:
            env = default_envelope()
        except EnvelopeNotAvailable:
            env = None

    torque: np.ndarray | None
    if torque_col is not None and env is not None:
        m_max = _env_eval(env.max_torque, n)
        m_mot = _env_eval(env.motoring_torque, n)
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
        fuel = np.array(data["fuel_mg"]) if has_fuel else _fuel_targets(env, n, torque, motoring)
        prov["torque"] = f"from column {torque_col!r}"
    else:
        fuel = np.array(data["fuel_mg"])
        torque = None
        if env is not None:
            torque = torque_for_fuel(env, n, fuel)
            torque = np.where(motoring, _env_eval(env.motoring_torque, n), torque)
        prov["torque"] = "from fuel via the envelope" if torque is not None else "not available (no envelope)"
    fuel = np.where(motoring, 0.0, np.nan_to_num(fuel, nan=0.0))
    return DriveCycle(t, n, torque, motoring, fuel, name=name or path.stem, provenance=prov)


# ================================================================================================
# one entry point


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
    first = next((ln for ln in _read_text(path).splitlines() if ln.strip() and not ln.lstrip().startswith("#")),
                 "")
    # the user layout is recognised by its named columns (a time column called e.g. "t" is then reported as
    # a missing 'time_s' column by load_user_csv, not as an FTP table with a bad 'speed_pct')
    header = {c.strip().lower() for c in re.split(r"[,;\t]", first)}
    if "time_s" in header or header & {"speed_rpm", "torque_nm", "torque_pct", "fuel_mg", "motoring"} \
            and "speed_pct" not in header:
        return load_user_csv(path, envelope, **options)
    return load_ftp(path, envelope, **options)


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
