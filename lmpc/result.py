r"""The one result type of a simulation: time-major labelled signals with units, layer tables, save/load.

A :class:`SimulationResult` holds

* ``t`` (T,) and ``signals[name]`` (T,) (plant signals, emissions, references, actuator commands), each
  name from the vocabulary of :mod:`lmpc.signals` and its unit in ``units[name]``;
* optionally ``x`` (T, nx) states and ``u`` (T, nu) inputs of the simulated model, their names in
  ``config["state_names"]`` / ``config["input_names"]`` (the open-loop plant simulation
  :func:`lmpc.engine.plant.simulate` fills them; ``result["p_im"]`` reads a signal or else a state);
* ``layers[name]`` - one table per control layer (``"airpath"``, ``"supervisor"``, ``"estimator"``) at that
  layer's rate: ``t``, ``total_ms`` (and ``linearize_ms``, ``update_ms``, ``solve_ms``, ... when the layer
  reports them), ``status``, ``iterations``, ``fallback`` and layer-specific columns;
* ``events`` - a list of dicts (time, layer, what happened), e.g. a non-finite controller output;
* ``config`` - the configuration of the run (for the plant simulation: integrator, step, delays, wall
  time); a real-time run (:func:`lmpc.sim.realtime.run_realtime`) adds ``config["realtime"]`` (deadline
  misses, latency, jitter, CPU use per task; :attr:`SimulationResult.realtime`,
  :meth:`SimulationResult.timing_table`) and the per-tick table ``layers["plant"]``.

Produced by :func:`lmpc.engine.plant.simulate` and :func:`lmpc.engine.reference.simulate_reference` (the
open plant), :func:`lmpc.sim.loop.run_closed_loop` (the closed loop) and
:func:`lmpc.sim.realtime.run_realtime` (the same loop on the wall clock).

``save(dir)`` writes ``signals.parquet``, ``layer_<name>.parquet`` (and ``states.parquet`` /
``inputs.parquet`` when there are states / inputs) and ``manifest.json`` (config, units, versions, events and
the SHA-256 of every Parquet file) atomically; :meth:`SimulationResult.load` reads them back, checks the
hashes and brings the signal names of runs saved by earlier versions (format 1) to the vocabulary's names
(:func:`lmpc.signals.canonical`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ConfigurationError, ModelLoadError
from .signals import canonical, canonical_names, lookup

__all__ = ["SimulationResult", "Signals", "FORMAT_VERSION", "FORMAT", "finite_percentile"]

#: version of the saved layout (1: before the signal vocabulary; its names are mapped at load)
FORMAT_VERSION = 2
#: the manifest's ``format`` (runs saved before the move from ``lmpc.sim`` say ``lmpc.sim.SimulationResult``)
FORMAT = "lmpc.SimulationResult"
_FORMATS = (FORMAT, "lmpc.sim.SimulationResult")


def finite_percentile(a: Any, q: float) -> float:
    """Return the ``q``-th percentile of the finite entries of ``a`` (NaN when there are none)."""
    a = np.asarray(a, dtype=float)
    a = a[np.isfinite(a)]
    return float(np.percentile(a, q)) if a.size else float("nan")


class Signals(dict):
    """``name -> (T,) array``; an older spelling of a name (:data:`lmpc.signals.ALIASES`) reads the signal too."""

    def __missing__(self, name: str) -> np.ndarray:
        c = canonical(name)
        if c != name and dict.__contains__(self, c):
            return dict.__getitem__(self, c)
        raise KeyError(name)

    def __contains__(self, name: object) -> bool:
        return dict.__contains__(self, name) or (isinstance(name, str) and dict.__contains__(self, canonical(name)))

    def get(self, name: str, default: Any = None) -> Any:
        """Return the signal ``name`` (or an older spelling of it), else ``default``."""
        return self[name] if name in self else default


@dataclass
class SimulationResult:
    """A simulation run with units (see the module docstring).

    Parameters
    ----------
    t : (T,) array
        Times [s].
    signals : dict of name -> (T,) array
        Kept as a :class:`Signals` dict (older spellings of a name read the signal too).
    layers : dict of layer -> table, optional
    events : list of dict, optional
    config : dict, optional
    units : dict of name -> unit, optional
        Units of signals the vocabulary does not know (those it knows are filled in; a given unit that
        contradicts the vocabulary raises :class:`~lmpc.errors.ConfigurationError`).
    x, u : (T, nx), (T, nu) arrays, optional
        States and inputs of the simulated model (names in ``config["state_names"]``, ``config["input_names"]``).
    """

    t: np.ndarray
    signals: dict[str, np.ndarray]
    layers: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    events: list[dict[str, Any]] = field(default_factory=list)
    config: dict[str, Any] = field(default_factory=dict)
    units: dict[str, str] = field(default_factory=dict)
    x: np.ndarray | None = None
    u: np.ndarray | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.signals, Signals):
            self.signals = Signals(self.signals)
        given = dict(self.units)
        units: dict[str, str] = {}
        for name in self.signals:
            s = lookup(name)
            if s is not None:
                if name in given and given[name] != s.unit:
                    raise ConfigurationError(f"units[{name!r}] = {given[name]!r}, but the signal vocabulary says "
                                             f"{s.unit!r} (lmpc.signals)")
                units[name] = s.unit
            else:
                units[name] = given.get(name, "")
        self.units = units

    def __getitem__(self, name: str) -> np.ndarray:
        sig = self.signals
        if name in sig:
            return sig[name]
        c = canonical(name)
        if c in sig:
            return sig[c]
        if self.x is not None:
            states = list(self.config.get("state_names", ()))
            if name in states:
                return self.x[:, states.index(name)]
        raise KeyError(f"no signal {name!r}; signals: {sorted(sig)}")

    def __contains__(self, name: str) -> bool:
        return name in self.signals or canonical(name) in self.signals or (
            self.x is not None and name in self.config.get("state_names", ()))

    @classmethod
    def from_closed_loop(cls, run: Any, *, state_names: Any = None, input_names: Any = None,
                         units: dict[str, str] | None = None) -> SimulationResult:
        """Return the result of a closed loop of any model, :func:`lmpc.simulate`'s :class:`~lmpc.mpc.ClosedLoop`.

        Signals: the states under ``state_names`` (default ``x0, x1, ...``) and the applied inputs under
        ``input_names`` (``u0, ...``; the input applied from each time on, NaN at the last time); ``units`` for
        the names the vocabulary does not know.  The controller's per-step records (status, fallback,
        iterations, phase timings in ms) form the layer table ``"controller"``.

        Raises
        ------
        DimensionError
            A name list of the wrong length, or a name used twice.
        """
        from .errors import DimensionError

        x, u, t = np.asarray(run.x, dtype=float), np.asarray(run.u, dtype=float), np.asarray(run.t, dtype=float)
        sn = [f"x{j}" for j in range(x.shape[1])] if state_names is None else [str(n) for n in state_names]
        un = [f"u{j}" for j in range(u.shape[1])] if input_names is None else [str(n) for n in input_names]
        if len(sn) != x.shape[1] or len(un) != u.shape[1]:
            raise DimensionError(f"state_names/input_names: expected {x.shape[1]} and {u.shape[1]} names, got "
                                 f"{len(sn)} and {len(un)}")
        if len(set(sn) | set(un)) != len(sn) + len(un):
            raise DimensionError(f"state_names/input_names: a name is used twice ({sn + un})")
        U = np.vstack([u, np.full((1, u.shape[1]), np.nan)])
        sig = {n: x[:, j].copy() for j, n in enumerate(sn)}
        sig.update({n: U[:, j].copy() for j, n in enumerate(un)})
        tab: dict[str, np.ndarray] = {"t": t[:-1], "status": np.asarray([str(v) for v in run.status], dtype=object),
                                      "fallback": np.asarray([f or "" for f in run.fallbacks], dtype=object),
                                      "iterations": np.asarray(run.iterations)}
        for ph, v in (getattr(run, "timings", None) or {}).items():
            tab[f"{ph}_ms"] = 1e3 * np.asarray(v, dtype=float)
        return cls(t=t, signals=sig, layers={"controller": tab}, units=dict(units or {}), x=x, u=U,
                   config={"source": "lmpc.simulate", "state_names": sn, "input_names": un})

    @property
    def names(self) -> list[str]:
        """The signal names."""
        return list(self.signals)

    @property
    def y(self) -> dict[str, np.ndarray]:
        """The signals (the plant outputs of an open-loop plant simulation)."""
        return self.signals

    @property
    def info(self) -> dict[str, Any]:
        """The configuration (the plant simulation's integrator, step, delays and wall time)."""
        return self.config

    def unit(self, name: str) -> str:
        """Return the unit of signal ``name`` (``""`` when neither the vocabulary nor the run gave one)."""
        if name in self.units:
            return self.units[name]
        c = canonical(name)
        if c in self.units:
            return self.units[c]
        raise KeyError(f"no signal {name!r}; signals: {sorted(self.signals)}")

    def to_pandas(self, layer: str | None = None):
        """Return the signals (or one layer's table) as a DataFrame indexed by time ``t`` [s]."""
        import pandas as pd

        if layer is None:
            return pd.DataFrame(self.signals, index=pd.Index(self.t, name="t"))
        if layer not in self.layers:
            raise ConfigurationError(f"no layer {layer!r}; layers: {sorted(self.layers)}")
        tab = dict(self.layers[layer])
        t = tab.pop("t")
        return pd.DataFrame(tab, index=pd.Index(t, name="t"))

    def layer_stats(self, layer: str) -> dict[str, Any]:
        """Step-time percentiles [ms], status counts, fallback count and iteration median of a layer."""
        tab = self.layers[layer]
        out: dict[str, Any] = {"steps": int(len(tab["t"]))}
        for k in [c for c in tab if c.endswith("_ms")]:
            out[f"{k[:-3]}_ms_p50"] = finite_percentile(tab[k], 50)
            out[f"{k[:-3]}_ms_p99"] = finite_percentile(tab[k], 99)
        out["total_ms_max"] = float(np.nanmax(tab["total_ms"])) if len(tab["t"]) else float("nan")
        st = np.asarray(tab.get("status", []), dtype=object)
        out["statuses"] = {str(s): int(np.sum(st == s)) for s in sorted(set(st.tolist()))}
        fb = np.asarray(tab.get("fallback", []), dtype=object)
        out["fallbacks"] = int(np.sum(fb != ""))
        if "iterations" in tab:
            out["iterations_p50"] = finite_percentile(tab["iterations"], 50)
        return out

    @property
    def realtime(self) -> dict[str, Any] | None:
        """The real-time report of :func:`lmpc.sim.realtime.run_realtime` (None for a simulated-time run)."""
        return self.config.get("realtime")

    def timing_table(self) -> list[dict[str, Any]]:
        """Per-task rows of a real-time run (``task``, ``deadline_misses``, ``latency_ms_p50``, ...).

        Raises
        ------
        ConfigurationError
            If the run was not a real-time run.
        """
        rt = self.realtime
        if not rt:
            raise ConfigurationError("not a real-time run: no config['realtime'] (use lmpc.sim.realtime.run_realtime)")
        return [dict(rt["tasks"][k]) for k in rt["tasks"]]

    # ------------------------------------------------------------------ persistence
    def _matrix_frame(self, a: np.ndarray, key: str, what: str):
        import pandas as pd

        cols = list(self.config.get(key, ()))
        if len(cols) != a.shape[1]:
            cols = [f"{what}{j}" for j in range(a.shape[1])]
        return pd.DataFrame(np.asarray(a, dtype=float), columns=cols, index=pd.Index(self.t, name="t"))

    def save(self, directory: str | Path) -> Path:
        """Write Parquet tables and ``manifest.json`` into ``directory`` (atomic per file)."""
        from .io import package_versions, sha256_file, write_atomic, write_json_atomic

        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        files: dict[str, str] = {}

        def put(name: str, df) -> None:
            write_atomic(d / name, lambda p: df.to_parquet(p, engine="pyarrow"))
            files[name] = sha256_file(d / name)

        put("signals.parquet", self.to_pandas())
        for layer in self.layers:
            put(f"layer_{layer}.parquet", self.to_pandas(layer))
        if self.x is not None:
            put("states.parquet", self._matrix_frame(self.x, "state_names", "x"))
        if self.u is not None:
            put("inputs.parquet", self._matrix_frame(self.u, "input_names", "u"))
        manifest = {"format": FORMAT, "format_version": FORMAT_VERSION,
                    "config": self.config, "units": self.units, "versions": package_versions(), "files": files,
                    "layers": sorted(self.layers), "events": self.events}
        write_json_atomic(d / "manifest.json", manifest)
        return d

    @classmethod
    def load(cls, directory: str | Path, *, verify: bool = True) -> SimulationResult:
        """Read a run written by :meth:`save` (checks the file hashes unless ``verify=False``).

        Runs saved by earlier versions (format 1, ``lmpc.sim.SimulationResult``) load with their signal
        names brought to the vocabulary (e.g. ``w_inj_cmd`` -> ``w_inj_mg``).

        Raises
        ------
        ModelLoadError
            No manifest, another format, a newer format version, a missing file or a hash mismatch.
        """
        import pandas as pd

        from .io import sha256_file

        d = Path(directory)
        mpath = d / "manifest.json"
        if not mpath.exists():
            raise ModelLoadError(f"{mpath} not found: not a saved SimulationResult")
        try:
            manifest = json.loads(mpath.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ModelLoadError(f"{mpath}: not a readable JSON manifest ({e})") from None
        if manifest.get("format") not in _FORMATS:
            raise ModelLoadError(f"{mpath}: format {manifest.get('format')!r}, expected {FORMAT!r}")
        ver = manifest.get("format_version", 1)
        if not isinstance(ver, int) or ver > FORMAT_VERSION:
            raise ModelLoadError(f"{mpath}: format_version {ver!r}; this lmpc reads versions 1..{FORMAT_VERSION} "
                                 "(saved by a newer lmpc?)")
        for name, h in manifest.get("files", {}).items():
            if not (d / name).is_file():
                raise ModelLoadError(f"{d / name}: listed in the manifest but missing")
            if verify and sha256_file(d / name) != h:
                raise ModelLoadError(f"{d / name}: content hash does not match the manifest")
        df = pd.read_parquet(d / "signals.parquet")
        signals = {c: df[c].to_numpy() for c in df.columns}
        ren = canonical_names(signals)
        signals = {ren.get(k, k): v for k, v in signals.items()}
        units = {ren.get(k, k): u for k, u in (manifest.get("units") or {}).items()}
        units = {k: u for k, u in units.items() if lookup(k) is None}     # the vocabulary fills the rest
        layers = {}
        for layer in manifest.get("layers", []):
            tab = pd.read_parquet(d / f"layer_{layer}.parquet")
            cols = {"t": tab.index.to_numpy()}
            cols.update({c: tab[c].to_numpy() for c in tab.columns})
            layers[layer] = cols
        x = pd.read_parquet(d / "states.parquet").to_numpy() if (d / "states.parquet").is_file() else None
        u = pd.read_parquet(d / "inputs.parquet").to_numpy() if (d / "inputs.parquet").is_file() else None
        return cls(t=df.index.to_numpy(), signals=signals, layers=layers, events=manifest.get("events", []),
                   config=manifest.get("config", {}), units=units, x=x, u=u)
