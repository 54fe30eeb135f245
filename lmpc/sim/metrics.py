r"""Closed-loop metrics as the paper reports them (§IV), and compute statistics per control layer.

For a run on the time grid :math:`t_0 < \dots < t_{n-1}` (duration :math:`T = t_{n-1} - t_0`):

* cumulative NOx (paper eq. "cumNOx"), :math:`\int w_{ext}\,\mathrm{ppm}_{NOx}\,dt`, reported as a mass
  [g]: the molar concentration is converted with the exhaust molar flow
  :math:`\dot n = 10^3 W_{eo}/M_{exh}` [mol/s] (:math:`M_{exh} = 28.7` g/mol, plant spec §7.2) and
  :math:`M_{NO_2} = 46.0055` g/mol,

  .. math::  m_{NOx} = \int 10^{-6}\,\mathrm{ppm}_{NOx}(t)\,\frac{10^3 W_{eo}(t)}{28.7}\,46.0055\,dt ;

  when the run records the NOx mass flow ``nox_gps`` directly, that is integrated instead (the same
  quantity);
* peak NOx [ppm], :math:`\max_i \mathrm{ppm}_{NOx}(t_i)`;
* average soot [%], the time average :math:`\frac1T\int \mathrm{Soot}\,dt`, and peak soot [%];
* :math:`R_{Soot > Soot^{lim}}` [%]: the share of time with soot above the limit (sample-and-hold
  weights :math:`t_{i+1} - t_i`);
* total fuel [g], :math:`\int W_f\,dt` with :math:`W_f = 10^{-6}\,w_{inj}\,N_e\,n_{cyl}/120` [kg/s] when only
  the injected quantity [mg/stroke] is recorded.

Integrals use the trapezoidal rule.  Each metric is also given as a % change against a baseline run
(:func:`relative_change`).  :func:`layer_stats` summarises per-step compute times (p50/p99/max in ms),
solver statuses, iterations and fallbacks of a control layer.
:func:`tracking_metrics` gives the airpath's set-point tracking (RMSE, settling times, actuator travel).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from ..errors import ConfigurationError, DimensionError

__all__ = ["Metrics", "LayerStats", "compute_metrics", "metrics_from_frame", "relative_change", "layer_stats",
           "nox_gps_from_ppm", "settling_time", "tracking_metrics", "M_NO2", "M_EXHAUST", "N_CYL",
           "METRIC_NAMES"]

M_NO2 = 46.0055
M_EXHAUST = 28.7
N_CYL = 6

METRIC_NAMES = ("cum_nox_g", "peak_nox_ppm", "avg_soot_pct", "peak_soot_pct", "soot_above_limit_pct", "fuel_g")


def nox_gps_from_ppm(nox_ppm: Any, W_eo_kgps: Any) -> np.ndarray:
    r"""NOx mass flow [g/s] from the molar ppm and the exhaust mass flow [kg/s] (inverse of plant spec §7.2)."""
    return 1e-6 * np.asarray(nox_ppm, dtype=float) * (1e3 * np.asarray(W_eo_kgps, dtype=float) / M_EXHAUST) * M_NO2


@dataclass
class Metrics:
    """The paper's closed-loop metrics of one run (definitions in the module docstring)."""

    cum_nox_g: float
    peak_nox_ppm: float
    avg_soot_pct: float
    peak_soot_pct: float
    soot_above_limit_pct: float
    fuel_g: float
    duration_s: float
    soot_limit_pct: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """Return the metrics as a plain dict."""
        return asdict(self)


def _arr(v: Any, n: int | None, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=float).reshape(-1)
    if n is not None and a.shape != (n,):
        raise DimensionError(f"metrics: {name} must have shape ({n},) like time, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ConfigurationError(f"metrics: {name} contains non-finite values")
    return a


def _trapz(y: np.ndarray, t: np.ndarray) -> float:
    return float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(t)))


def hold_weights(t: np.ndarray) -> np.ndarray:
    """Sample-and-hold time weights of the samples at ``t`` (the last one repeats the previous step)."""
    w = np.empty_like(t)
    w[:-1] = np.diff(t)
    w[-1] = w[-2] if t.size > 1 else 1.0
    return w


def compute_metrics(time_s: Any, nox_ppm: Any, soot_pct: Any, *, W_eo_kgps: Any = None, nox_gps: Any = None,
                    fuel_gps: Any = None, w_inj_mg: Any = None, n_e_rpm: Any = None,
                    soot_limit_pct: float | None = None, n_cyl: int = N_CYL) -> Metrics:
    r"""Return the paper's metrics of one run from its traces (module docstring).

    Parameters
    ----------
    time_s, nox_ppm, soot_pct : array_like, shape (n,)
    W_eo_kgps : array_like, optional
        Exhaust mass flow [kg/s] (to convert ppm to g); or give ``nox_gps`` [g/s].
    fuel_gps : array_like, optional
        Fuel mass flow [g/s]; or give ``w_inj_mg`` [mg/stroke] and ``n_e_rpm``.
    soot_limit_pct : float, optional
        :math:`Soot^{lim}`; without it ``soot_above_limit_pct`` is NaN.
    """
    t = _arr(time_s, None, "time_s")
    n = t.size
    if n < 2 or np.any(np.diff(t) <= 0):
        raise ConfigurationError("metrics: time_s must hold >= 2 strictly increasing samples")
    nox = _arr(nox_ppm, n, "nox_ppm")
    soot = _arr(soot_pct, n, "soot_pct")
    if nox_gps is not None:
        mflow = _arr(nox_gps, n, "nox_gps")
    elif W_eo_kgps is not None:
        mflow = nox_gps_from_ppm(nox, _arr(W_eo_kgps, n, "W_eo_kgps"))
    else:
        raise ConfigurationError("metrics: cumulative NOx needs the exhaust flow W_eo_kgps [kg/s] or nox_gps [g/s]")
    if fuel_gps is not None:
        fuel = _arr(fuel_gps, n, "fuel_gps")
    elif w_inj_mg is not None and n_e_rpm is not None:
        fuel = 1e-3 * _arr(w_inj_mg, n, "w_inj_mg") * _arr(n_e_rpm, n, "n_e_rpm") * n_cyl / 120.0
    else:
        raise ConfigurationError("metrics: total fuel needs fuel_gps [g/s] or w_inj_mg and n_e_rpm")
    T = float(t[-1] - t[0])
    w = hold_weights(t)
    if soot_limit_pct is None:
        R = float("nan")
    else:
        R = 100.0 * float(np.sum(w * (soot > soot_limit_pct)) / np.sum(w))
    return Metrics(cum_nox_g=_trapz(mflow, t), peak_nox_ppm=float(nox.max()), avg_soot_pct=_trapz(soot, t) / T,
                   peak_soot_pct=float(soot.max()), soot_above_limit_pct=R, fuel_g=_trapz(fuel, t), duration_s=T,
                   soot_limit_pct=None if soot_limit_pct is None else float(soot_limit_pct))


#: column names tried, in order, for each signal of a run table
COLUMNS: dict[str, tuple[str, ...]] = {
    "time_s": ("time_s", "t", "time"),
    "nox_ppm": ("nox_ppm", "plant.nox_ppm", "NOx_ppm"),
    "soot_pct": ("soot_pct", "plant.soot_pct", "soot"),
    "W_eo_kgps": ("W_eo", "W_eo_kgps", "plant.W_eo"),
    "nox_gps": ("nox_gps", "plant.nox_gps"),
    "fuel_gps": ("fuel_gps",),
    "W_f": ("W_f", "plant.W_f"),
    "w_inj_mg": ("w_inj_mg", "u_delta", "w_inj_ref_mg", "w_inj_adj_mg", "plant.u_delta"),
    "n_e_rpm": ("n_e", "N_e", "n_e_rpm", "speed_rpm", "plant.n_e"),
}


def _col(df: Any, key: str, required: bool = True):
    cols = list(df.columns) if hasattr(df, "columns") else list(df)
    for c in COLUMNS[key]:
        if c in cols:
            return np.asarray(df[c], dtype=float)
    if required:
        raise ConfigurationError(f"metrics: the run table has no column for {key!r} (tried {list(COLUMNS[key])}); "
                                 f"columns: {cols[:30]}")
    return None


def metrics_from_frame(df: Any, soot_limit_pct: float | None = None) -> Metrics:
    """:func:`compute_metrics` from a run table (a DataFrame or a mapping of columns; names in :data:`COLUMNS`)."""
    fuel = _col(df, "fuel_gps", False)
    if fuel is None:
        wf = _col(df, "W_f", False)
        fuel = None if wf is None else 1e3 * wf
    return compute_metrics(_col(df, "time_s"), _col(df, "nox_ppm"), _col(df, "soot_pct"),
                           W_eo_kgps=_col(df, "W_eo_kgps", False), nox_gps=_col(df, "nox_gps", False),
                           fuel_gps=fuel, w_inj_mg=None if fuel is not None else _col(df, "w_inj_mg"),
                           n_e_rpm=None if fuel is not None else _col(df, "n_e_rpm"), soot_limit_pct=soot_limit_pct)


def relative_change(m: Metrics, baseline: Metrics) -> dict[str, float]:
    r"""% change of every metric against the baseline, :math:`100 (m - m_{base}) / m_{base}`.

    ``soot_above_limit_pct`` is already a share; it is reported as the absolute value (as in the paper's
    tables, whose R column holds shares, not changes).  A zero baseline gives NaN.
    """
    out: dict[str, float] = {}
    for k in METRIC_NAMES:
        a, b = getattr(m, k), getattr(baseline, k)
        if k == "soot_above_limit_pct":
            out[k] = a
        else:
            out[k] = float("nan") if b == 0 or not np.isfinite(b) else 100.0 * (a - b) / abs(b)
    return out


@dataclass
class LayerStats:
    """Compute statistics of one control layer over a run (times in ms)."""

    steps: int
    step_ms_p50: float
    step_ms_p99: float
    step_ms_max: float
    step_ms_mean: float
    statuses: dict[str, int] = field(default_factory=dict)
    fallbacks: dict[str, int] = field(default_factory=dict)
    iterations_mean: float = float("nan")
    phases_ms_p50: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """Return the statistics as a plain dict."""
        return asdict(self)


def layer_stats(step_s: Sequence[float] | np.ndarray, statuses: Iterable[Any] = (),
                fallbacks: Iterable[Any] = (), iterations: Sequence[float] | None = None,
                phases_s: Mapping[str, Sequence[float] | np.ndarray] | None = None) -> LayerStats:
    """Statistics of per-step times [s], statuses, fallbacks (``None``/empty = no fallback) and iterations."""
    t = np.asarray(step_s, dtype=float).reshape(-1) * 1e3
    t = t[np.isfinite(t)]
    if t.size == 0:
        p50 = p99 = mx = mean = float("nan")
    else:
        p50, p99, mx, mean = (float(np.percentile(t, 50)), float(np.percentile(t, 99)), float(t.max()),
                              float(t.mean()))
    st = Counter(str(s) for s in statuses)
    fb = Counter(str(f) for f in fallbacks if f not in (None, "", "none") and not (isinstance(f, float) and np.isnan(f)))
    it = float(np.mean(iterations)) if iterations is not None and len(iterations) else float("nan")
    ph = {k: float(np.percentile(np.asarray(v, float) * 1e3, 50)) for k, v in (phases_s or {}).items() if len(v)}
    return LayerStats(steps=int(t.size), step_ms_p50=p50, step_ms_p99=p99, step_ms_max=mx, step_ms_mean=mean,
                      statuses=dict(st), fallbacks=dict(fb), iterations_mean=it, phases_ms_p50=ph)


def settling_time(t: np.ndarray, y: np.ndarray, r: np.ndarray, band: float, min_len: float = 2.0) -> float:
    """Return the longest settling time [s] over the constant-reference segments after a reference change.

    A segment counts when it lasts at least ``min_len`` seconds; its settling time is the time from the change
    to the last sample with :math:`|y - r| >` ``band`` (plus one sample), 0 when it never leaves the band.
    """
    t, y, r = (np.asarray(a, dtype=float) for a in (t, y, r))
    dr = np.abs(np.diff(r)) > 1e-9
    starts = np.concatenate([[0], np.flatnonzero(dr) + 1])
    ends = np.concatenate([starts[1:], [len(t)]])
    worst = 0.0
    for a, b in zip(starts, ends):
        if a == 0 or t[b - 1] - t[a] < min_len:
            continue
        e = np.abs(y[a:b] - r[a:b]) > band
        if not e.any():
            continue
        last = int(np.flatnonzero(e)[-1])
        worst = max(worst, float(t[a + last] - t[a]) + float(t[1] - t[0]))
    return worst


def tracking_metrics(res: Any) -> dict[str, float]:
    r"""Return the airpath tracking metrics of a closed-loop result (RMSE, settling times, actuator travel).

    ``rmse_pim_kpa``, ``rmse_chi_egr``, ``max_abs_err_pim_kpa``, ``max_abs_err_chi``, ``settle_pim_s`` and
    ``settle_chi_s`` (:func:`settling_time` into a band of 2 kPa / 0.005), ``travel_egr_pct`` and
    ``travel_vgt_pct`` (:math:`\sum |\Delta u|` of the commands).
    """
    t = res.t
    ep = res["p_im_kpa"] - res["p_im_ref_kpa"]
    ec = res["chi_egr"] - res["chi_ref"]
    return {"rmse_pim_kpa": float(np.sqrt(np.mean(ep ** 2))), "rmse_chi_egr": float(np.sqrt(np.mean(ec ** 2))),
            "max_abs_err_pim_kpa": float(np.max(np.abs(ep))), "max_abs_err_chi": float(np.max(np.abs(ec))),
            "settle_pim_s": settling_time(t, res["p_im_kpa"], res["p_im_ref_kpa"], 2.0),
            "settle_chi_s": settling_time(t, res["chi_egr"], res["chi_ref"], 0.005),
            "travel_egr_pct": float(np.sum(np.abs(np.diff(res["u_egr_cmd"])))),
            "travel_vgt_pct": float(np.sum(np.abs(np.diff(res["u_vgt_cmd"]))))}
