"""The generated dyno data set: the steady-state and transient sets, merged with the paper's rule.

:func:`generate_dyno` runs :func:`lmpc.data.generate.steady.generate_steady` and
:func:`lmpc.data.generate.transient.generate_transient` with one seed, merges them
(:func:`lmpc.data.merge.merge_dyno`) and records a manifest (seed, configuration, frame hashes, versions,
the ASSUMED labels); :meth:`DynoDataSet.save` writes the tables, the soot histogram and the manifest.
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..merge import SOOT_MAX_STEADY, MergeInfo, merge_dyno, plot_soot_histogram
from .common import ASSUMPTIONS, NoiseModel, default_calibration, frame_hash
from .steady import SteadyConfig, generate_steady
from .transient import TransientConfig, generate_transient

__all__ = ["DynoConfig", "DynoDataSet", "generate_dyno"]


@dataclass
class DynoConfig:
    """Everything :func:`generate_dyno` needs; ``DynoConfig.tiny()`` for tests."""

    seed: int = 0
    steady: SteadyConfig = field(default_factory=SteadyConfig)
    transient: TransientConfig = field(default_factory=TransientConfig)
    noise: NoiseModel = field(default_factory=NoiseModel)
    soot_max_steady: float | None = SOOT_MAX_STEADY
    progress: bool = True

    @classmethod
    def tiny(cls, **kw) -> DynoConfig:
        """Return a small, fast set: 30 steady points and 60 s of transient data (601 samples)."""
        base: dict[str, Any] = dict(steady=SteadyConfig(n_points=30, smoke_candidates=3),
                    transient=TransientConfig(duration_s=60.0), progress=False)
        base.update(kw)
        return cls(**base)

    def to_dict(self) -> dict[str, Any]:
        """Return the configuration as nested plain dicts (for the manifest)."""
        return asdict(self)


@dataclass
class DynoDataSet:
    """The generated steady-state and transient sets, the merged FNN training table and the manifest."""

    steady: Any
    transient: Any
    merged: Any
    merge_info: MergeInfo
    manifest: dict[str, Any]

    def save(self, directory: str | os.PathLike, *, csv: bool = False, figure: bool = True) -> Path:
        """Write the tables, the soot histogram and the manifest into ``directory``; return it.

        ``steady``, ``transient`` and ``dyno`` (merged) as Parquet (and CSV), the soot histogram and
        ``manifest.json`` (seed, configuration, sha256 of every file, versions, ASSUMED labels).
        """
        from ...io import sha256_file, write_json_atomic
        from ..schema import save_dyno

        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        files: dict[str, str] = {}
        for name, df in (("steady", self.steady), ("transient", self.transient), ("dyno", self.merged)):
            for ext in (("parquet", "csv") if csv else ("parquet",)):
                p = save_dyno(df, d / f"{name}.{ext}", require="fnn")
                files[p.name] = sha256_file(p)
        if figure:
            p = plot_soot_histogram(self.steady, self.transient, d / "soot_histogram.png",
                                    self.merge_info.soot_max_steady)
            files[p.name] = sha256_file(p)
        man = dict(self.manifest)
        man["files"] = files
        write_json_atomic(d / "manifest.json", man)
        return d


def generate_dyno(config: DynoConfig | None = None, *, maps=None, envelope=None) -> DynoDataSet:
    """Generate both dyno sets and merge them with the paper's rule (see the module docstring)."""
    from ...io import package_versions

    cfg = config or DynoConfig()
    maps, envelope = default_calibration(maps, envelope)
    t0 = time.perf_counter()
    steady = generate_steady(cfg.steady, cfg.seed, maps=maps, envelope=envelope, noise=cfg.noise,
                             progress=cfg.progress)
    t1 = time.perf_counter()
    transient = generate_transient(cfg.transient, cfg.seed, maps=maps, envelope=envelope, noise=cfg.noise,
                                   progress=cfg.progress)
    t2 = time.perf_counter()
    merged, info = merge_dyno(steady, transient, cfg.soot_max_steady)
    s = steady["soot_pct"].to_numpy()
    tr = transient["soot_pct"].to_numpy()
    manifest = {
        "format": "lmpc-dyno-dataset",
        "format_version": 1,
        "generated": True,
        "assumptions": list(ASSUMPTIONS),
        "label": "GENERATED / ASSUMED: synthetic dynamometer data from the open plant with EM-1 emissions",
        "seed": cfg.seed,
        "config": cfg.to_dict(),
        "rows": {"steady": len(steady), "transient": len(transient), "merged": len(merged)},
        "merge": info.to_dict(),
        "soot_pct": {"steady": {"min": float(s.min()), "median": float(np.median(s)), "max": float(s.max()),
                                "above_cutoff": int(np.sum(s > (cfg.soot_max_steady or np.inf)))},
                     "transient": {"min": float(tr.min()), "median": float(np.median(tr)),
                                   "max": float(tr.max())}},
        "frame_sha256": {"steady": frame_hash(steady), "transient": frame_hash(transient),
                         "dyno": frame_hash(merged)},
        "calibration": getattr(maps, "manifest", {}).get("data_sha256") if hasattr(maps, "manifest") else None,
        "timing_s": {"steady": t1 - t0, "transient": t2 - t1},
        "versions": package_versions(),
    }
    return DynoDataSet(steady, transient, merged, info, manifest)
