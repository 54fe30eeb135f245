r"""The result of a closed-loop run: time-major labelled arrays, per-layer records, save/load.

A :class:`SimulationResult` holds

* ``t`` (T,) and ``signals[name]`` (T,) at the logging rate (plant signals, emissions, references,
  actuator commands);
* ``layers[name]`` - one table per control layer (``"airpath"``, ``"supervisor"``) at that layer's rate:
  ``t``, ``total_ms`` (and ``linearize_ms``, ``update_ms``, ``solve_ms``, ... when the layer reports
  them), ``status``, ``iterations``, ``fallback`` and layer-specific columns;
* ``events`` - a list of dicts (time, layer, what happened), e.g. a non-finite controller output;
* ``config`` - the configuration of the run, the package versions and content hashes; a real-time run
  (:func:`lmpc.sim.realtime.run_realtime`) adds ``config["realtime"]`` (deadline misses, latency, jitter,
  CPU use per task; :attr:`SimulationResult.realtime`, :meth:`SimulationResult.timing_table`) and the
  per-tick table ``layers["plant"]``.

``save(dir)`` writes ``signals.parquet``, ``layer_<name>.parquet`` and ``manifest.json`` (config,
versions, events and the SHA-256 of every Parquet file) atomically; :meth:`SimulationResult.load` reads
them back and checks the hashes.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigurationError, ModelLoadError

__all__ = ["SimulationResult", "FORMAT_VERSION"]

FORMAT_VERSION = 1


def finite_percentile(a: Any, q: float) -> float:
    """The ``q``-th percentile of the finite entries of ``a`` (NaN when there are none)."""
    a = np.asarray(a, dtype=float)
    a = a[np.isfinite(a)]
    return float(np.percentile(a, q)) if a.size else float("nan")


@dataclass
class SimulationResult:
    """A closed-loop run (see the module docstring)."""

    t: np.ndarray
    signals: dict[str, np.ndarray]
    layers: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    events: list[dict[str, Any]] = field(default_factory=list)
    config: dict[str, Any] = field(default_factory=dict)

    def __getitem__(self, name: str) -> np.ndarray:
        try:
            return self.signals[name]
        except KeyError:
            raise KeyError(f"no signal {name!r}; signals: {sorted(self.signals)}") from None

    def __contains__(self, name: str) -> bool:
        return name in self.signals

    @property
    def names(self) -> list[str]:
        return list(self.signals)

    def to_pandas(self, layer: str | None = None):
        """The signals (or one layer's table) as a DataFrame indexed by time ``t`` [s]."""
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
    def save(self, directory: str | Path) -> Path:
        """Write Parquet tables and ``manifest.json`` into ``directory`` (atomic per file)."""
        from ..io import package_versions, sha256_file, write_atomic, write_json_atomic

        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        files: dict[str, str] = {}

        def put(name: str, df) -> None:
            write_atomic(d / name, lambda p: df.to_parquet(p, engine="pyarrow"))
            files[name] = sha256_file(d / name)

        put("signals.parquet", self.to_pandas())
        for layer in self.layers:
            put(f"layer_{layer}.parquet", self.to_pandas(layer))
        manifest = {"format": "lmpc.sim.SimulationResult", "format_version": FORMAT_VERSION,
                    "config": self.config, "versions": package_versions(), "files": files,
                    "layers": sorted(self.layers), "events": self.events}
        write_json_atomic(d / "manifest.json", manifest)
        return d

    @classmethod
    def load(cls, directory: str | Path, *, verify: bool = True) -> SimulationResult:
        """Read a run written by :meth:`save` (checks the file hashes unless ``verify=False``)."""
        import pandas as pd

        from ..io import sha256_file

        d = Path(directory)
        mpath = d / "manifest.json"
        if not mpath.exists():
            raise ModelLoadError(f"{mpath} not found: not a saved SimulationResult")
        manifest = json.loads(mpath.read_text())
        if manifest.get("format") != "lmpc.sim.SimulationResult":
            raise ModelLoadError(f"{mpath}: format {manifest.get('format')!r}, expected 'lmpc.sim.SimulationResult'")
        if verify:
            for name, h in manifest["files"].items():
                if sha256_file(d / name) != h:
                    raise ModelLoadError(f"{d / name}: content hash does not match the manifest")
        df = pd.read_parquet(d / "signals.parquet")
        signals = {c: df[c].to_numpy() for c in df.columns}
        layers = {}
        for layer in manifest.get("layers", []):
            tab = pd.read_parquet(d / f"layer_{layer}.parquet")
            cols = {"t": tab.index.to_numpy()}
            cols.update({c: tab[c].to_numpy() for c in tab.columns})
            layers[layer] = cols
        return cls(t=df.index.to_numpy(), signals=signals, layers=layers, events=manifest.get("events", []),
                   config=manifest.get("config", {}))
