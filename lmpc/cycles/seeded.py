"""Seeded random speed/load traces for held-out closed-loop tests (``load_cycle("seeded-SEED")``)."""

from __future__ import annotations

import math

import numpy as np

from ..errors import ConfigurationError
from .drive_cycle import PLANT_N_MAX, PLANT_N_MIN, DriveCycle
from .envelope import Envelope, envelope_eval, fuel_targets, resolve_envelope

__all__ = ["seeded_trace"]


def seeded_trace(seed: int, duration_s: float = 600.0, *, envelope: Envelope | None = None,
                 dt_s: float = 1.0, speed_rpm: tuple[float, float] = (650.0, 1850.0),
                 hold_s: tuple[float, float] = (2.0, 12.0), ramp_s: tuple[float, float] = (1.0, 6.0),
                 motoring_share: float = 0.12) -> DriveCycle:
    """Return a seeded random speed/load trace for held-out closed-loop tests (no tuning has seen it).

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
    env = resolve_envelope(envelope)
    m_max = envelope_eval(env.max_torque, n)
    m_mot = envelope_eval(env.motoring_torque, n)
    torque = np.where(motoring, m_mot, q / 100.0 * m_max)
    fuel = fuel_targets(env, n, torque, motoring)
    prov = {"source": f"lmpc.cycles.seeded_trace(seed={int(seed)}, duration_s={duration_s})",
            "note": "a random speed/load trace made by lmpc for held-out tests; not a regulatory cycle"}
    return DriveCycle(t, n, torque, motoring, fuel, name=f"seeded-{int(seed)}", provenance=prov)
