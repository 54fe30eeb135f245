r"""Measurement validation in the closed loop: range, rate, NaN and stuck checks per channel, a declared policy.

Every measurement a controller layer of :class:`lmpc.sim.loop.LoopCore` receives passes a
:class:`MeasurementValidator` first (one per layer: ``"supervisor"`` reads ``nox_ppm``/``soot_pct``, the
``"airpath"`` reads the 8 engine states ``x``).  Per channel and sample the checks are

``nonfinite``
    NaN or inf;
``range``
    outside ``[lo, hi]`` (physical bounds, e.g. the intake O2 fraction cannot exceed the ambient 0.2315);
``rate``
    a change from the last *valid* value faster than ``max_rate`` allows over the elapsed time, counted at
    most ``rate_window_s`` (:math:`|x - x_{valid}| > r_{max} \min(t - t_{valid}, T_w)`): a spike, or the onset of
    a gain/offset fault.  A reading that stays smooth from sample to sample (within the rate limit) for
    ``settle_samples`` samples is accepted again (re-anchored): a real fast move, or a persistent offset that
    the range check does not catch (a single-channel check cannot tell those apart);
``stuck``
    the reading repeats bit for bit for ``stuck_s`` seconds while the operating point moved (engine speed by
    more than ``stuck_dn_rpm`` or fuel by more than ``stuck_dw_mg`` in that window) and the value is not at
    one of its saturation limits.  A healthy simulated channel changes in every transient; a real sensor
    with quantization would need a variance test instead.

Every rejected sample is an event (``{"t", "layer", "event": "measurement", "channel", "kind", "value",
"action"}``) in the run's ``events``.  What replaces it is the layer's :class:`ValidationPolicy`; the default
:class:`HoldThenMaps` holds the channel's last valid value for at most ``hold_s`` seconds and then declares the
layer ``maps``: the loop bypasses that layer's controller and applies the calibration maps (supervisor:
the map set-points with the fuel target; airpath: the map actuator positions) until every channel is valid
again, then resets the controller at the measured point.  An estimator-based policy can instead return
``"drop"`` for a channel (:class:`DropChannel`): the validated measurement then carries the channel as NaN and
lists it in ``measurement["dropped"]``, for an estimator that skips missing channels.

The default channel limits (:func:`default_channels`) are ASSUMED engineering bounds: ranges from physics
(pressures, O2 fractions, actuator travel), rates about twice the largest 20-ms change of the plant with the
map actuators over the whole WHTC (p_im 3.1e5 Pa/s, p_em 5.8e5 Pa/s, X_Oim 0.16 1/s, turbo 9.1e3 rad/s^2,
VGT 740 %/s) and of the emission head at 0.1 s (NOx 3.2e3 ppm/s, soot 330 %/s); a valid run trips none
of them (tested).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from ..errors import ConfigurationError

__all__ = ["ChannelSpec", "DropChannel", "HoldThenMaps", "MeasurementValidator", "ValidationPolicy",
           "default_channels", "default_validators"]

KINDS = ("nonfinite", "range", "rate", "stuck")


@dataclass(frozen=True)
class ChannelSpec:
    """Limits of one measured channel (see the module docstring).

    ``max_rate`` [unit/s] ``None`` disables the rate check, ``stuck_s`` ``None`` the stuck check.
    """

    name: str
    lo: float
    hi: float
    max_rate: float | None = None
    stuck_s: float | None = 0.5

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lo) and math.isfinite(self.hi) and self.lo < self.hi):
            raise ConfigurationError(f"channel {self.name!r}: need finite lo < hi, got [{self.lo}, {self.hi}]")
        if self.max_rate is not None and not self.max_rate > 0:
            raise ConfigurationError(f"channel {self.name!r}: max_rate must be > 0 or None, got {self.max_rate}")
        if self.stuck_s is not None and not self.stuck_s > 0:
            raise ConfigurationError(f"channel {self.name!r}: stuck_s must be > 0 or None, got {self.stuck_s}")


def default_channels(layer: str) -> tuple[ChannelSpec, ...]:
    """Return the ASSUMED limits of the loop's channels for ``layer`` ``"airpath"`` (the 8 states) or ``"supervisor"``."""
    if layer == "airpath":
        return (ChannelSpec("p_im", 3e4, 8e5, 6e5), ChannelSpec("p_em", 3e4, 1e6, 1.2e6),
                ChannelSpec("X_Oim", 0.0, 0.2325, 0.35), ChannelSpec("X_Oem", 0.0, 0.2325, 0.9, None),
                ChannelSpec("omega_t", 0.0, 2.5e4, 2e4), ChannelSpec("u_egr1", -1.0, 101.0, 500.0, None),
                ChannelSpec("u_egr2", -1.0, 101.0, 500.0, None), ChannelSpec("u_vgt", -1.0, 101.0, 1500.0, None))
    if layer == "supervisor":
        return (ChannelSpec("nox_ppm", 0.0, 4000.0, 6.5e3), ChannelSpec("soot_pct", 0.0, 100.0, 700.0))
    raise ConfigurationError(f"layer must be 'airpath' or 'supervisor', got {layer!r}")


class ValidationPolicy(Protocol):
    """What replaces a rejected sample.

    ``decide(channel, last_valid, invalid_for_s) -> (action, value)`` with action ``"hold"`` (use
    ``value``), ``"maps"`` (the layer falls back to the maps) or ``"drop"``.
    """

    def decide(self, channel: str, last_valid: float | None, invalid_for_s: float) -> tuple[str, float]:
        """Return ``(action, value)`` for a channel invalid for ``invalid_for_s`` seconds since its ``last_valid`` value."""
        ...


@dataclass(frozen=True)
class HoldThenMaps:
    """Hold the last valid value for at most ``hold_s`` seconds, then fall back to the maps (the default)."""

    hold_s: float = 0.5

    def __post_init__(self) -> None:
        if not self.hold_s >= 0:
            raise ConfigurationError(f"hold_s must be >= 0 seconds, got {self.hold_s}")

    def decide(self, channel: str, last_valid: float | None, invalid_for_s: float) -> tuple[str, float]:
        """Hold ``last_valid`` while the channel has been invalid for at most ``hold_s``, else fall back to the maps."""
        if last_valid is not None and invalid_for_s <= self.hold_s + 1e-9:
            return "hold", last_valid
        return "maps", math.nan


@dataclass(frozen=True)
class DropChannel:
    """Drop the channel (NaN, listed in ``measurement["dropped"]``) for an estimator that can do without it."""

    def decide(self, channel: str, last_valid: float | None, invalid_for_s: float) -> tuple[str, float]:
        """Drop the channel, whatever its history."""
        return "drop", math.nan


class _State:
    __slots__ = ("last_valid", "t_valid", "t_bad_since", "last_raw", "t_raw_since", "bad", "prev", "t_prev", "smooth")

    def __init__(self) -> None:
        self.last_valid: float | None = None
        self.t_valid = -math.inf
        self.t_bad_since: float | None = None
        self.last_raw = math.nan
        self.t_raw_since = -math.inf
        self.bad = False
        self.prev = math.nan            # the previous raw sample and its time (re-anchoring after a rate fault)
        self.t_prev = -math.inf
        self.smooth = 0


class MeasurementValidator:
    """Validate one layer's channels sample by sample (see the module docstring).

    Parameters
    ----------
    layer : str
        ``"airpath"`` (channels read from ``measurement["x"]`` in :data:`lmpc.engine.model.STATE_NAMES` order)
        or ``"supervisor"`` (channels read by name).
    channels : sequence of ChannelSpec, optional
        Default :func:`default_channels` of the layer.
    policy : ValidationPolicy, optional
        Default :class:`HoldThenMaps` ``(hold_s=0.5)``.
    stuck_dn_rpm, stuck_dw_mg : float
        Operating-point movement in the stuck window that makes a repeating reading suspicious.
    """

    def __init__(self, layer: str, channels=None, policy: ValidationPolicy | None = None, *,
                 stuck_dn_rpm: float = 30.0, stuck_dw_mg: float = 5.0, rate_window_s: float = 0.15,
                 settle_samples: int = 3) -> None:
        self.layer = layer
        self.channels = tuple(channels) if channels is not None else default_channels(layer)
        self.policy = policy if policy is not None else HoldThenMaps()
        if not callable(getattr(self.policy, "decide", None)):
            raise ConfigurationError(f"policy must have a decide(channel, last_valid, invalid_for_s) method, "
                                     f"got {type(policy).__name__}")
        self.stuck_dn_rpm, self.stuck_dw_mg = float(stuck_dn_rpm), float(stuck_dw_mg)
        if not rate_window_s > 0 or int(settle_samples) < 1:
            raise ConfigurationError(f"rate_window_s must be > 0 and settle_samples >= 1, got {rate_window_s}, "
                                     f"{settle_samples}")
        self.rate_window_s, self.settle_samples = float(rate_window_s), int(settle_samples)
        if layer == "airpath":
            from ..engine.model import STATE_NAMES

            names = [c.name for c in self.channels]
            if names != list(STATE_NAMES):
                raise ConfigurationError(f"airpath channels must be {list(STATE_NAMES)}, got {names}")
        self.reset()

    def reset(self) -> None:
        """Forget every channel's history and the operating-point window; back to mode ``"ok"``."""
        self._st = {c.name: _State() for c in self.channels}
        self._op: list[tuple[float, float, float]] = []     # (t, n_e, w) history for the stuck window
        self.mode = "ok"                                   # "ok" | "hold" | "maps" | "drop"
        self.n_rejected = 0

    # ------------------------------------------------------------------------------------------------
    def _moved(self, t0: float) -> bool:
        """Return whether the operating point moved by more than the stuck thresholds since ``t0``."""
        ne = [n for (t, n, _) in self._op if t >= t0 - 1e-9]
        ww = [w for (t, _, w) in self._op if t >= t0 - 1e-9]
        return bool(ne) and (max(ne) - min(ne) > self.stuck_dn_rpm or max(ww) - min(ww) > self.stuck_dw_mg)

    def check(self, values: np.ndarray | Mapping[str, Any], t: float, n_e: float = math.nan,
              w_inj: float = math.nan) -> tuple[np.ndarray, str, list[dict[str, Any]]]:
        """Check one sample; return ``(validated values, mode, events)``.

        ``values`` is the (8,) state vector (airpath) or a mapping holding the channel names (supervisor);
        the validated values come back as an array in channel order.  ``mode`` is ``"ok"`` when every
        channel is valid, else the strongest action of the policy over the rejected channels
        (``"maps"`` > ``"drop"`` > ``"hold"``).
        """
        present = None
        if isinstance(values, Mapping):
            # a channel the measurement does not carry (no emission head) is not checked
            present = [c.name in values for c in self.channels]
            raw = np.array([float(np.asarray(values[c.name], dtype=float)) if ok else math.nan
                            for c, ok in zip(self.channels, present)])
        else:
            raw = np.asarray(values, dtype=float).reshape(-1)
            if raw.shape != (len(self.channels),):
                raise ConfigurationError(f"{self.layer} measurement must have {len(self.channels)} channels, "
                                         f"got shape {raw.shape}")
        self._op.append((t, n_e, w_inj))
        horizon = max((c.stuck_s or 0.0) for c in self.channels)
        while self._op and self._op[0][0] < t - horizon - 1e-9:
            self._op.pop(0)
        out = raw.copy()
        events: list[dict[str, Any]] = []
        rank = {"ok": 0, "hold": 1, "drop": 2, "maps": 3}
        mode = "ok"
        for j, c in enumerate(self.channels):
            if present is not None and not present[j]:
                continue
            s = self._st[c.name]
            v = raw[j]
            kind = None
            if not math.isfinite(v):
                kind = "nonfinite"
            elif not (c.lo <= v <= c.hi):
                kind = "range"
            elif (c.max_rate is not None and s.last_valid is not None
                  and abs(v - s.last_valid) > c.max_rate * min(max(t - s.t_valid, 0.0), self.rate_window_s)
                  + 1e-12 * abs(s.last_valid)):
                kind = "rate"
            # re-anchoring: a reading that moved away from the last valid value but has been smooth sample to
            # sample (within the rate limit) for settle_samples samples is the new truth (a spike is not)
            smooth = (kind in (None, "rate") and c.max_rate is not None and math.isfinite(s.prev)
                      and abs(v - s.prev) <= c.max_rate * max(t - s.t_prev, 0.0) + 1e-12 * abs(s.prev))
            s.smooth = s.smooth + 1 if smooth else 0
            s.prev, s.t_prev = v, t
            if kind == "rate" and s.smooth >= self.settle_samples:
                kind = None
            # the stuck clock: since when has the raw reading been exactly this value
            if v == s.last_raw:
                pass
            else:
                s.last_raw, s.t_raw_since = v, t
            if (kind is None and c.stuck_s is not None and t - s.t_raw_since >= c.stuck_s - 1e-9
                    and self._moved(s.t_raw_since) and abs(v - c.lo) > 1e-9 and abs(v - c.hi) > 1e-9):
                kind = "stuck"
            if kind is None:
                s.last_valid, s.t_valid, s.t_bad_since, s.bad = float(v), t, None, False
                continue
            if s.t_bad_since is None:
                s.t_bad_since = t
            s.bad = True
            action, value = self.policy.decide(c.name, s.last_valid, t - s.t_bad_since)
            if action not in rank or action == "ok":
                raise ConfigurationError(f"validation policy returned {action!r}; expected 'hold', 'maps' or 'drop'")
            out[j] = value if action == "hold" else math.nan
            if rank[action] > rank[mode]:
                mode = action
            self.n_rejected += 1
            events.append({"t": float(t), "layer": self.layer, "event": "measurement", "channel": c.name,
                           "kind": kind, "value": float(v), "action": action})
        self.mode = mode
        return out, mode, events


def default_validators(policy: ValidationPolicy | None = None) -> dict[str, MeasurementValidator]:
    """One default validator per layer (``{"supervisor": ..., "airpath": ...}``)."""
    return {layer: MeasurementValidator(layer, policy=policy) for layer in ("supervisor", "airpath")}


def setup_validation(validation: Any) -> dict[str, MeasurementValidator]:
    """Return the loop's ``validation=`` argument: ``"default"``, ``None`` (off), a policy, or ``{layer: validator}``."""
    if validation is None:
        return {}
    if isinstance(validation, str):
        if validation != "default":
            raise ConfigurationError(f"validation must be 'default', None, a policy or {{layer: validator}}, "
                                     f"got {validation!r}")
        return default_validators()
    if isinstance(validation, Mapping):
        bad = sorted(set(validation) - {"supervisor", "airpath"})
        if bad:
            raise ConfigurationError(f"validation layers must be 'supervisor' and/or 'airpath', got {bad}")
        for v in validation.values():
            v.reset()
        return dict(validation)
    if callable(getattr(validation, "decide", None)):
        return default_validators(validation)
    raise ConfigurationError(f"validation must be 'default', None, a policy or {{layer: validator}}, "
                             f"got {type(validation).__name__}")
