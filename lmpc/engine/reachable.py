r"""Reachable set of the airpath set-points: the steady states of the plant over the actuator box.

At each point :math:`(N_e, w_{inj})` of the calibration grid the plant's steady states over the actuator box
(EGR 0-80 %, VGT 20-100 %, a 7 x 7 grid of positions, :func:`lmpc.engine.steady.steady_state`) give a cloud
of :math:`(p_{im}, \chi_{egr})`.  It is stored compactly as the **support function** of its convex hull in
``K`` directions of the normalized plane :math:`z = (p_{im}/s_p,\ \chi/s_\chi)`
(:math:`s_p = 50` kPa, :math:`s_\chi = 0.05`):

.. math::

    h_k = \max_i\ n_k^\top z_i,\qquad n_k = (\cos\theta_k, \sin\theta_k),\quad \theta_k = 2\pi k / K,

so the set is the polygon :math:`\{z : n_k^\top z \le h_k - \mu\}` (``margin`` :math:`\mu`, default 0.02,
i.e. 1 kPa / 0.001 inward).  Between grid points the support functions are interpolated bilinearly in
:math:`(N_e, w_{inj})` (a convex combination of support functions is the support function of the same
combination of the sets, so the interpolant is again a convex polygon).  :meth:`ReachableSet.project`
returns the nearest point of the polygon (normalized metric) to a requested set-point.

Limits (stated, not hidden): the convex hull over-approximates the image of the actuator box where that
image is not convex, and the 7 x 7 sampling under-approximates it between samples; :meth:`ReachableSet.coverage`
measures both on fresh steady states.  The plant is the package's ASSUMED mean-value engine.

The data live next to the calibration maps (``lmpc/engine/maps/reachable.npz``); regenerate them with
``python -m lmpc.engine.reachable`` (about a minute).
"""

from __future__ import annotations

import bisect
import functools
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigurationError, ModelLoadError, SolverError

__all__ = ["ReachableSet", "compute_reachable_set", "load_reachable_set", "save_reachable_set", "describe", "SCALE",
           "DATA_FILE"]

SCALE = np.array([50.0, 0.05])               # normalization of (p_im [kPa], chi [-])
DATA_FILE = Path(__file__).parent / "maps" / "reachable.npz"
EGR_BOX, VGT_BOX = (0.0, 80.0), (20.0, 100.0)


def _directions(K: int) -> np.ndarray:
    th = 2.0 * np.pi * np.arange(K) / K
    return np.column_stack([np.cos(th), np.sin(th)])


def compute_reachable_set(n_grid=None, w_grid=None, *, n_act: int = 7, K: int = 24, params=None,
                          progress: bool = False) -> dict[str, np.ndarray]:
    """Compute the support functions of the steady-state (p_im, chi) clouds (module docstring).

    ``h`` has shape (len(n_grid), len(w_grid), K); defaults: the calibration maps' grid.  Also returns the
    cloud's box (``p_min`` ... ``chi_max``) and the number of converged steady states per point.
    """
    from .calibration import default_maps
    from .steady import steady_state

    if n_grid is None or w_grid is None:
        maps = default_maps()
        n_grid = maps.n_grid if n_grid is None else n_grid
        w_grid = maps.w_grid if w_grid is None else w_grid
    n_grid, w_grid = np.asarray(n_grid, float), np.asarray(w_grid, float)
    Nd = _directions(K)
    egr = np.linspace(*EGR_BOX, n_act)
    vgt = np.linspace(*VGT_BOX, n_act)
    h = np.empty((n_grid.size, w_grid.size, K))
    box = np.empty((n_grid.size, w_grid.size, 4))
    count = np.zeros((n_grid.size, w_grid.size), dtype=int)
    for i, n in enumerate(n_grid):
        prev = None
        for j, w in enumerate(w_grid):
            Z = []
            for a, e in enumerate(egr):
                for v in (vgt if a % 2 == 0 else vgt[::-1]):          # a serpentine path for warm starts
                    try:
                        s = steady_state(float(n), float(w), float(e), float(v),
                                         x0=None if prev is None else prev.x, params=params)
                    except SolverError:          # no steady state found there: the sample is left out
                        continue
                    if s.converged:
                        prev = s
                        Z.append((s.outputs["p_im_kpa"], s.outputs["chi_egr"]))
            if not Z:
                raise RuntimeError(f"no converged steady state at n_e={n}, w_inj={w}")  # pragma: no cover
            Za = np.asarray(Z)
            h[i, j] = np.max((Za / SCALE) @ Nd.T, axis=0)
            box[i, j] = (Za[:, 0].min(), Za[:, 0].max(), Za[:, 1].min(), Za[:, 1].max())
            count[i, j] = Za.shape[0]
        if progress:  # pragma: no cover - console feedback
            print(f"reachable set: n_e = {n:.0f} rpm done", flush=True)
    return {"n_grid": n_grid, "w_grid": w_grid, "h": h, "directions": Nd, "scale": SCALE.copy(), "box": box,
            "count": count, "n_act": np.array(n_act), "egr_box": np.array(EGR_BOX), "vgt_box": np.array(VGT_BOX)}


class ReachableSet:
    """The stored reachable set with an interpolating query (module docstring).

    Parameters
    ----------
    data : dict as returned by :func:`compute_reachable_set` (or loaded from the npz).
    margin : float
        Inward offset of every half-plane in normalized units (default 0.02 = 1 kPa / 0.001).
    """

    def __init__(self, data: dict[str, np.ndarray], margin: float = 0.02) -> None:
        for k in ("n_grid", "w_grid", "h", "directions", "scale"):
            if k not in data:
                raise ModelLoadError(f"reachable-set data lack the array {k!r}")
        self.n_grid = np.asarray(data["n_grid"], float)
        self.w_grid = np.asarray(data["w_grid"], float)
        self.h = np.asarray(data["h"], float)
        self.directions = np.asarray(data["directions"], float)
        self.scale = np.asarray(data["scale"], float)
        K = self.directions.shape[0]
        if self.h.shape != (self.n_grid.size, self.w_grid.size, K) or not np.all(np.isfinite(self.h)):
            raise ModelLoadError(f"reachable-set support functions: expected finite values of shape "
                                 f"{(self.n_grid.size, self.w_grid.size, K)}, got {self.h.shape}")
        if not (np.isfinite(margin) and margin >= 0):
            raise ConfigurationError(f"margin must be finite and >= 0, got {margin!r}")
        self.margin = float(margin)
        self.data = data
        # all pairs of half-planes (for the projection's vertex candidates)
        # plain-Python copies of the grids for the scalar hot path (support() runs every EMPC step)
        self._ng, self._wg = self.n_grid.tolist(), self.w_grid.tolist()
        ii, jj = np.triu_indices(K, 1)
        Ni, Nj = self.directions[ii], self.directions[jj]
        det = Ni[:, 0] * Nj[:, 1] - Ni[:, 1] * Nj[:, 0]
        ok = np.abs(det) > 1e-9
        self._pairs = (ii[ok], jj[ok], det[ok])

    def support(self, n_e: float, w_inj: float) -> np.ndarray:
        """Return the (K,) support values at one operating point (bilinear, clipped to the grid), minus the margin."""
        ng, wg = self._ng, self._wg          # scalar arithmetic (same values as np.clip / np.searchsorted)
        n = min(max(float(n_e), ng[0]), ng[-1])
        w = min(max(float(w_inj), wg[0]), wg[-1])
        i = min(max(bisect.bisect_left(ng, n) - 1, 0), len(ng) - 2)
        j = min(max(bisect.bisect_left(wg, w) - 1, 0), len(wg) - 2)
        a = (n - ng[i]) / (ng[i + 1] - ng[i])
        b = (w - wg[j]) / (wg[j + 1] - wg[j])
        H = self.h
        return ((1 - a) * (1 - b) * H[i, j] + a * (1 - b) * H[i + 1, j] + (1 - a) * b * H[i, j + 1]
                + a * b * H[i + 1, j + 1]) - self.margin

    def contains(self, n_e: float, w_inj: float, p_im_kpa: float, chi: float, tol: float = 1e-9) -> bool:
        """Whether ``(p_im, chi)`` lies in the (margin-shrunk) polygon at ``(n_e, w_inj)``."""
        z = np.array([p_im_kpa, chi]) / self.scale
        return bool(np.all(self.directions @ z <= self.support(n_e, w_inj) + tol))

    def project(self, n_e: float, w_inj: float, p_im_kpa: float, chi: float) -> tuple[float, float]:
        """Return the nearest reachable ``(p_im [kPa], chi)`` at ``(n_e, w_inj)`` (itself when reachable)."""
        for nm, v in (("n_e", n_e), ("w_inj", w_inj), ("p_im_kpa", p_im_kpa), ("chi", chi)):
            if not math.isfinite(v):
                raise ConfigurationError(f"ReachableSet.project: {nm} must be finite, got {v!r}")
        Nd, h = self.directions, self.support(n_e, w_inj)
        z = np.array([p_im_kpa, chi], dtype=float) / self.scale
        viol = Nd @ z - h
        if viol.max() <= 1e-12:
            return float(p_im_kpa), float(chi)
        tol = 1e-9
        # candidates: the projection onto each violated line, and the vertices (pairs of lines)
        c1 = z[None, :] - np.maximum(viol, 0.0)[:, None] * Nd
        ii, jj, det = self._pairs
        Ni, Nj = Nd[ii], Nd[jj]
        vx = (h[ii] * Nj[:, 1] - h[jj] * Ni[:, 1]) / det
        vy = (Ni[:, 0] * h[jj] - Nj[:, 0] * h[ii]) / det
        cand = np.vstack([c1, np.column_stack([vx, vy])])
        feas = np.all(cand @ Nd.T <= h[None, :] + tol, axis=1)
        if not feas.any():            # an empty polygon (margin larger than the set): its centre
            best = np.linalg.lstsq(Nd, h, rcond=None)[0]
        else:
            c = cand[feas]
            best = c[int(np.argmin(np.sum((c - z) ** 2, axis=1)))]
        out = best * self.scale
        return float(out[0]), float(out[1])

    def coverage(self, samples: list[tuple[float, float, float, float]]) -> float:
        """Fraction of ``(n_e, w_inj, p_im, chi)`` samples (e.g. fresh steady states) inside the polygon."""
        return float(np.mean([self.contains(*s, tol=1e-6) for s in samples])) if samples else float("nan")


def save_reachable_set(data: dict[str, np.ndarray], path: str | Path = DATA_FILE) -> Path:
    """Write ``data`` (from :func:`compute_reachable_set`) with a manifest to ``path`` (``.npz``); return the path."""
    path = Path(path)
    meta = {"description": "support functions of the steady-state (p_im, chi) sets over the actuator box",
            "generator": "lmpc.engine.reachable.compute_reachable_set", "plant": "ASSUMED mean-value engine"}
    np.savez_compressed(path, **data, manifest=np.array(json.dumps(meta)))  # type: ignore[arg-type]  # numpy's stubs check **kwds against allow_pickle: bool; these are array names
    return path


@functools.lru_cache(maxsize=4)
def load_reachable_set(path: str | None = None, margin: float = 0.02) -> ReachableSet:
    """Return the package's reachable set (``lmpc/engine/maps/reachable.npz``) or the one at ``path``."""
    p = Path(path) if path is not None else DATA_FILE
    if not p.is_file():
        raise ModelLoadError(f"reachable-set file {p} not found; generate it with `python -m lmpc.engine.reachable`")
    with np.load(p, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files if k != "manifest"}
    return ReachableSet(data, margin=margin)


def describe(rs: ReachableSet, n_e: float, w_inj: float) -> dict[str, Any]:
    """Return the polygon's box at one point (for reports): p_im and chi ranges [kPa, -]."""
    h = rs.support(n_e, w_inj)
    # the box of the polygon: support in the +-x / +-y directions (directions 0, K/4, K/2, 3K/4)
    K = rs.directions.shape[0]
    idx = [0, K // 4, K // 2, 3 * K // 4]
    return {"p_im_kpa": (-h[idx[2]] * rs.scale[0], h[idx[0]] * rs.scale[0]),
            "chi": (-h[idx[3]] * rs.scale[1], h[idx[1]] * rs.scale[1])}


def main(argv: list[str] | None = None) -> int:  # pragma: no cover - data generation
    import argparse

    ap = argparse.ArgumentParser(prog="python -m lmpc.engine.reachable", description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=str(DATA_FILE))
    ap.add_argument("--n-act", type=int, default=7)
    ap.add_argument("--K", type=int, default=24)
    a = ap.parse_args(argv)
    data = compute_reachable_set(n_act=a.n_act, K=a.K, progress=True)
    print(save_reachable_set(data, a.out))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
