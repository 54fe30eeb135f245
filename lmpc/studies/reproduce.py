r"""``lmpc reproduce``: the paper's §IV on lmpc's plant -- baseline and EMPC-A..D, Tables I-IV, figures, report.

What it does
------------
1. Loads the shipped RNN (``lmpc/resources/models/rnn``), the calibration maps, the scenarios (``lmpc/scenarios``) and the
   cycles: the case study, the WHTC and -- when ``lmpc/resources/cycles/ftp_hd.csv`` (or ``--ftp PATH``) exists -- the FTP.
2. Runs the baseline ("w/o EMPC") on every cycle.  When the scenario files give
   ``soot_limit_exceedance`` (shipped: 5.22 %, the paper's WHTC baseline value of Table IV), the study's
   :math:`Soot^{lim}` is re-derived from the WHTC baseline: the :math:`(1 - e)` time-quantile of its soot, so
   that the baseline exceeds it the same share of time as in the paper.
3. Runs EMPC-A..D on every cycle with the selected variant and QP backend.
4. Computes the paper's metrics (:mod:`lmpc.sim.metrics`) and prints Tables I-IV in the paper's layout,
   writes figures, the Parquet runs, ``tables.json`` and ``report.md`` (with the comparison with the paper,
   computed from the numbers).

The closed loop
---------------
A *runner* turns (cycle, supervisor) into a run table.  The default runner, :func:`hierarchical_runner`, is the
paper's multi-rate loop :func:`lmpc.sim.loop.run_closed_loop`: the engine plant with the **FNN emission head**
(``lmpc/resources/models/fnn``; EM-1 by option) every 5 ms, the airpath MPC (:class:`~lmpc.control.airpath.AirpathMPC`, QP
variant, OSQP) every 20 ms, and every 0.1 s the EMPC (shipped RNN) wrapped in :class:`LoopSupervisor` -- which
measures NOx and soot as the head's outputs (no sensor lag, like the RNN's training data; ``sensors=True``
for analyser dynamics) and passes the map targets in by reference -- or
:class:`~lmpc.control.baseline.MapSupervisor` for the baseline.  :func:`run_table` gives the table the metrics
and figures use.  The ``surrogate`` runner (:func:`rnn_surrogate_runner`) closes the loop around the RNN itself
at 0.1 s (the set-points reach the emission model directly, exhaust flow from a speed-density estimate): it is
**not** the paper's plant; it exists for studying the EMPC alone.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..control.baseline import MapSupervisor
from ..errors import ConfigurationError
from ..sim.compose import EmissionHead, default_rnn, make_supervisor  # re-exported
from ..sim.metrics import LayerStats, Metrics, hold_weights, layer_stats, metrics_from_frame, relative_change
from ..sim.scenarios import PAPER_SCENARIOS, Scenario, load_scenario

_log = logging.getLogger(__name__)

__all__ = ["reproduce", "run_case", "CaseRun", "StudyResult", "rnn_surrogate_runner", "hierarchical_runner",
           "format_tables", "PAPER", "make_supervisor", "default_rnn", "QUICK_WHTC_S",
           "EmissionHead", "LoopSupervisor", "run_table", "report_from_runs"]

#: the WHTC excerpt of ``--quick`` [s]: the motorway ramp (transients up to full load), 60 s
QUICK_WHTC_S = (1200.0, 1260.0)
EMPC_SCENARIOS = ("A", "B", "C", "D")

#: The paper's Tables I-IV (% change against the baseline; R as a share in %).  Case study: no EMPC-C.
PAPER: dict[str, dict[str, dict[str, float]]] = {
    "case-study": {
        "A": {"cum_nox_g": -1.941, "peak_nox_ppm": -14.629, "avg_soot_pct": 2.301, "peak_soot_pct": 5.095,
              "soot_above_limit_pct": 2.997},
        "B": {"cum_nox_g": -6.116, "peak_nox_ppm": -18.953, "avg_soot_pct": 4.873, "peak_soot_pct": 16.482,
              "soot_above_limit_pct": 17.383},
        "D": {"cum_nox_g": -4.994, "peak_nox_ppm": -18.953, "avg_soot_pct": 3.740, "peak_soot_pct": 9.298,
              "soot_above_limit_pct": 14.386},
        "baseline": {"soot_above_limit_pct": 0.0},
    },
    "ftp": {
        "A": {"cum_nox_g": -4.637, "peak_nox_ppm": -1.348, "avg_soot_pct": -3.39, "peak_soot_pct": -5.27,
              "soot_above_limit_pct": 10.88},
        "B": {"cum_nox_g": -9.463, "peak_nox_ppm": 0.064, "avg_soot_pct": -0.77, "peak_soot_pct": -0.41,
              "soot_above_limit_pct": 11.67},
        "C": {"cum_nox_g": 9.286, "peak_nox_ppm": -1.649, "avg_soot_pct": -4.56, "peak_soot_pct": -24.69,
              "soot_above_limit_pct": 6.47},
        "D": {"cum_nox_g": -0.867, "peak_nox_ppm": -6.308, "avg_soot_pct": -7.425, "peak_soot_pct": -16.07,
              "soot_above_limit_pct": 7.46},
        "baseline": {"soot_above_limit_pct": 10.21},
    },
    "whtc": {
        "A": {"cum_nox_g": -1.913, "peak_nox_ppm": -5.514, "avg_soot_pct": 3.44, "peak_soot_pct": 12.62,
              "soot_above_limit_pct": 5.56},
        "B": {"cum_nox_g": -12.921, "peak_nox_ppm": -12.970, "avg_soot_pct": 10.39, "peak_soot_pct": 11.18,
              "soot_above_limit_pct": 6.81},
        "C": {"cum_nox_g": 4.962, "peak_nox_ppm": -0.719, "avg_soot_pct": -3.70, "peak_soot_pct": -14.97,
              "soot_above_limit_pct": 2.93},
        "D": {"cum_nox_g": -8.299, "peak_nox_ppm": -12.968, "avg_soot_pct": 4.62, "peak_soot_pct": -14.27,
              "soot_above_limit_pct": 3.94},
        "baseline": {"soot_above_limit_pct": 5.22},
    },
}
#: The paper: fuel of all EMPC cases against the baseline (FTP -0.4 %, WHTC -0.6 %).
PAPER_FUEL = {"ftp": -0.4, "whtc": -0.6}


# ================================================================================================ runners
@dataclass
class CaseRun:
    """One closed-loop run: its table (time-major, physical units), per-layer statistics and metrics."""

    cycle: str
    scenario: str
    table: Any                                  # pandas.DataFrame
    stats: dict[str, LayerStats] = field(default_factory=dict)
    metrics: Metrics | None = None
    wall_s: float = 0.0
    result: Any = None                          # the loop's SimulationResult, when the loop produced one
    config: dict[str, Any] = field(default_factory=dict)

    def require_metrics(self) -> Metrics:
        """Return the run's metrics; a run whose metrics were not computed yet is an error naming it."""
        if self.metrics is None:
            raise ConfigurationError(f"run {self.cycle}/{self.scenario}: its metrics were not computed")
        return self.metrics

    def save(self, path: Path) -> Path:
        """Write the run into the folder ``path``.

        The folder gets ``table.parquet`` (the study's run table), ``case.json`` (scenario, configuration,
        metrics, layer statistics, versions) and -- for a loop run -- the loop's own ``signals.parquet``,
        ``layer_*.parquet`` and ``manifest.json`` (SHA-256 hashes of the files).
        """
        from ..io import package_versions, sha256_file, write_atomic, write_json_atomic

        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        if self.result is not None and hasattr(self.result, "save"):
            self.result.save(path)
        write_atomic(path / "table.parquet", lambda p: self.table.to_parquet(p, index=False))
        write_json_atomic(path / "case.json", {
            "cycle": self.cycle, "scenario": self.scenario, "config": self.config, "wall_s": self.wall_s,
            "metrics": None if self.metrics is None else self.metrics.to_dict(),
            "stats": {k: v.to_dict() for k, v in self.stats.items()}, "versions": package_versions(),
            "files": {"table.parquet": sha256_file(path / "table.parquet")}})
        return path

    @classmethod
    def load(cls, path: Path, *, table: bool = True) -> CaseRun:
        """Return a run written by :meth:`save`.

        ``table=False`` leaves the table unread; the loop's result is not reloaded.  Tables saved before the
        signal vocabulary (``p_im_adj_kpa``, ``chi_adj``, ``w_inj_adj_mg``, ``u_egr``/``u_vgt`` as the
        commands) are read with the vocabulary's names (:mod:`lmpc.signals`).
        """
        import pandas as pd

        path = Path(path)
        case = json.loads((path / "case.json").read_text())
        return cls(cycle=case["cycle"], scenario=case["scenario"],
                   table=_vocabulary_table(pd.read_parquet(path / "table.parquet")) if table else None,
                   stats={k: LayerStats(**v) for k, v in case["stats"].items()},
                   metrics=None if case["metrics"] is None else Metrics(**case["metrics"]), wall_s=case["wall_s"],
                   config=case["config"])


Runner = Callable[..., CaseRun]


def _stats_from_steps(steps: Sequence[Any]) -> LayerStats:
    return layer_stats([s.timings.get("total", np.nan) for s in steps], [s.status for s in steps],
                       [s.fallback for s in steps], [s.iterations for s in steps],
                       {k: [s.timings.get(k, 0.0) for s in steps] for k in ("linearize", "update", "solve")})


def rnn_surrogate_runner(model: Any) -> Runner:
    r"""Return a runner that closes the loop around the RNN itself at 0.1 s (module docstring; not the paper's plant).

    Exhaust flow: speed-density air flow :math:`W_{ei} = 0.9\,p_{im} V_d N_e / (120\,R\,T_{im})` with
    :math:`V_d` = 12.7 L, :math:`T_{im}` = 320 K, plus the fuel flow; the actual :math:`p_{im}, \chi_{egr}` equal
    the set-points (a perfect airpath).
    """

    def run(cycle: Any, supervisor: Any, *, progress: bool = False, name: str = "") -> CaseRun:
        import pandas as pd
        from tqdm.auto import tqdm

        c = cycle.resample(0.1) if abs(cycle.dt - 0.1) > 1e-9 else cycle
        T = len(c)
        ne, wt = c.n_e, c.w_inj_trg
        x = np.array([300.0, 1.0])
        u = np.zeros(3)
        rows = np.zeros((T, 10))
        steps = []
        # settle the initial state on the first operating point
        p0, c0 = MapSupervisor(getattr(supervisor, "maps", None)).maps.setpoints(ne[0], wt[0])
        for _ in range(50):
            x = model.step(x, np.array([float(p0), float(c0), wt[0]]), np.array([ne[0]]))
        supervisor.reset({"nox_ppm": x[0], "soot_pct": x[1], "N_e": ne[0], "w_inj_trg": wt[0]}, {})
        N = getattr(supervisor, "N", 10)
        for k in tqdm(range(T), disable=not progress, desc=name or "run", leave=False, mininterval=0.5):
            meas = {"nox_ppm": float(x[0]), "soot_pct": float(x[1]), "N_e": float(ne[k]), "w_inj_trg": float(wt[k])}
            refs = {"preview": c.preview(k, N)} if getattr(getattr(supervisor, "config", None), "preview", False) else {}
            s = supervisor.step(meas, refs)
            steps.append(s)
            u = s.u
            W_ei = 0.9 * u[0] * 1e3 * 0.0127 * ne[k] / 120.0 / (287.0 * 320.0)
            W_f = 1e-6 / 120.0 * u[2] * ne[k] * 6
            rows[k] = [c.time[k], x[0], x[1], W_ei + W_f, W_f, ne[k], u[0], u[1], u[2], wt[k]]
            x = model.step(x, u, np.array([ne[k]]))
            x = np.maximum(x, 0.0)
        df = pd.DataFrame(rows, columns=["time_s", "nox_ppm", "soot_pct", "W_eo", "W_f", "n_e", "p_im_ref_kpa",
                                         "chi_ref", "w_inj_mg", "w_inj_trg_mg"])
        df["p_im_kpa"], df["chi_egr"] = df["p_im_ref_kpa"], df["chi_ref"]
        df["p_im_trg_kpa"] = [s.info.get("p_im_trg_kpa", np.nan) for s in steps]
        df["chi_trg"] = [s.info.get("chi_trg", np.nan) for s in steps]
        df["empc_step_s"] = [s.timings.get("total", np.nan) for s in steps]
        df["empc_status"] = [s.status for s in steps]
        return CaseRun(cycle=c.name, scenario=name, table=df, stats={"supervisor": _stats_from_steps(steps)})

    return run


class LoopSupervisor:
    r"""Adapter of an EMPC (or any supervisor of the EMPC's interface) to :func:`lmpc.sim.loop.run_closed_loop`.

    Every 0.1 s the loop hands over its supervisor measurement (:func:`lmpc.sim.loop.supervisor_measurement`,
    the one place it is built: NOx [ppm] and soot [%] *measured or estimated* as the paper assumes -- the
    emission head on the current plant outputs, the FNN "virtual sensor" the RNN was identified on, or with
    ``run_closed_loop(..., sensors=..., supervisor_emissions="sensors")`` the lagged analyser readings) and
    ``{"n_e", "w_inj_trg"}``.  The adapter passes ``nox_ppm``, ``soot_pct``, :math:`N_e` and :math:`w^{trg}` on
    (``head`` only names the head in :meth:`config`).  The map targets :math:`p_{im}^{trg}(N_e, w^{trg})`,
    :math:`\chi^{trg}(N_e, w^{trg})` are evaluated once for the whole run on the supervisor grid (vectorised)
    and reach the EMPC through ``references`` (scalars, or (N,) previews), so the EMPC does not evaluate the
    maps on its hot path.  A reference that does not match the precomputed grid (another grid, a restart)
    falls back to evaluating the maps.  The returned ``info`` carries ``p_im_trg_kpa``/``chi_trg`` for the
    loop's log.
    """

    def __init__(self, inner: Any, head: EmissionHead, cycle: Any, maps: Any, *, dt: float = 0.1,
                 t_start: float | None = None, duration: float | None = None) -> None:
        self.inner = inner
        self.head = head
        self.maps = maps
        self.dt = float(dt)
        self.N = int(getattr(inner, "N", 10))
        t0 = float(cycle.time[0] if t_start is None else t_start)
        t1 = float(cycle.time[-1] if duration is None else t0 + duration)
        n = int(np.floor((t1 - t0) / self.dt + 1e-9)) + 1 + self.N
        tg = t0 + self.dt * np.arange(n)
        self._ne = np.interp(tg, cycle.time, cycle.n_e)
        self._w = np.interp(tg, cycle.time, cycle.w_inj_trg)
        p, c = maps.setpoints(self._ne, np.maximum(self._w, 1.0))
        self._p = np.asarray(p, dtype=float).reshape(-1)
        self._c = np.asarray(c, dtype=float).reshape(-1)
        self._k = 0
        self._meas = {"nox_ppm": 0.0, "soot_pct": 0.0, "N_e": 0.0, "w_inj_trg": 0.0}
        self.preview = bool(getattr(getattr(inner, "config", None), "preview", False))

    def config(self) -> dict[str, Any]:
        """Return the supervisor's settings (inner controller, measurement, emission head, EMPC) as JSON-ready data."""
        cfg: Any = getattr(self.inner, "config", None)
        return {"controller": type(self.inner).__name__, "measurement": "the loop's (supervisor_measurement)",
                "emission_head": repr(self.head),
                "empc": cfg.to_dict() if hasattr(cfg, "to_dict") else (cfg() if callable(cfg) else None)}

    def _targets(self, k: int, ne: Any, w: Any) -> tuple[Any, Any]:
        ne0, w0 = float(np.ravel(ne)[0]), float(np.ravel(w)[0])
        if np.ndim(ne) == 0:
            if k < self._ne.size and abs(self._ne[k] - ne0) < 1e-6 and abs(self._w[k] - w0) < 1e-6:
                return float(self._p[k]), float(self._c[k])
            p, c = self.maps.setpoints(ne0, max(w0, 1.0))
            return float(p), float(c)
        n = min(self.N, np.size(ne))
        if k + n <= self._ne.size and np.allclose(self._ne[k:k + n], np.ravel(ne)[:n], atol=1e-6) \
                and np.allclose(self._w[k:k + n], np.ravel(w)[:n], atol=1e-6):
            return self._p[k:k + n], self._c[k:k + n]
        p, c = self.maps.setpoints(np.ravel(ne)[:n], np.maximum(np.ravel(w)[:n], 1.0))
        return np.asarray(p, float), np.asarray(c, float)

    def _measure(self, y: Mapping[str, Any], ne: Any, w: Any, first: bool) -> dict[str, float]:
        # the loop's measurement (lmpc.sim.loop.supervisor_measurement), validated (lmpc.sim.validation)
        if "nox_ppm" not in y or "soot_pct" not in y:
            raise ConfigurationError("LoopSupervisor: the measurement has no nox_ppm/soot_pct; run the loop with an "
                                     "emission head (lmpc.sim.loop.supervisor_measurement adds its outputs)")
        m = self._meas
        m["nox_ppm"], m["soot_pct"] = float(y["nox_ppm"]), float(y["soot_pct"])
        m["N_e"], m["w_inj_trg"] = float(np.ravel(ne)[0]), float(np.ravel(w)[0])
        return m

    def _refs(self, k: int, ref: Mapping[str, Any]) -> dict[str, Any]:
        ne, w = ref["n_e"], ref["w_inj_trg"]
        p, c = self._targets(k, ne, w)
        out: dict[str, Any] = {"p_im_trg": p, "chi_trg": c}
        if np.ndim(ne) > 0:
            if self.preview:
                out["preview"] = {"n_e": np.ravel(ne)[:self.N], "w_inj_trg": np.ravel(w)[:self.N]}
            else:   # the loop previews but the EMPC holds: current values only
                out = {"p_im_trg": float(np.ravel(p)[0]), "chi_trg": float(np.ravel(c)[0])}
        return out

    def reset(self, measurement: Mapping[str, Any], references: Mapping[str, Any]) -> None:
        """Reset the tick counter and the inner controller at the first measurement."""
        self._k = 0
        m = self._measure(measurement, references["n_e"], references["w_inj_trg"], first=True)
        self._first = True
        self.inner.reset(m, self._refs(0, references))

    def step(self, measurement: Mapping[str, Any], references: Mapping[str, Any]):
        """Run the inner controller on the loop's measurement; return its step with the targets and readings in ``info``."""
        k = self._k
        self._k += 1
        m = self._measure(measurement, references["n_e"], references["w_inj_trg"], first=False)
        refs = self._refs(k, references)
        s = self.inner.step(m, refs)
        info = s.info
        info["p_im_trg_kpa"] = float(np.ravel(refs["p_im_trg"])[0])
        info["chi_trg"] = float(np.ravel(refs["chi_trg"])[0])
        info["nox_meas_ppm"], info["soot_meas_pct"] = m["nox_ppm"], m["soot_pct"]
        return s


def _layer_stats_from_result(res: Any, layer: str) -> LayerStats | None:
    tab = res.layers.get(layer)
    if not tab or "total_ms" not in tab:
        return None
    # a phase that is zero on every step was not measured by that layer (e.g. ``model`` of a controller whose
    # model is not a compiled CasADi function): left out rather than reported as taking no time
    phases = {k[:-3]: 1e-3 * np.asarray(v, float) for k, v in tab.items()
              if k.endswith("_ms") and k != "total_ms" and np.any(np.asarray(v, float) != 0)}
    return layer_stats(1e-3 * np.asarray(tab["total_ms"], float), tab.get("status", []), tab.get("fallback", []),
                       tab.get("iterations"), phases)


def _held(t_log: np.ndarray, t_layer: np.ndarray, values: Any) -> np.ndarray:
    """Values of a layer table sampled-and-held on the log grid."""
    v = np.asarray(values)
    i = np.clip(np.searchsorted(t_layer, t_log + 1e-9, side="right") - 1, 0, max(v.size - 1, 0))
    return v[i]


def _vocabulary_table(df: Any) -> Any:
    """Return a run table read from disk with its columns brought to the vocabulary's names (older runs).

    Before the vocabulary the table carried copies of the loop's columns under other names; ``u_egr`` /
    ``u_vgt`` were the commands there (the vocabulary's ``u_egr_cmd`` / ``u_vgt_cmd``).
    """
    from ..signals import canonical

    old = "p_im_adj_kpa" in df.columns
    cols = set(df.columns)
    ren: dict[str, str] = {}
    drop: list[str] = []
    for col in df.columns:
        new = canonical(col)
        if old and col in ("u_egr", "u_vgt"):
            new = f"{col}_cmd"
        if new == col:
            continue
        if new in cols or new in ren.values():
            drop.append(col)                # a copy of a column that is there under its name
        else:
            ren[col] = new
    return df.drop(columns=drop).rename(columns=ren) if (ren or drop) else df


def run_table(res: Any) -> Any:
    """Return the run table of a :class:`~lmpc.result.SimulationResult`: its signals as a table with ``time_s``.

    The loop's signals under their names (one vocabulary, :mod:`lmpc.signals`; ``docs/signals.md``) with
    ``time_s`` for the time: ``nox_ppm``, ``soot_pct`` (the emission head on the plant, true values),
    ``W_eo``, ``W_f`` [kg/s], ``n_e``; ``p_im_kpa``/``p_im_trg_kpa``/``p_im_ref_kpa`` (actual, map target,
    set-point handed to the airpath MPC = the paper's adjusted value under EMPC), the same for
    ``chi_egr``/``chi_trg``/``chi_ref``; ``w_inj_trg_mg`` (target), ``w_inj_ref_mg`` (supervisor),
    ``w_inj_mg`` (injected, after the full-load limit); ``u_egr_cmd``/``u_vgt_cmd`` (commands) and
    ``u_egr_act``/``u_vgt_act`` (positions); per-layer step times [ms] and statuses held on the log grid
    (``supervisor_step_ms``, ``supervisor_status``, ``airpath_step_ms``, ``airpath_status``).
    """
    df = res.to_pandas().reset_index().rename(columns={"t": "time_s"})
    t = df["time_s"].to_numpy()
    for layer in ("supervisor", "airpath"):
        tab = res.layers.get(layer)
        if tab and len(tab["t"]):
            tl = np.asarray(tab["t"], float)
            if "total_ms" in tab:
                df[f"{layer}_step_ms"] = _held(t, tl, tab["total_ms"]).astype(float)
            df[f"{layer}_status"] = _held(t, tl, np.asarray(tab["status"], dtype=object)).astype(str)
            if "target_status" in tab and len(tab["target_status"]) == len(tl):
                df[f"{layer}_target_status"] = _held(t, tl, np.asarray(tab["target_status"], dtype=object)).astype(str)
    return df


def hierarchical_runner(*, emission_head: Any = "fnn", sensors: bool | Any = False,
                        airpath_options: Mapping[str, Any] | None = None, t_start: float | None = None,
                        duration: float | None = None, preview: bool = False, estimator: str | None = None,
                        estimator_options: Mapping[str, Any] | None = None, **loop_options: Any) -> Runner:
    r"""Return the default runner: the paper's hierarchical loop (:func:`lmpc.sim.loop.run_closed_loop`).

    Plant: the engine model every 5 ms with the emission head ``emission_head`` (``"fnn"``: the shipped
    FNN, the paper's "GT-Power + FNN"; ``"em1"``: EM-1) -- :class:`EmissionHead`; the airpath MPC
    (:class:`lmpc.control.airpath.AirpathMPC`, QP variant, OSQP by default; ``airpath_options`` are passed to
    its constructor, a new one per run) every 20 ms; the supervisor every 0.1 s: an EMPC wrapped in
    :class:`LoopSupervisor` (measurement = the head's NOx/soot, map targets passed in), or
    :class:`~lmpc.control.baseline.MapSupervisor` for the baseline.  ``sensors=True`` measures NOx and soot
    through :class:`~lmpc.engine.emissions.SensorDynamics` (NOx sensor, opacimeter) for the EMPC and logs
    ``*_meas`` columns; the metrics always use the true head outputs.  ``estimator="ekf"`` or ``"mhe"`` puts
    an :class:`lmpc.estimation.EstimatorBlock` on the production sensors into the loop (the controllers
    read the estimate; ``estimator_options``: ``seed`` of the sensors, ``x0_error``, ``faults`` and the
    estimator's own options); ``None``/``"none"``: the full plant state (the default).
    """
    from ..control.airpath import default_airpath_preset

    ap_opts = {"variant": "qp", "solver": "osqp", **dict(airpath_options or {})}
    if ap_opts.get("preset") is None:          # recorded in the run manifests
        ap_opts["preset"] = default_airpath_preset()
    est_name = None if estimator in (None, "none") else str(estimator)
    if est_name is not None and est_name not in ("ekf", "mhe"):
        raise ConfigurationError(f"estimator: expected 'none', 'ekf' or 'mhe', got {estimator!r}")
    holder: dict[str, EmissionHead] = {}

    def run(cycle: Any, supervisor: Any, *, progress: bool = False, name: str = "") -> CaseRun:
        from ..control.airpath import make_airpath
        from ..sim.loop import run_closed_loop

        if "head" not in holder:
            holder["head"] = emission_head if isinstance(emission_head, EmissionHead) else EmissionHead(emission_head)
        head = holder["head"]
        head._last_key = None
        maps = getattr(supervisor, "maps", None)
        sens = None
        if sensors is True:
            from ..engine.emissions import NOX_SENSOR, OPACIMETER, SensorDynamics

            sens = SensorDynamics({"nox_ppm": NOX_SENSOR, "soot_pct": OPACIMETER})
        elif sensors:
            sens = sensors
        sup: MapSupervisor | LoopSupervisor
        if isinstance(supervisor, MapSupervisor):
            sup = supervisor
            dt_sup = 0.1
        else:
            dt_sup = float(getattr(getattr(supervisor, "config", None), "dt", 0.1))
            sup = LoopSupervisor(supervisor, head, cycle, maps if maps is not None else MapSupervisor().maps,
                                 dt=dt_sup, t_start=t_start, duration=duration)
        airpath = make_airpath(**ap_opts)
        log_sens = sens          # one set of sensors, in the loop: logged and (for the EMPC) measured
        block = None
        if est_name is not None:
            from ..estimation import EstimatorBlock, ProductionSensors, make_estimator

            eo = dict(estimator_options or {})
            sens_p = ProductionSensors(seed=int(eo.pop("seed", 0)), faults=eo.pop("faults", ()))
            x0_err = eo.pop("x0_error", None)
            if ap_opts.get("params") is not None:       # the engine of the airpath MPC's model ([plant.engine])
                eo.setdefault("params", ap_opts["params"])
            block = EstimatorBlock(make_estimator(est_name, **eo), sens_p, x0_error=x0_err, params=eo.get("params"))
        t0 = time.perf_counter()
        res = run_closed_loop(cycle, airpath, supervisor=sup, emissions=head, sensors=log_sens, estimator=block,
                              supervisor_emissions="sensors" if log_sens is not None else "head",
                              dt_supervisor=dt_sup, t_start=t_start, duration=duration, preview=preview,
                              progress=progress, config={"name": name, "emission_head": repr(head),
                                                         "empc_measurement": "sensors" if sens else "head (FNN)",
                                                         "airpath_options": {k: str(v) for k, v in ap_opts.items()},
                                                         "estimator": est_name or "none (full state)"},
                              **loop_options)
        wall = time.perf_counter() - t0
        stats = {k: s for k in ("supervisor", "airpath", "estimator") if (s := _layer_stats_from_result(res, k)) is not None}
        return CaseRun(cycle=cycle.name, scenario=name, table=run_table(res), stats=stats, result=res, wall_s=wall)

    run.plant = "hierarchical"  # type: ignore[attr-defined]
    return run


def run_case(cycle: Any, scenario: Scenario | str, *, model: Any = None, maps: Any = None,
             runner: Runner | None = None, soot_limit_pct: float | None = None, progress: bool = False,
             **empc_overrides: Any) -> CaseRun:
    """Run one scenario over one cycle and compute its metrics (``soot_limit_pct`` for R; default the scenario's)."""
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    if soot_limit_pct is not None:
        sc = sc.with_soot_limit(soot_limit_pct)
    if maps is None:
        from ..engine.calibration import default_maps

        maps = default_maps()
    if model is None and not sc.is_baseline:
        model = default_rnn()
    sup = make_supervisor(sc, model, maps, **empc_overrides)
    if runner is None:
        runner = hierarchical_runner()
    t0 = time.perf_counter()
    run = runner(cycle, sup, progress=progress, name=f"{cycle.name}/{sc.name}")
    run.wall_s = run.wall_s or time.perf_counter() - t0
    run.scenario = sc.name
    run.metrics = metrics_from_frame(run.table, sc.soot_limit_pct)
    run.config = {"scenario": sc.to_dict(), "empc_overrides": dict(empc_overrides),
                  "empc": None if sc.is_baseline else sup.config.to_dict()}
    return run


# ================================================================================================ the study
@dataclass
class StudyResult:
    """All runs of a study, the soot limit used and the formatted tables."""

    runs: dict[tuple[str, str], CaseRun]
    soot_limit_pct: float
    cycles: list[str]
    tables_text: str = ""
    report_path: Path | None = None
    notes: list[str] = field(default_factory=list)

    def changes(self, cycle: str, scenario: str) -> dict[str, float]:
        """Return the % change of every metric of ``scenario`` against the baseline on ``cycle``."""
        return relative_change(self.runs[(cycle, scenario)].require_metrics(), self.runs[(cycle, "baseline")].require_metrics())


def _fmt(v: float, share: bool = False, digits: int = 3) -> str:
    if v is None or not np.isfinite(v):
        return "n/a"
    if share:
        return f"{v:.{digits - 1}f}%"
    if abs(v) < 0.5 * 10.0 ** (-digits):
        return f"{0:.{digits}f}%"
    arrow = "↓" if v < 0 else "↑"
    return f"{arrow} {abs(v):.{digits}f}%"


def _table(rows: list[list[str]], header: list[str]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def format_tables(study: StudyResult, with_paper: bool = True) -> str:
    """Tables I-IV in the paper's layout (Markdown), ours and -- with ``with_paper`` -- the paper's beside them."""
    out = []
    scen = [s for s in EMPC_SCENARIOS if any((c, s) in study.runs for c in study.cycles)]

    def ours(cycle, s, key, share=False):
        if (cycle, s) not in study.runs:
            return "n/a"
        if key == "soot_above_limit_pct":
            return _fmt(study.runs[(cycle, s)].require_metrics().soot_above_limit_pct, share=True)
        return _fmt(study.changes(cycle, s)[key])

    def paper(cycle, s, key):
        v = PAPER.get(cycle, {}).get(s, {}).get(key)
        if v is None:
            return "–"
        return _fmt(v, share=key == "soot_above_limit_pct")

    if "case-study" in study.cycles:
        rows = [["**w/o EMPC** (baseline)", "reference", "reference"] + (["reference", "reference"] if with_paper else [])]
        for s in scen:
            r = [f"**EMPC-{s}**", ours("case-study", s, "cum_nox_g"), ours("case-study", s, "peak_nox_ppm")]
            if with_paper:
                r += [paper("case-study", s, "cum_nox_g"), paper("case-study", s, "peak_nox_ppm")]
            rows.append(r)
        hdr = ["MPC", "Cumulative NOx", "Peak NOx"] + (["paper: Cumulative NOx", "paper: Peak NOx"] if with_paper else [])
        out.append("**Table I** — NOx, case study (change against the baseline)\n\n" + _table(rows, hdr))
        base_R = _fmt(study.runs[("case-study", "baseline")].require_metrics().soot_above_limit_pct, share=True)
        rows = [["**w/o EMPC** (baseline)", "reference", "reference", base_R]
                + (["reference", "reference", paper("case-study", "baseline", "soot_above_limit_pct")] if with_paper else [])]
        for s in scen:
            r = [f"**EMPC-{s}**"] + [ours("case-study", s, k) for k in ("avg_soot_pct", "peak_soot_pct",
                                                                        "soot_above_limit_pct")]
            if with_paper:
                r += [paper("case-study", s, k) for k in ("avg_soot_pct", "peak_soot_pct", "soot_above_limit_pct")]
            rows.append(r)
        hdr = ["MPC", "Average Soot", "Peak Soot", "R(Soot > lim)"] + (
            ["paper: Average", "paper: Peak", "paper: R"] if with_paper else [])
        out.append("**Table II** — Soot, case study\n\n" + _table(rows, hdr))
    cyc = [c for c in ("ftp", "whtc") if c in study.cycles]
    if cyc:
        lab = "/".join(c.upper() for c in cyc)

        def both(s, key, fn):
            return "/".join(fn(c, s, key) for c in cyc)

        rows = [["**w/o EMPC** (baseline)", "reference", "reference"] + (["reference", "reference"] if with_paper else [])]
        for s in scen:
            r = [f"**EMPC-{s}**", both(s, "cum_nox_g", ours), both(s, "peak_nox_ppm", ours)]
            if with_paper:
                r += [both(s, "cum_nox_g", paper), both(s, "peak_nox_ppm", paper)]
            rows.append(r)
        hdr = ["MPC", f"Cumulative NOx {lab}", f"Peak NOx {lab}"] + (["paper: Cumulative", "paper: Peak"] if with_paper else [])
        out.append(f"**Table III** — NOx over the cycles ({lab})\n\n" + _table(rows, hdr))
        baseR = "/".join(_fmt(study.runs[(c, "baseline")].require_metrics().soot_above_limit_pct, share=True) for c in cyc)
        rows = [["**w/o EMPC** (baseline)", "reference", "reference", baseR]
                + (["reference", "reference", both("baseline", "soot_above_limit_pct", paper)] if with_paper else [])]
        for s in scen:
            r = [f"**EMPC-{s}**"] + [both(s, k, ours) for k in ("avg_soot_pct", "peak_soot_pct", "soot_above_limit_pct")]
            if with_paper:
                r += [both(s, k, paper) for k in ("avg_soot_pct", "peak_soot_pct", "soot_above_limit_pct")]
            rows.append(r)
        hdr = ["MPC", f"Average Soot {lab}", f"Peak Soot {lab}", f"R {lab}"] + (
            ["paper: Average", "paper: Peak", "paper: R"] if with_paper else [])
        out.append(f"**Table IV** — Soot over the cycles ({lab})\n\n" + _table(rows, hdr))
    # fuel (the paper states it in the text)
    rows = []
    for c in study.cycles:
        r = [c] + [(_fmt(study.changes(c, s)["fuel_g"]) if (c, s) in study.runs else "n/a") for s in scen]
        r.append(f"{PAPER_FUEL[c]:+.1f}% (all)" if c in PAPER_FUEL else "–")
        rows.append(r)
    out.append("**Fuel** — total fuel against the baseline\n\n" + _table(rows, ["cycle"] + [f"EMPC-{s}" for s in scen]
                                                                         + ["paper"]))
    return "\n\n".join(out)


#: the spread of the scenarios' EGR shortfalls at load [percentage points] above which the report puts their NOx
#: differences down to the airpath.  One point (chi 0.002 short of chi_adj ~ 0.2) raises the NOx at load by about
#: 1.3 % on the shipped FNN plant and 1.7 % with EM-1 (d ln NOx / d chi_egr, median of
#: :func:`lmpc.studies.diagnostics.nox_egr_sensitivity`: -6.7 and -8.7), so 2 points are about 3 % of it.
EGR_SHORTFALL_FLAG_PP = 2.0


def comparison(study: StudyResult) -> list[str]:
    """Return the paper's qualitative findings checked on our numbers (each a Markdown bullet)."""
    lines = []
    for c in study.cycles:
        have = {s for s in EMPC_SCENARIOS if (c, s) in study.runs}
        ch = {s: study.changes(c, s) for s in have}
        m = {s: study.runs[(c, s)].require_metrics() for s in have | {"baseline"}}
        track = {s: v for s in sorted(have | {"baseline"}) if (v := _egr_tracking(study.runs[(c, s)].table)) is not None}
        short = {s: v[1] for s, v in track.items()}
        if {"A", "B"} <= have:
            a, b = ch["A"]["cum_nox_g"], ch["B"]["cum_nox_g"]
            ok = b < a
            why = ""
            if not ok:
                if {"A", "B"} <= short.keys() and abs(short["B"] - short["A"]) > EGR_SHORTFALL_FLAG_PP:
                    why = (f" The airpath delivered {short['B']:.1f} % less EGR than asked at load in B against "
                           f"{short['A']:.1f} % in A (see the airpath line below): the NOx difference is the airpath's, "
                           "not the EMPC's.")
                else:
                    why = (" The larger NOx weight does not buy a larger cut here; the set-point bands, the airpath's "
                           "reach or the RNN's mismatch to the plant limit it.")
            lines.append(f"- {c}: B cuts cumulative NOx more than A — **{'holds' if ok else 'does not hold'}** "
                         f"(A {a:+.2f} %, B {b:+.2f} %)." + why)
            lines.append(f"- {c}: EMPC reduces NOx against the baseline — A {a:+.2f} %, B {b:+.2f} % — "
                         f"**{'holds' if a < 0 and b < 0 else 'does not hold'}**.")
        for lo, hi in (("A", "C"), ("B", "D")):
            if {lo, hi} <= have:
                dp = m[hi].peak_soot_pct - m[lo].peak_soot_pct
                dR = m[hi].soot_above_limit_pct - m[lo].soot_above_limit_pct
                ok = dp <= 1e-9 and dR <= 1e-9
                lines.append(f"- {c}: the soot limit ({hi} vs {lo}) cuts peak soot and the time above the limit — "
                             f"**{'holds' if ok else 'does not hold' if dp > 0 and dR > 0 else 'partly holds'}** "
                             f"(peak {m[lo].peak_soot_pct:.3f} → {m[hi].peak_soot_pct:.3f} %, R "
                             f"{m[lo].soot_above_limit_pct:.2f} → {m[hi].soot_above_limit_pct:.2f} %).")
        if track:
            lines.append(f"- {c}: airpath tracking at load (w_inj > 50 mg) — EGR shortfall (the χ_egr the set-points "
                         "asked for and the plant did not get, ∫max(χ_adj − χ_egr, 0) dt / ∫χ_adj dt): "
                         + ", ".join(f"{s} {v[1]:.1f} %" for s, v in track.items())
                         + "; time with χ_egr below half its set-point: "
                         + ", ".join(f"{s} {v[0]:.1f} s" for s, v in track.items())
                         + (f". The shortfalls differ by more than {EGR_SHORTFALL_FLAG_PP:g} points: the NOx differences "
                            "are then dominated by the airpath MPC losing the EGR loop, not by the EMPC's set-point moves."
                            if max(short.values()) - min(short.values()) > EGR_SHORTFALL_FLAG_PP else "."))
        if have:
            worst = max(abs(ch[s]["fuel_g"]) for s in have)
            lines.append(f"- {c}: fuel within about 1 % of the baseline — **{'holds' if worst <= 1.0 else 'does not hold'}**"
                         f" (largest change {worst:.2f} %; " + ", ".join(f"{s} {ch[s]['fuel_g']:+.2f} %" for s in sorted(have))
                         + ").")
    return lines


def _egr_tracking(df: Any) -> tuple[float, float] | None:
    r"""Return the airpath's EGR tracking at load (:math:`w_{inj} > 50` mg): seconds and shortfall.

    The seconds with :math:`\chi_{egr} < 0.5\,\chi^{adj}` (the EGR loop lost), and the EGR shortfall
    :math:`100 \int \max(\chi^{adj} - \chi_{egr}, 0)\,dt / \int \chi^{adj}\,dt` [%], the EGR that the
    set-points asked for and the plant did not get.  None when the table lacks the columns.
    """
    if not all(k in df.columns for k in ("chi_egr", "chi_ref", "w_inj_mg", "time_s")) or len(df) < 2:
        return None
    w = hold_weights(np.asarray(df["time_s"], float)) * (np.asarray(df["w_inj_mg"]) > 50.0)
    chi, ref = np.asarray(df["chi_egr"], float), np.asarray(df["chi_ref"], float)
    demand = float(np.sum(w * ref))
    shortfall = 100.0 * float(np.sum(w * np.maximum(ref - chi, 0.0))) / demand if demand > 0 else 0.0
    return float(np.sum(w * (chi < 0.5 * ref))), shortfall


#: a window [s] drawn zoomed in for long cycles (the WHTC motorway ramp)
ZOOM_S = {"whtc": (1200.0, 1320.0)}


def _plots(study: StudyResult, out: Path) -> list[Path]:
    """Draw the study's figures.

    NOx/soot per scenario (each against the baseline), and per EMPC scenario the set-points and fuel (actual,
    map target, adjusted) and the EGR/VGT positions (with the baseline's); long cycles also zoomed.

    Without matplotlib (``pip install matplotlib``) no figure is drawn and a warning is logged.
    """
    try:
        import matplotlib
    except ImportError:
        _log.warning("matplotlib is not installed, figures skipped (pip install matplotlib)")
        return []

    matplotlib.use("Agg")
    from .. import plot

    figs: list[Path] = []
    lim = study.soot_limit_pct

    def save(fig, name):
        p = out / name
        plot.save_figure(fig, p, dpi=100)
        figs.append(p)

    for c in study.cycles:
        windows: list[tuple[str, tuple[float, float] | None]] = [("", None)]
        if c in ZOOM_S and (c, "baseline") in study.runs:
            t = study.runs[(c, "baseline")].table["time_s"]
            z = ZOOM_S[c]
            if t.iloc[0] <= z[0] and t.iloc[-1] >= z[1]:
                windows.append((f"_zoom{z[0]:.0f}-{z[1]:.0f}", z))
        base = study.runs.get((c, "baseline"))
        btab = None if base is None else base.table
        scen = [s for s in EMPC_SCENARIOS if (c, s) in study.runs]
        for suffix, win in windows:
            # NOx and soot, one row per scenario, the baseline in grey
            if scen:
                fig = plot.emissions({s: study.runs[(c, s)].table for s in scen}, btab, soot_limit=lim, window=win,
                                     title=f"{c}: NOx and soot per scenario (grey: w/o EMPC)")
                save(fig, f"{c}_emissions{suffix}.png")
            for s in scen:
                df = study.runs[(c, s)].table
                save(plot.setpoints(df, window=win, title=f"{c}: EMPC-{s} set-points and fuel"),
                     f"{c}_EMPC-{s}_inputs{suffix}.png")
                if "u_egr_cmd" in df.columns or "u_egr_act" in df.columns:
                    fig = plot.actuators(df, btab, label=f"EMPC-{s}", color=plot.SCENARIO_COLORS[s], window=win,
                                         title=f"{c}: EMPC-{s} actuators (airpath MPC)")
                    save(fig, f"{c}_EMPC-{s}_actuators{suffix}.png")
    return figs


def reproduce(out_dir: str | Path = "out/reproduce", *, quick: bool = False, variant: str = "rti",
              solver: str = "osqp", ftp_path: str | Path | None = None, plant: str = "hierarchical",
              model: Any = None, maps: Any = None, cycles: Sequence[str] | None = None,
              scenarios: Sequence[str] = PAPER_SCENARIOS, calibrate_soot_limit: bool = True,
              whtc_window: tuple[float, float] | None = None, progress: bool = True,
              print_fn: Callable[[str], Any] | None = None, figures: bool = True, emission_head: Any = "fnn",
              sensors: bool = False, airpath_options: Mapping[str, Any] | None = None,
              case_study_window: tuple[float, float] | None = None, resume: bool = False,
              estimator: str | None = None) -> StudyResult:
    """Run the study (module docstring) and write ``out_dir``; returns the :class:`StudyResult`.

    Crash consistency: the study works in a sibling folder ``.<out_dir name>.incomplete`` (marked by its
    ``INCOMPLETE.md``); each finished run is written there atomically as it completes (``runs/<cycle>_<scenario>``,
    renamed into place when complete).  ``resume=True`` continues an interrupted study with the same settings
    from its finished runs (their table hashes verified; a run that fails the check is run again).  Tables,
    report and figures are written into the work folder, which then replaces ``out_dir`` (the old folder is
    renamed away first and deleted after), so ``out_dir`` never mixes the runs of one study with the tables
    of another.

    Parameters
    ----------
    plant : {"hierarchical", "surrogate"}
        The paper's loop (:func:`hierarchical_runner`: engine + ``emission_head`` every 5 ms, airpath MPC
        every 20 ms, EMPC / maps every 0.1 s), or the RNN itself (:func:`rnn_surrogate_runner`, EMPC alone).
    emission_head : {"fnn", "em1"} or object
        Emission head of the plant (hierarchical only); default the shipped FNN (paper).
    sensors : bool
        The EMPC measures NOx/soot through sensor dynamics instead of the head's values (lmpc option).
    airpath_options : mapping, optional
        Constructor options of :class:`~lmpc.control.airpath.AirpathMPC` (default QP variant, OSQP).
    estimator : {None, "none", "ekf", "mhe"}
        State estimation from the production sensors (:mod:`lmpc.estimation`) instead of the full plant
        state (hierarchical only).
    print_fn : callable, optional
        Receives the tables (ours, without the paper's columns) and the study's notes as text; ``None``
        (default): nothing is printed, the notes go to the ``lmpc.studies.reproduce`` logger.
    whtc_window, case_study_window : (t0, t1), optional
        Excerpts [s] (``quick`` uses :data:`QUICK_WHTC_S` for the WHTC and the whole case study).
    """
    from ..cycles import default_ftp_path, load_cycle
    from ..io import write_json_atomic, write_text_atomic

    final = Path(out_dir)
    notes: list[str] = []
    if maps is None:
        from ..engine.calibration import default_maps

        maps = default_maps()
    if model is None:
        model = default_rnn()
    if plant not in ("surrogate", "hierarchical"):
        raise ConfigurationError(f"plant must be 'hierarchical' or 'surrogate', got {plant!r}")
    runner = rnn_surrogate_runner(model) if plant == "surrogate" else \
        hierarchical_runner(emission_head=emission_head, sensors=sensors, airpath_options=airpath_options,
                            estimator=estimator)
    if plant == "surrogate" and estimator not in (None, "none"):
        raise ConfigurationError(f"estimator {estimator!r} needs the hierarchical plant (the surrogate has no airpath)")
    # cycles
    names = list(cycles) if cycles is not None else ["case-study", "whtc", "ftp"]
    loaded: dict[str, Any] = {}
    for n in names:
        if n == "ftp":
            fp = Path(ftp_path) if ftp_path else default_ftp_path()
            if not fp.is_file():
                from ..cycles import FTP_HELP

                # the report names no machine path: where to put the table, not where this machine looked
                msg = "FTP skipped: " + FTP_HELP.format(default="$LMPC_HOME/cycles/ftp_hd.csv")
                notes.append(msg)
                (print_fn or _log.info)(msg)
                continue
            loaded["ftp"] = load_cycle("ftp", ftp_path=fp)
        else:
            loaded[n] = load_cycle(n)
    window = whtc_window or (QUICK_WHTC_S if quick else None)
    if window is not None and "whtc" in loaded:
        loaded["whtc"] = loaded["whtc"].excerpt(*window)
        notes.append(f"WHTC excerpt {window[0]:.0f}-{window[1]:.0f} s{' (quick run)' if quick else ''}; "
                     "the soot limit is then derived from this excerpt's baseline.")
    if case_study_window is not None and "case-study" in loaded:
        loaded["case-study"] = loaded["case-study"].excerpt(*case_study_window)
        notes.append(f"Case study excerpt {case_study_window[0]:g}-{case_study_window[1]:g} s.")
    if plant == "hierarchical":
        notes.append(f"Plant: engine model + {'FNN (lmpc/resources/models/fnn)' if emission_head == 'fnn' else emission_head} "
                     "emission head every 5 ms, airpath MPC (QP, "
                     f"{dict(airpath_options or {}).get('solver', 'osqp')}) every 20 ms, supervisor every 0.1 s; the "
                     "EMPC measures NOx and soot as the emission head's outputs" +
                     (" through sensor dynamics." if sensors else " (no sensor lag, as the RNN was trained)."))
    if quick and "ftp" in loaded:
        loaded["ftp"] = loaded["ftp"].excerpt(0.0, QUICK_WHTC_S[1] - QUICK_WHTC_S[0])
    scs = {s: load_scenario(s) for s in scenarios}
    if "baseline" not in scs:
        scs = {"baseline": load_scenario("baseline"), **scs}
    base = scs["baseline"]
    if base.soot_limit_pct is None:
        raise ConfigurationError("reproduce: the baseline scenario sets no soot limit ([limits] soot_limit_pct); "
                                 "the study needs one")
    lim: float = base.soot_limit_pct
    runs: dict[tuple[str, str], CaseRun] = {}
    order = [c for c in ("case-study", "whtc", "ftp") if c in loaded] + [c for c in loaded if c not in
                                                                          ("case-study", "whtc", "ftp")]
    fingerprint = {"quick": quick, "variant": variant, "solver": solver, "plant": plant, "cycles": order,
                   "scenarios": list(scs), "calibrate_soot_limit": calibrate_soot_limit,
                   "whtc_window": list(window) if window else None,
                   "case_study_window": list(case_study_window) if case_study_window else None,
                   "emission_head": str(emission_head), "sensors": bool(sensors),
                   "estimator": str(estimator or "none"),
                   "airpath_options": {k: str(v) for k, v in dict(airpath_options or {}).items()},
                   "cycle_hashes": {c: _cycle_digest(loaded[c]) for c in order}}
    out = _work_folder(final, fingerprint, resume, notes, print_fn)
    runs_dir = out / "runs"

    def run_or_load(c: str, s: str, sc: Any, **kw: Any) -> CaseRun:
        got = _load_finished(runs_dir / f"{c}_{s}") if resume else None
        if got is not None:
            return got
        r = run_case(loaded[c], sc, model=model, maps=maps, runner=runner, **kw)
        _save_run_atomic(r, runs_dir / f"{c}_{s}")
        return r

    for c in order:
        runs[(c, "baseline")] = run_or_load(c, "baseline", base, progress=progress)
    if calibrate_soot_limit and base.soot_limit_exceedance and ("whtc", "baseline") in runs:
        df = runs[("whtc", "baseline")].table
        lim_d = _time_quantile(np.asarray(df["time_s"]), np.asarray(df["soot_pct"]), 1.0 - base.soot_limit_exceedance)
        if not (np.isfinite(lim_d) and lim_d > 0):
            notes.append(f"Soot limit: the WHTC baseline gives no usable quantile ({lim_d}); the shipped value "
                         f"{base.soot_limit_pct} % is used.")
        lim = lim_d if np.isfinite(lim_d) and lim_d > 0 else lim
    if calibrate_soot_limit and base.soot_limit_exceedance and ("whtc", "baseline") in runs and lim != base.soot_limit_pct:
        notes.append(f"Soot limit re-derived from the WHTC baseline: {lim:.4f} % (its {100 * (1 - base.soot_limit_exceedance):.2f} % "
                     f"time-quantile; the shipped value is {base.soot_limit_pct} %).")
    for c in order:
        runs[(c, "baseline")].metrics = metrics_from_frame(runs[(c, "baseline")].table, lim)
        runs[(c, "baseline")].save(runs_dir / f"{c}_baseline")      # its case.json with the final limit
    total = len(order) * sum(1 for s in scs if s != "baseline")
    from tqdm.auto import tqdm

    bar = tqdm(total=total, disable=not progress, desc="EMPC runs")
    for c in order:
        for s, sc in scs.items():
            if s == "baseline":
                continue
            bar.set_postfix_str(f"{c}/{s}")
            r = run_or_load(c, s, sc.with_soot_limit(lim), variant=variant, solver=solver, progress=False)
            r.metrics = metrics_from_frame(r.table, lim)
            runs[(c, s)] = r
            bar.update(1)
    bar.close()
    study = StudyResult(runs=runs, soot_limit_pct=float(lim), cycles=order, notes=notes)
    study.tables_text = format_tables(study)
    if print_fn:
        print_fn(format_tables(study, with_paper=False))
    # outputs (the runs are already saved, one by one as they finished)
    figs = _plots(study, out) if figures else []
    tables_json = {f"{c}/{s}": {"metrics": r.require_metrics().to_dict(),
                                "change_pct": None if s == "baseline" else study.changes(c, s),
                                "stats": {k: v.to_dict() for k, v in r.stats.items()}, "wall_s": r.wall_s}
                   for (c, s), r in runs.items()}
    write_json_atomic(out / "tables.json", {"soot_limit_pct": study.soot_limit_pct, "variant": variant,
                                            "solver": solver, "plant": plant, "quick": quick, "runs": tables_json,
                                            "paper": PAPER, "notes": notes})
    write_text_atomic(out / "report.md", _report(study, figs, out, variant, solver, plant, quick))
    _replace_folder(out, final)
    study.report_path = final / "report.md"
    return study


# ================================================================================================ crash consistency
_INCOMPLETE = "INCOMPLETE.md"


def _cycle_digest(cycle: Any) -> str:
    import hashlib

    h = hashlib.sha256()
    for a in (cycle.time, cycle.n_e, cycle.w_inj_trg):
        h.update(np.ascontiguousarray(a, dtype=float).tobytes())
    return h.hexdigest()[:16]


def _work_folder(final: Path, fingerprint: dict[str, Any], resume: bool, notes: list[str],
                 print_fn: Callable[[str], Any] | None) -> Path:
    """Return the study's work folder next to ``final`` (fresh, or the unfinished one with the same settings)."""
    import shutil

    from ..io import write_json_atomic, write_text_atomic

    work = final.parent / f".{final.name}.incomplete"
    prog = work / "progress.json"
    if resume and prog.is_file():
        try:
            old = json.loads(prog.read_text())
        except (OSError, ValueError):
            old = None
        if old != json.loads(json.dumps(fingerprint)):
            diff = sorted(k for k in set(fingerprint) | set(old or {}) if (old or {}).get(k) !=
                          json.loads(json.dumps(fingerprint)).get(k))
            raise ConfigurationError(f"--resume: the unfinished study in {work} was started with other settings "
                                     f"(differing: {diff}); rerun without --resume to start afresh")
        n = len([p for p in (work / "runs").glob("*") if not p.name.startswith(".")]) if (work / "runs").is_dir() else 0
        notes.append(f"Resumed an interrupted study ({n} finished run(s) reused, table hashes verified).")
        (print_fn or _log.info)(f"resuming {work}: {n} finished run(s)")
        return work
    if resume:
        (print_fn or _log.info)(f"--resume: no unfinished study at {work}; starting afresh")
    if work.exists():
        shutil.rmtree(work)
    (work / "runs").mkdir(parents=True)
    write_text_atomic(work / _INCOMPLETE, f"This folder is an unfinished `lmpc reproduce` into `{final}`: the runs in "
                      "`runs/` are complete, tables, report and figures are not written yet. Continue with "
                      "`lmpc reproduce --resume` (same options).\n")
    write_json_atomic(prog, fingerprint)
    return work


def _save_run_atomic(run: CaseRun, path: Path) -> None:
    """Write a finished run into a temporary sibling folder and rename it to ``path`` (complete or absent)."""
    import shutil
    import tempfile

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        run.save(tmp)
        if path.exists():
            shutil.rmtree(path)
        os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _load_finished(path: Path) -> CaseRun | None:
    """Return a finished run saved by :func:`_save_run_atomic`, its table hash verified; None when absent or damaged."""
    from ..io import sha256_file

    try:
        case = json.loads((path / "case.json").read_text())
        if sha256_file(path / "table.parquet") != case["files"]["table.parquet"]:
            return None
        return CaseRun.load(path)
    except Exception:        # absent, truncated or foreign: run it again
        return None


def _replace_folder(work: Path, final: Path) -> None:
    """Move ``work`` to ``final`` (the old ``final`` renamed away first, then deleted); drop the INCOMPLETE marker."""
    import shutil

    (work / _INCOMPLETE).unlink(missing_ok=True)
    (work / "progress.json").unlink(missing_ok=True)
    old = None
    if final.exists():
        old = final.parent / f".{final.name}.old-{os.getpid()}"
        if old.exists():
            shutil.rmtree(old)
        os.replace(final, old)
    os.replace(work, final)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _report(study: StudyResult, figs: list[Path], out: Path, variant: str, solver: str, plant: str, quick: bool) -> str:
    lines = ["# lmpc reproduce — Zhang et al. (ACC 2024) §IV on lmpc's plant", "",
             f"Variant `{variant}`, QP backend `{solver}`, plant `{plant}`{' (quick run)' if quick else ''}; "
             f"Soot limit {study.soot_limit_pct:.4f} %.", ""]
    if plant == "surrogate":
        lines += ["> **Surrogate plant**: the loop is closed around the RNN itself (perfect airpath). These numbers "
                  "show the EMPC on its own prediction model, not the paper's hierarchical loop.", ""]
    lines += [*(f"- {n}" for n in study.notes), "", "## Tables (ours beside the paper's)", "", study.tables_text, "",
              "## Comparison with the paper", "", *comparison(study), "",
              "## Compute per layer", "", "| run | layer | p50 ms | p99 ms | max ms | statuses | fallbacks |",
              "|---|---|---|---|---|---|---|"]
    for (c, s), r in study.runs.items():
        for layer, st in r.stats.items():
            lines.append(f"| {c}/{s} | {layer} | {st.step_ms_p50:.3f} | {st.step_ms_p99:.3f} | {st.step_ms_max:.3f} | "
                         f"{json.dumps(st.statuses)} | {json.dumps(st.fallbacks)} |")
    lines += ["", "Wall time per run (whole loop; real-time factor = simulated time / wall time):", "",
              "| run | simulated s | wall s | real-time factor |", "|---|---|---|---|"]
    for (c, s), r in study.runs.items():
        dur = r.metrics.duration_s if r.metrics is not None else float("nan")
        lines.append(f"| {c}/{s} | {dur:.1f} | {r.wall_s:.1f} | {dur / r.wall_s if r.wall_s else float('nan'):.1f}x |")
    lines += ["", "## Figures", ""]
    lines += [f"![{p.stem}]({p.relative_to(out)})" for p in figs]
    lines += ["", "Runs (Parquet + JSON manifest): `runs/`; all numbers: `tables.json`.", ""]
    return "\n".join(lines)


def _time_quantile(t: np.ndarray, y: np.ndarray, q: float) -> float:
    """Return the value below which ``y`` stays a share ``q`` of the time (sample-and-hold weights)."""
    w = hold_weights(t)
    order = np.argsort(y)
    cw = np.cumsum(w[order]) / w.sum()
    i = int(np.searchsorted(cw, q, side="left"))
    return float(y[order][min(i, y.size - 1)])


#: the heading of the section :func:`lmpc.case.record_study` appends to a study's ``report.md`` (the assumptions,
#: notes and resolved case); :func:`report_from_runs` keeps that section when it rebuilds the report
ASSUMPTIONS_HEADING = "\n## Assumptions\n"


def report_from_runs(out_dir: str | Path = "out/reproduce", *, figures: bool = True) -> StudyResult:
    """Rebuild tables, figures and ``report.md`` of a finished study from its saved runs (no simulation).

    The section that :func:`lmpc.case.record_study` appended to the old ``report.md`` (assumptions, notes,
    resolved case) is kept.
    """
    from ..io import write_text_atomic

    out = Path(out_dir)
    meta = json.loads((out / "tables.json").read_text())
    runs: dict[tuple[str, str], CaseRun] = {}
    for key in meta["runs"]:
        c, s = key.split("/")
        runs[(c, s)] = CaseRun.load(out / "runs" / f"{c}_{s}")
        runs[(c, s)].cycle, runs[(c, s)].scenario = c, s
    cycles = [c for c in ("case-study", "whtc", "ftp") if any(k[0] == c for k in runs)]
    study = StudyResult(runs=runs, soot_limit_pct=float(meta["soot_limit_pct"]), cycles=cycles, notes=meta["notes"])
    study.tables_text = format_tables(study)
    figs = _plots(study, out) if figures else sorted(out.glob("*.png"))
    text = _report(study, figs, out, meta["variant"], meta["solver"], meta["plant"], meta["quick"])
    rep = out / "report.md"
    _, heading, recorded = rep.read_text().partition(ASSUMPTIONS_HEADING) if rep.is_file() else ("", "", "")
    if heading:
        text = text.rstrip("\n") + "\n" + heading + recorded
    study.report_path = write_text_atomic(rep, text)
    return study
