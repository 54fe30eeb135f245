"""The cycle type :class:`DriveCycle` (a speed/torque/fuel trace), its preview and the plant's speed range."""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigurationError, DimensionError
from ..signals import SignalSpec

__all__ = ["PLANT_N_MIN", "PLANT_N_MAX", "N_CYL", "SIGNALS", "CyclePreview", "DriveCycle"]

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
        """Return the cycle on the uniform grid ``time[0] + k*dt`` up to ``time[-1]`` (e.g. 0.1, 0.02, 0.005 s).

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

    def excerpt(self, t0: float, t1: float) -> DriveCycle:
        """Return the samples with ``t0 <= time <= t1``, the time shifted to start at 0.

        ``name`` is kept; ``provenance`` gains ``excerpt_s = [t0, t1]``.

        Raises
        ------
        ConfigurationError
            If ``t0 > t1`` or fewer than two samples fall in the window.
        """
        if not (math.isfinite(t0) and math.isfinite(t1)) or t0 > t1:
            raise ConfigurationError(f"excerpt: expected finite t0 <= t1 [s], got t0={t0!r}, t1={t1!r}")
        m = (self.time >= t0) & (self.time <= t1)
        if int(m.sum()) < 2:
            raise ConfigurationError(f"excerpt: the window [{t0:g}, {t1:g}] s holds {int(m.sum())} sample(s) of "
                                     f"cycle {self.name!r} ({self.time[0]:g}-{self.time[-1]:g} s); expected >= 2")
        return DriveCycle(time=self.time[m] - self.time[m][0], n_e=self.n_e[m],
                          torque=None if self.torque is None else self.torque[m], motoring=self.motoring[m],
                          w_inj_trg=self.w_inj_trg[m], name=self.name,
                          provenance={**self.provenance, "excerpt_s": [t0, t1]})

    def preview(self, k: int, N: int) -> CyclePreview:
        """Return samples ``k, k+1, ..., k+N-1`` (the current one and the next ``N-1``).

        Held at the last sample past the end; times past the end continue with the last interval.
        """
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
        """Return a DataFrame with columns ``time_s, speed_rpm, torque_nm, motoring, fuel_mg`` (pandas, lazily).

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
        from ..io import write_text_atomic

        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        cols = ["time_s", "speed_rpm"] + (["torque_nm"] if self.torque is not None else []) + ["motoring",
                                                                                             "fuel_mg"]
        w.writerow(cols)
        for i in range(len(self)):
            row: list[Any] = [repr(float(self.time[i])), repr(float(self.n_e[i]))]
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
