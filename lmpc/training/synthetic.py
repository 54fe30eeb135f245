"""Small synthetic data sets in the dyno schema, for tests, CI and trying the pipeline without the plant.

They are **not** engine data: smooth, plausible-looking functions of plausible-looking inputs with known
structure (so a network must be able to learn them).  NumPy and SciPy only.
"""

from __future__ import annotations

import numpy as np

__all__ = ["synthetic_dyno", "synthetic_rnn_traces", "synthetic_emissions"]


def _smooth(rng: np.random.Generator, n: int, tau_samples: float) -> np.ndarray:
    """Low-pass filtered white noise scaled to roughly [-1, 1]."""
    from scipy.signal import lfilter

    a = np.exp(-1.0 / max(tau_samples, 1.0))
    w = rng.standard_normal(n + int(5 * tau_samples))
    y = lfilter([1 - a], [1, -a], w)[-n:]
    y = y / (3 * y.std() + 1e-12)
    return np.clip(y, -1.0, 1.0)


def synthetic_emissions(v: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Smooth 'truth' NOx [ppm] and soot [%] as functions of the ten FNN inputs (dict of arrays)."""
    q = v["u_delta_mg"] / 250.0
    n = v["speed_rpm"] / 2000.0
    egr = v["egr_pos_pct"] / 100.0
    lam = v["maf_kgh"] / (3.6 * 6 * v["u_delta_mg"] * v["speed_rpm"] / 120.0 * 1e-3 * 14.5 + 1e-6)
    nox = 900.0 * np.exp(-1.8 * egr) * (0.3 + q) * np.exp(0.04 * (v["soi_deg"] + 5.0)) \
        * (v["p_rail_bar"] / 1500.0) ** 0.3 * (0.8 + 0.4 * n)
    soot = 0.3 + 6.0 * np.exp(-2.0 * (np.clip(lam, 0.5, 6.0) - 1.0)) * (1500.0 / v["p_rail_bar"]) ** 1.2 \
        * np.exp(0.06 * (v["soi_deg"] + 5.0)) + 0.02 * v["torque_nm"] / 100.0
    return np.clip(nox, 0.0, 4900.0), np.clip(soot, 0.0, 99.0)


def _inputs(speed: np.ndarray, fuel: np.ndarray, egr: np.ndarray, vgt: np.ndarray,
            rng: np.random.Generator, rail_dev: np.ndarray, soi_dev: np.ndarray) -> dict[str, np.ndarray]:
    nt = (speed - 500.0) / 1500.0
    qt = fuel / 250.0
    p_rail = np.clip(500 + 1700 * (0.35 * nt + 0.65 * qt), 500, 2400) * (1 + rail_dev)
    soi = -(3 + 7 * nt) + 2 * qt + soi_dev
    torque = 8.88 * fuel - (50 + 130 * nt ** 2 + 70 * nt)
    p_im = 100 + 180 * qt * (0.5 + 0.5 * nt) * (1.3 - 0.6 * vgt / 100) + rng.normal(0, 1.0, speed.shape)
    p_em = p_im * (1.05 + 0.6 * (1 - vgt / 100)) + rng.normal(0, 1.0, speed.shape)
    maf = np.clip(0.45 * p_im * speed / 100 * (1 - 0.5 * egr / 100) , 20, 4900)
    return {"p_rail_bar": p_rail, "soi_deg": soi, "u_delta_mg": fuel, "torque_nm": torque, "speed_rpm": speed,
            "p_im_kpa": p_im, "p_em_kpa": p_em, "maf_kgh": maf, "egr_pos_pct": egr, "vgt_pos_pct": vgt}


def synthetic_dyno(n_transient: int = 1200, n_steady: int = 60, seed: int = 0, dt: float = 0.1,
                   noise: float = 0.02):
    """Return a dyno table (schema of :mod:`lmpc.data.schema`, ``require="all"``) with a transient and a steady part.

    Transient rows: 10 Hz, smooth random speed / fuel / actuator trajectories.  Steady rows: random
    operating points with wider actuator settings (higher soot), one per second.  Outputs are
    :func:`synthetic_emissions` with multiplicative Gaussian noise ``noise``.
    """
    import pandas as pd

    rng = np.random.default_rng(seed)
    n = n_transient
    speed = 1250 + 600 * _smooth(rng, n, 80)
    fuel = np.clip(110 + 100 * _smooth(rng, n, 30), 8, 240)
    egr = np.clip(40 + 35 * _smooth(rng, n, 40), 0, 100)
    vgt = np.clip(60 + 30 * _smooth(rng, n, 40), 20, 100)
    vt = _inputs(speed, fuel, egr, vgt, rng, 0.02 * _smooth(rng, n, 20), 0.5 * _smooth(rng, n, 20))
    m = n_steady
    vs = _inputs(rng.uniform(600, 1900, m), rng.uniform(10, 240, m), rng.uniform(0, 100, m),
                 rng.uniform(20, 100, m), rng, rng.uniform(-0.15, 0.15, m), rng.uniform(-3, 3, m))
    frames = []
    for kind, v, t in (("transient", vt, np.arange(n) * dt), ("steady", vs, 1e4 + np.arange(m) * 1.0)):
        nox, soot = synthetic_emissions(v)
        k = len(t)
        df = pd.DataFrame({"time_s": t, "kind": kind, **v})
        df["nox_ppm"] = np.clip(nox * (1 + noise * rng.standard_normal(k)), 0, 4900)
        df["soot_pct"] = np.clip(soot * (1 + noise * rng.standard_normal(k)), 0, 99)
        df["chi_egr"] = np.clip(0.45 * v["egr_pos_pct"] / 100, 0, 1)
        df["w_inj_mg"] = v["u_delta_mg"]
        frames.append(df)
    return pd.concat(frames, ignore_index=True)


def synthetic_rnn_traces(n_traces: int = 3, n_samples: int = 600, seed: int = 0, dt: float = 0.1,
                         alpha: tuple[float, float] = (0.35, 0.25)):
    """Time series for the RNN (schema columns ``require="rnn"``) from a known first-order system.

    ``x_{k+1} = x_k + alpha * (x_ss(u_k) - x_k)`` with smooth static maps ``x_ss`` of
    ``u = [p_im, chi_egr, N_e, w_inj]`` -- a stand-in for emissions with a sensor lag.
    Returns a list of DataFrames (one per trace, ``segment`` = trace index).
    """
    import pandas as pd

    rng = np.random.default_rng(seed)
    out = []
    a = np.asarray(alpha, dtype=float)
    for j in range(n_traces):
        n = n_samples
        speed = 1250 + 550 * _smooth(rng, n, 60)
        w = np.clip(110 + 100 * _smooth(rng, n, 20), 5, 240)
        p_im = np.clip(100 + 170 * (w / 250) * (0.6 + 0.4 * (speed - 500) / 1500) + 15 * _smooth(rng, n, 15),
                       80, 400)
        chi = np.clip(0.18 + 0.12 * _smooth(rng, n, 25), 0.0, 0.5)
        nox_ss = 1100 * np.exp(-7.0 * chi) * (0.25 + w / 250) * (0.8 + 0.3 * speed / 2000)
        lam = p_im / (w + 5) * 1.2
        soot_ss = 0.3 + 5.0 * np.exp(-1.5 * (np.clip(lam, 0.2, 8) - 0.8)) * (1 + chi)
        x = np.empty((n, 2))
        x[0] = [nox_ss[0], soot_ss[0]]
        for k in range(n - 1):
            x[k + 1] = x[k] + a * (np.array([nox_ss[k], soot_ss[k]]) - x[k])
        out.append(pd.DataFrame({"time_s": np.arange(n) * dt, "kind": "transient", "segment": j,
                                 "nox_ppm": np.clip(x[:, 0], 0, 4900), "soot_pct": np.clip(x[:, 1], 0, 99),
                                 "p_im_kpa": p_im, "chi_egr": chi, "speed_rpm": speed, "w_inj_mg": w}))
    return out
