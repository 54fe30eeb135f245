r"""The production sensor set of a series diesel engine (all values **ASSUMED**, seeded).

What an engine control unit reads on a test bed or in a vehicle -- no oxygen-fraction or soot sensor:

======================  =====================  ========  =========  ==========  =========  ===========
channel                 plant signal           unit      noise σ    offset σ    lag τ      delay
======================  =====================  ========  =========  ==========  =========  ===========
``p_im_kpa`` (MAP)      ``p_im`` / 1e3         kPa       0.5        0.8         5 ms       0
``p_em_kpa`` (EBP)      ``p_em`` / 1e3         kPa       1.0        1.5         10 ms      0
``maf_kgph`` (HFM)      ``W_c`` · 3600         kg/h      1 % + 2    1.5 %       15 ms      0
``egr_pos_pct``         ``u_egr_act``          %         0.3        0.4         2 ms       0
``vgt_pos_pct``         ``u_vgt_act``          %         0.3        0.4         2 ms       0
``n_t_krpm`` (optional) ``n_t`` / 1e3          krpm      0.2        0           0          0
``nox_ppm`` (NOx)       head ``nox_ppm``       ppm       5 + 2 %    8           0.7 s      0.2 s
======================  =====================  ========  =========  ==========  =========  ===========

The values follow the ranges stated in public data sheets of the sensor types (manifold-pressure
sensors: about ±1.5 % of a 400 kPa span; hot-film air-mass meters: ±2-3 % of the reading, T63 of
10-20 ms; smart NOx sensors: ±10 ppm / ±10 %, T33-66 of about 0.7 s behind a gas-transport delay) but
they are *assumptions* for the simulated engine, not a calibrated sensor model.  The offsets are drawn
once per sensor set from its seed (a gain error for the MAF, an additive offset elsewhere); the noise is
white, drawn per sample from the same generator, so the same seed gives the same readings.  No soot
sensor: soot is a virtual sensor, the emission head on the estimated state.

The sensors are sampled at the estimator's rate (20 ms in the loop).  The lag is the exact first-order
filter of a signal linear between samples (first-order hold, as
:class:`lmpc.engine.emissions.SensorDynamics`); the delay is a whole number of samples.

Faults (:class:`SensorFault`) can be injected per channel over a time window: ``"stuck"`` (the reading
freezes at its value when the fault starts), ``"dropout"`` (the reading falls to ``value``, default 0 --
an open wire; ``value=nan`` gives a missing sample), ``"spike"`` (``magnitude`` noise sigmas added with
probability ``rate`` per sample, alternating sign) and ``"offset"`` (``magnitude`` added in the channel's
unit).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ..errors import ConfigurationError

__all__ = ["ProductionSensor", "ProductionSensors", "SensorFault", "PRODUCTION_SENSORS", "FAULT_KINDS",
           "production_sensors"]

FAULT_KINDS = ("stuck", "dropout", "spike", "offset")


@dataclass(frozen=True)
class ProductionSensor:
    """One sensor channel (ASSUMED values; see the module table).

    ``signal`` is the plant (or emission-head) signal, read as ``gain * value``; noise σ is
    ``noise_abs + noise_rel * |reading|``; the offset is drawn as ``offset_abs * N(0,1)`` (additive) plus a
    gain error ``offset_rel * N(0,1)``; ``tau_s`` first-order lag, ``delay_s`` transport delay.
    """

    name: str
    signal: str
    unit: str
    gain: float
    noise_abs: float
    noise_rel: float = 0.0
    offset_abs: float = 0.0
    offset_rel: float = 0.0
    tau_s: float = 0.0
    delay_s: float = 0.0

    def __post_init__(self) -> None:
        for k in ("gain", "noise_abs", "noise_rel", "offset_abs", "offset_rel", "tau_s", "delay_s"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v)) or (k != "gain" and v < 0):
                raise ConfigurationError(f"ProductionSensor {self.name!r}: {k} must be a finite number"
                                         f"{'' if k == 'gain' else ' >= 0'}, got {v!r}")


#: the channels of the production set (ASSUMED, see the module docstring)
PRODUCTION_SENSORS: tuple[ProductionSensor, ...] = (
    ProductionSensor("p_im_kpa", "p_im", "kPa", 1e-3, 0.5, offset_abs=0.8, tau_s=0.005),
    ProductionSensor("p_em_kpa", "p_em", "kPa", 1e-3, 1.0, offset_abs=1.5, tau_s=0.010),
    ProductionSensor("maf_kgph", "W_c", "kg/h", 3600.0, 2.0, noise_rel=0.01, offset_rel=0.015, tau_s=0.015),
    ProductionSensor("egr_pos_pct", "u_egr_act", "%", 1.0, 0.3, offset_abs=0.4, tau_s=0.002),
    ProductionSensor("vgt_pos_pct", "u_vgt_act", "%", 1.0, 0.3, offset_abs=0.4, tau_s=0.002),
    ProductionSensor("n_t_krpm", "n_t", "krpm", 1e-3, 0.2),
    ProductionSensor("nox_ppm", "nox_ppm", "ppm", 1.0, 5.0, noise_rel=0.02, offset_abs=8.0, tau_s=0.7, delay_s=0.2),
)


@dataclass(frozen=True)
class SensorFault:
    """A fault on one channel over ``[t_start, t_end)`` [s] (kinds: :data:`FAULT_KINDS`)."""

    channel: str
    kind: str
    t_start: float
    t_end: float = math.inf
    magnitude: float = 20.0
    rate: float = 1.0
    value: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ConfigurationError(f"SensorFault.kind must be one of {FAULT_KINDS}, got {self.kind!r}")
        if not (math.isfinite(self.t_start) and self.t_end > self.t_start):
            raise ConfigurationError(f"SensorFault: need a finite t_start < t_end, got [{self.t_start}, {self.t_end})")
        if not (0.0 < self.rate <= 1.0):
            raise ConfigurationError(f"SensorFault.rate must be in (0, 1], got {self.rate!r}")

    def active(self, t: float) -> bool:
        """Return whether the fault acts at time ``t`` [s] (on ``[t_start, t_end)``)."""
        return self.t_start - 1e-9 <= t < self.t_end - 1e-9


class ProductionSensors:
    """The production sensor set, sampled at a fixed rate (module docstring).

    Parameters
    ----------
    channels : sequence of ProductionSensor or names, optional
        Default: all of :data:`PRODUCTION_SENSORS` except the turbo speed unless ``turbo_speed``.
    turbo_speed : bool
        Include the (optional) turbo-speed sensor ``n_t_krpm`` (default False).
    nox : bool
        Include the engine-out NOx sensor (default True).
    seed : int
        Seed of the offsets and the noise (default 0).
    noise, offsets : bool
        Switch the noise / the offsets off (for tests; default on).
    faults : sequence of SensorFault
        Injected faults.
    dt : float
        Sample time [s] (default 0.02).
    """

    def __init__(self, channels: Sequence[ProductionSensor | str] | None = None, *, turbo_speed: bool = False,
                 nox: bool = True, seed: int = 0, noise: bool = True, offsets: bool = True,
                 faults: Sequence[SensorFault] = (), dt: float = 0.02) -> None:
        by_name = {s.name: s for s in PRODUCTION_SENSORS}
        if channels is None:
            chans = [s for s in PRODUCTION_SENSORS
                     if (s.name != "n_t_krpm" or turbo_speed) and (s.name != "nox_ppm" or nox)]
        else:
            chans = []
            for c in channels:
                if isinstance(c, str):
                    if c not in by_name:
                        raise ConfigurationError(f"ProductionSensors: unknown channel {c!r}; expected one of {sorted(by_name)}")
                    c = by_name[c]
                if not isinstance(c, ProductionSensor):
                    raise ConfigurationError(f"ProductionSensors: a channel must be a ProductionSensor or a name, got {c!r}")
                chans.append(c)
        if not chans:
            raise ConfigurationError("ProductionSensors: at least one channel is needed")
        if not (math.isfinite(dt) and dt > 0):
            raise ConfigurationError(f"ProductionSensors: dt must be > 0, got {dt!r}")
        self.channels: tuple[ProductionSensor, ...] = tuple(chans)
        self.names = tuple(c.name for c in self.channels)
        for f in faults:
            if f.channel not in self.names:
                raise ConfigurationError(f"SensorFault on {f.channel!r}: not a channel of this set {self.names}")
        self.faults = tuple(faults)
        self.seed, self.dt = int(seed), float(dt)
        self.noise, self.offsets = bool(noise), bool(offsets)
        rng = np.random.default_rng(self.seed)
        n = len(self.channels)
        z_abs, z_rel = rng.standard_normal(n), rng.standard_normal(n)
        self.offset = np.array([c.offset_abs * z for c, z in zip(self.channels, z_abs)]) if offsets else np.zeros(n)
        self.gain_error = np.array([c.offset_rel * z for c, z in zip(self.channels, z_rel)]) if offsets else np.zeros(n)
        self._rng = np.random.default_rng([self.seed, 1])
        self._gain = np.array([c.gain for c in self.channels])
        self._na = np.array([c.noise_abs for c in self.channels])
        self._nr = np.array([c.noise_rel for c in self.channels])
        self._a = np.array([math.exp(-self.dt / c.tau_s) if c.tau_s > 0 else 0.0 for c in self.channels])
        self._c2 = np.array([1.0 - c.tau_s / self.dt * (1.0 - a) if c.tau_s > 0 else 1.0
                             for c, a in zip(self.channels, self._a)])
        self._delay = [int(round(c.delay_s / self.dt)) for c in self.channels]
        self._y = np.zeros(n)
        self._v = np.zeros(n)
        self._hist: list[list[float]] = [[] for _ in range(n)]
        self._stuck: dict[int, float] = {}
        self._spike_sign = 1.0
        self._t = 0.0

    # ------------------------------------------------------------------
    def config(self) -> dict[str, Any]:
        """Return the sensor set's settings (channels, seed, noise, offsets, gain errors, faults) as JSON-ready data."""
        return {"sensors": "production (ASSUMED values)", "channels": list(self.names), "seed": self.seed,
                "dt": self.dt, "noise": self.noise, "offsets": self.offsets,
                "offset": dict(zip(self.names, self.offset.tolist())),
                "gain_error": dict(zip(self.names, self.gain_error.tolist())),
                "faults": [f.__dict__ for f in self.faults]}

    def sigma(self, reading: np.ndarray | None = None) -> np.ndarray:
        """Noise σ per channel at ``reading`` (default: the last true values)."""
        r = self._y if reading is None else np.asarray(reading, float)
        return self._na + self._nr * np.abs(r)

    def offset_sigma(self, reading: np.ndarray | None = None) -> np.ndarray:
        """Return the standard deviation of the (drawn-once) offset per channel at ``reading``."""
        r = self._y if reading is None else np.asarray(reading, float)
        return np.array([c.offset_abs for c in self.channels]) + np.array([c.offset_rel for c in self.channels]) * np.abs(r)

    def true_values(self, truth: Mapping[str, Any]) -> np.ndarray:
        """Return the true values of the channels from the plant signals ``truth``, scaled by each channel's gain."""
        try:
            return np.array([float(truth[c.signal]) for c in self.channels]) * self._gain
        except KeyError as e:
            raise ConfigurationError(f"ProductionSensors: the plant signals lack {e} (channels {self.names})") from None

    def reset(self, truth: Mapping[str, Any], t0: float = 0.0) -> dict[str, float]:
        """Start at steady state on the true signals ``truth``; returns the first readings."""
        u = self.true_values(truth)
        self._y, self._v = u.copy(), u.copy()
        self._hist = [[float(v)] * (d + 1) for v, d in zip(u, self._delay)]
        self._stuck = {}
        self._rng = np.random.default_rng([self.seed, 1])
        self._spike_sign = 1.0
        self._t = float(t0)
        return self._read()

    def step(self, truth: Mapping[str, Any]) -> dict[str, float]:
        """Advance one sample ``dt``; ``truth`` holds the plant signals at the new time."""
        u = self.true_values(truth)
        v = np.empty_like(u)
        for j in range(len(self._delay)):
            h = self._hist[j]
            h.append(float(u[j]))
            del h[0]
            v[j] = h[0]
        self._y = self._a * self._y + (1.0 - self._a) * self._v + (v - self._v) * self._c2
        self._v = v
        self._t += self.dt
        return self._read()

    def _read(self) -> dict[str, float]:
        y = self._y * (1.0 + self.gain_error) + self.offset
        sig = self.sigma(self._y)
        if self.noise:
            y = y + sig * self._rng.standard_normal(y.size)
        t = self._t
        for f in self.faults:
            j = self.names.index(f.channel)
            if not f.active(t):
                if f.kind == "stuck":
                    self._stuck.pop(j, None)
                continue
            if f.kind == "stuck":
                y[j] = self._stuck.setdefault(j, float(y[j]))
            elif f.kind == "dropout":
                y[j] = f.value
            elif f.kind == "spike":
                if f.rate >= 1.0 or self._rng.random() < f.rate:
                    y[j] += self._spike_sign * f.magnitude * sig[j]
                    self._spike_sign = -self._spike_sign
            elif f.kind == "offset":
                y[j] += f.magnitude
        return dict(zip(self.names, y.tolist()))

    def with_faults(self, faults: Sequence[SensorFault]) -> ProductionSensors:
        """Return a fresh sensor set of the same channels and seed with ``faults``."""
        return ProductionSensors(self.channels, seed=self.seed, noise=self.noise, offsets=self.offsets,
                                 faults=faults, dt=self.dt)


def production_sensors(*, turbo_speed: bool = False, nox: bool = True, seed: int = 0, dt: float = 0.02,
                       faults: Sequence[SensorFault] = (), **overrides: Any) -> ProductionSensors:
    """Return the production sensor set, with ``overrides`` replacing fields of channels.

    For example ``production_sensors(maf_kgph={"offset_rel": 0.0})``.
    """
    chans = []
    for c in PRODUCTION_SENSORS:
        if (c.name == "n_t_krpm" and not turbo_speed) or (c.name == "nox_ppm" and not nox):
            continue
        if c.name in overrides:
            c = replace(c, **dict(overrides.pop(c.name)))
        chans.append(c)
    if overrides:
        raise ConfigurationError(f"production_sensors: unknown channels {sorted(overrides)}")
    return ProductionSensors(chans, seed=seed, dt=dt, faults=faults)

