r"""What the generators of the generated dyno data share.

The ASSUMED labels, the random streams, the measurement noise model, the calibration access and the FNN
columns of logged plant outputs.

Measurement noise (:class:`NoiseModel`, **ASSUMED** typical test-bed levels): Gaussian, standard
deviation ``abs + rel * |value|`` per channel; steady-state points are window averages, their noise is
``steady_scale`` (0.5) times the transient level (point-to-point repeatability dominates).  Defaults:

=================  =========  ======  ==========================================
channel            abs        rel     instrument (assumed)
=================  =========  ======  ==========================================
``p_rail_bar``     5 bar      0.3 %   rail pressure sensor
``soi_deg``        0.05 deg   --      ECU timing (logged command)
``u_delta_mg``     0.3 mg     0.5 %   ECU fuel quantity / fuel balance
``torque_nm``      3 N m      0.5 %   dyno torque flange
``speed_rpm``      1 rpm      --      dyno encoder
``p_im_kpa``       0.3 kPa    0.3 %   MAP sensor
``p_em_kpa``       0.5 kPa    0.5 %   exhaust pressure sensor
``maf_kgh``        2 kg/h     1 %     hot-film air-mass meter
``egr_pos_pct``    0.2 %      --      valve position sensor
``vgt_pos_pct``    0.2 %      --      vane position sensor
``chi_egr``        0.002      --      CO2-based EGR-rate estimate
``nox_ppm``        2 ppm      1.5 %   CLD analyser / NOx sensor
``soot_pct``       0.03 %     2 %     opacimeter
=================  =========  ======  ==========================================

All randomness comes from ``numpy.random.default_rng([seed, stream])`` with a fixed stream per purpose:
the same seed gives identical frames.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..schema import FNN_INPUTS

__all__ = ["ASSUMPTIONS", "STREAMS", "CLIP", "NoiseModel", "default_calibration", "scalar", "fnn_columns",
           "frame_hash"]

ASSUMPTIONS: tuple[str, ...] = (
    "dynamometer data are GENERATED from the open Wahlstrom-Eriksson plant, not measured (ASSUMED stand-in for "
    "the paper's proprietary OEM data)",
    "emissions are EM-1 (ASSUMED semi-empirical correlations, plant spec 7.2)",
    "fuel-path maps (rail pressure, SOI) and their mapping offsets are ASSUMED (plant spec 6)",
    "measurement noise levels are ASSUMED typical test-bed values (lmpc.data.generate.NoiseModel)",
    "sensor lags: NOx 0.2 s + 0.7 s, opacimeter 0.2 s + 0.15 s (ASSUMED typical, lmpc.engine.emissions)",
    "the nominal transient controller (map feedforward + PI, no smoke limiter) is lmpc's own, not the OEM's",
    "analyser channels are time-aligned (dead-time shift + lag compensation, lmpc.data.align) before training",
    "calibration maps and envelope are lmpc's (lmpc.engine.calibration / envelope, ASSUMED)",
)

#: random streams: ``default_rng([seed, STREAMS[name]])``
STREAMS = {"steady_design": 1, "steady_noise": 2, "schedule": 3, "transient_noise": 4, "rnn_extra": 10, "rnn_excitation": 30,
           "rnn_actuators": 50}

_DEFAULT_NOISE: dict[str, tuple[float, float]] = {
    "p_rail_bar": (5.0, 0.003), "soi_deg": (0.05, 0.0), "u_delta_mg": (0.3, 0.005),
    "torque_nm": (3.0, 0.005), "speed_rpm": (1.0, 0.0), "p_im_kpa": (0.3, 0.003), "p_em_kpa": (0.5, 0.005),
    "maf_kgh": (2.0, 0.01), "egr_pos_pct": (0.2, 0.0), "vgt_pos_pct": (0.2, 0.0), "chi_egr": (0.002, 0.0),
    "nox_ppm": (2.0, 0.015), "soot_pct": (0.03, 0.02),
}

#: physical clipping after the noise and of the emission heads' outputs (a sensor does not read below 0 etc.)
CLIP: dict[str, tuple[float, float]] = {
    "p_rail_bar": (0.0, 3000.0), "u_delta_mg": (0.0, 400.0), "speed_rpm": (0.0, 4000.0),
    "p_im_kpa": (30.0, 1000.0), "p_em_kpa": (30.0, 2000.0), "maf_kgh": (0.0, 5000.0),
    "egr_pos_pct": (0.0, 100.0), "vgt_pos_pct": (0.0, 100.0), "chi_egr": (0.0, 1.0),
    "nox_ppm": (0.0, 5000.0), "soot_pct": (0.0, 100.0),
}


@dataclass
class NoiseModel:
    """Gaussian measurement noise, standard deviation ``abs + rel * |value|`` per channel (**ASSUMED**).

    Attributes
    ----------
    levels : dict name -> (abs, rel)
        Per-channel levels (defaults: the module table).
    steady_scale : float
        Factor on the levels for steady-state (window-averaged) points.
    enabled : bool
        ``False`` gives noise-free data.
    """

    levels: dict[str, tuple[float, float]] = field(default_factory=lambda: dict(_DEFAULT_NOISE))
    steady_scale: float = 0.5
    enabled: bool = True

    def apply(self, df, rng: np.random.Generator, scale: float = 1.0) -> None:
        """Add noise in place to the channels of ``df`` that have a level (fixed channel order)."""
        if not self.enabled:
            return
        n = len(df)
        for name in sorted(self.levels):
            if name not in df.columns:
                continue
            a, r = self.levels[name]
            v = df[name].to_numpy(dtype=float)
            v = v + scale * (a + r * np.abs(v)) * rng.standard_normal(n)
            lo, hi = CLIP.get(name, (-np.inf, np.inf))
            df[name] = np.clip(v, lo, hi)


def default_calibration(maps: Any = None, envelope: Any = None):
    """Return ``(maps, envelope)``: the ones given, the shipped calibration maps and engine envelope for ``None``."""
    if maps is None:
        from ...engine.calibration import default_maps

        maps = default_maps()
    if envelope is None:
        from ...engine.envelope import default_envelope

        envelope = default_envelope()
    return maps, envelope


def scalar(v) -> float:
    """Return the first element of ``v`` as a float."""
    return float(np.asarray(v, dtype=float).reshape(-1)[0])


def fnn_columns(Y: np.ndarray, names: Sequence[str], fp=None) -> dict[str, np.ndarray]:
    """Return the FNN input columns (and ``chi_egr``) of logged plant outputs ``Y`` (columns named ``names``)."""
    from ...engine.hifi import fnn_input_matrix

    sig = {n: Y[:, i] for i, n in enumerate(names)}
    V = fnn_input_matrix(sig, fp)
    out = {c: V[:, j] for j, c in enumerate(FNN_INPUTS)}
    out["chi_egr"] = sig["chi_egr"].copy()
    return out


def frame_hash(df) -> str:
    """sha256 of the schema columns of a table (independent of the file format)."""
    import hashlib

    h = hashlib.sha256()
    h.update(str(len(df)).encode())
    for c in df.columns:
        s = df[c]
        h.update(str(c).encode())
        if s.dtype.kind in "fiub":
            h.update(np.ascontiguousarray(s.to_numpy(dtype="<f8")).tobytes())
        else:
            h.update("\x00".join(map(str, s.tolist())).encode())
    return h.hexdigest()
