"""The emission-model pipeline of paper §II, end to end.

Stages (:func:`run_pipeline`, ``stages`` any of ``data``, ``fnn``, ``rnn``; ``all`` = the three):

1. **data** -- the generated dynamometer sets (:func:`lmpc.data.generate.generate_dyno`: 3000 steady-state
   points with EGR/VGT sweeps, 36001 transient samples with time-aligned emissions), merged by the paper's
   rule, the soot histogram;
2. **fnn** -- FNN grid search over (momentum, learning rate) and training with the paper's settings
   (:func:`lmpc.training.train_fnn`) on the merged set, or on a user's dyno file (``data_file``); the
   held-out MAEs and the prediction figure; artifact + ONNX;
3. **rnn** -- the RNN identification traces from the high-fidelity plant with that FNN (WHTC, FTP if
   present, seeded extra traces; ``rnn_data.mode`` -- or the override ``PipelineConfig.rnn_data_mode`` --
   ``"actuator_excited"`` (default, the shipped RNN): map actuators plus a seeded open-loop EGR/VGT/fuel
   excitation, no airpath controller; ``"map_driven"``: actuators from the maps only; ``"closed_loop"``: the
   airpath MPC tracking excited set-points, e.g. ``PipelineConfig.paper(rnn_data=RNNDataConfig.closed_loop())``;
   the mode is recorded in the RNN manifest, ``training.data_mode``), RNN grid search and
   training with horizon 10 (:func:`lmpc.training.train_rnn`), the paper's validation on the last 15 % of
   the WHTC (:func:`lmpc.studies.models_report.validate_rnn`) and its figure -- with excited data also on the
   same WHTC tail driven map-only (``report.json`` ``rnn_validation_map_driven_whtc``); artifact + ONNX.

Output folder layout (the same as the shipped ``lmpc/resources/models/``)::

    fnn/  manifest.json weights.npz fnn.onnx grid.json      rnn/  (same, rnn.onnx)
    figures/  soot_histogram.png fnn_grid.png fnn_prediction.png rnn_grid.png rnn_validation.png
    heldout/  fnn_test.parquet rnn_whtc.parquet             report.json   pipeline.json

The generated data go to ``data_dir`` (default ``<out>/data``; keep it out of version control, it is
regenerated from the seed).  Everything is seeded: the same seed gives the same data and models.
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from ..errors import ConfigurationError

__all__ = ["PipelineConfig", "PipelineResult", "run_pipeline", "record_path", "STAGES"]

STAGES = ("data", "fnn", "rnn")


def _default_fnn():
    from ..training.fnn import FNNTrainConfig

    return FNNTrainConfig()


def _default_rnn():
    from ..training.rnn import RNNTrainConfig

    return RNNTrainConfig()


@dataclass
class PipelineConfig:
    """Configuration of the whole pipeline; ``PipelineConfig.tiny()`` for tests and CI.

    ``seed`` is propagated to the data, the FNN and the RNN configurations by :func:`run_pipeline`.
    """

    seed: int = 0
    dyno: Any = None            # DynoConfig
    fnn: Any = None             # FNNTrainConfig
    rnn_data: Any = None        # RNNDataConfig
    rnn: Any = None             # RNNTrainConfig
    figures: bool = True
    csv: bool = False
    jacobian_repeats: int = 3000
    progress: bool = True
    tiny_flag: bool = False
    #: RNN identification data mode written into ``rnn_data.mode`` by :meth:`seeded` (``None``: keep
    #: ``rnn_data.mode``): ``"actuator_excited"`` (maps + open-loop actuator excitation), ``"map_driven"``
    #: (actuator maps, no airpath controller) or ``"closed_loop"``
    #: (airpath MPC tracking excited map set-points, :func:`lmpc.data.generate.simulate_closed_loop`)
    rnn_data_mode: str | None = None

    def __post_init__(self) -> None:
        from ..data.generate import DynoConfig, RNNDataConfig

        if self.dyno is None:
            self.dyno = DynoConfig()
        if self.fnn is None:
            self.fnn = _default_fnn()
        if self.rnn_data is None:
            self.rnn_data = RNNDataConfig()
        if self.rnn is None:
            self.rnn = _default_rnn()

    @classmethod
    def tiny(cls, seed: int = 0, **kw) -> PipelineConfig:
        """Seconds instead of minutes: 30 steady points, 60 s transient, tiny FNN/RNN training."""
        from ..data.generate import DynoConfig, RNNDataConfig
        from ..training.fnn import FNNTrainConfig
        from ..training.rnn import RNNTrainConfig

        base: dict[str, Any] = dict(seed=seed, dyno=DynoConfig.tiny(), fnn=FNNTrainConfig.tiny(), rnn_data=RNNDataConfig.tiny(),
                    rnn=RNNTrainConfig.tiny(), jacobian_repeats=200, progress=False, tiny_flag=True)
        base.update(kw)
        return cls(**base)

    @classmethod
    def paper(cls, seed: int = 0, **kw) -> PipelineConfig:
        """Return the configuration of the run that made the shipped models (paper settings, 15-minute budget)."""
        from ..training.fnn import FNNTrainConfig
        from ..training.rnn import RNNTrainConfig

        base: dict[str, Any] = dict(seed=seed, fnn=FNNTrainConfig(), rnn=RNNTrainConfig(optimizer="sgd"))
        base.update(kw)
        return cls(**base)

    def seeded(self) -> PipelineConfig:
        """Return a copy with ``seed`` written into the sub-configurations."""
        from dataclasses import replace

        rd = replace(self.rnn_data, seed=self.seed)
        if self.rnn_data_mode is not None:
            rd = replace(rd, mode=self.rnn_data_mode)
        return replace(self, dyno=replace(self.dyno, seed=self.seed), fnn=replace(self.fnn, seed=self.seed),
                       rnn_data=rd, rnn=replace(self.rnn, seed=self.seed))

    def to_dict(self) -> dict[str, Any]:
        """Return the configuration as JSON-ready data (each stage's settings)."""
        return {"seed": self.seed, "dyno": asdict(self.dyno), "fnn": asdict(self.fnn),
                "rnn_data": asdict(self.rnn_data), "rnn": asdict(self.rnn), "tiny": self.tiny_flag,
                "rnn_data_mode": self.rnn_data_mode}


@dataclass
class PipelineResult:
    """What :func:`run_pipeline` produced."""

    out: Path
    report: dict[str, Any]
    timings_s: dict[str, float]
    paths: dict[str, str] = field(default_factory=dict)
    fnn_result: Any = None
    rnn_result: Any = None
    dataset: Any = None


def record_path(p: str | os.PathLike, out: str | os.PathLike) -> str:
    """Return ``p`` as written into ``pipeline.json``.

    Relative to the output folder ``out`` (POSIX) when it lies inside it, so that the record carries no
    machine path; else as given.
    """
    try:
        return Path(p).resolve().relative_to(Path(out).resolve()).as_posix()
    except ValueError:
        return str(p)


def _stages(stages) -> tuple[str, ...]:
    if isinstance(stages, str):
        stages = (stages,)
    out: list[str] = []
    for s in stages:
        if s == "all":
            out.extend(STAGES)
        elif s in STAGES:
            out.append(s)
        else:
            raise ConfigurationError(f"stage: expected one of {('all', *STAGES)}, got {s!r}")
    return tuple(dict.fromkeys(out))


def _export(model, directory: Path, name: str) -> dict[str, Any]:
    try:
        from ..training.onnx_export import export_onnx, verify_onnx
    except ImportError:  # pragma: no cover
        return {"onnx": None}
    try:
        p = export_onnx(model, directory / f"{name}.onnx")
        # relative to the output folder: the record must not carry a machine path
        return {"onnx": f"{name}/{Path(p).name}", "onnx_check": verify_onnx(p, model)}
    except ImportError:  # onnx not installed
        return {"onnx": None}


def run_pipeline(config: PipelineConfig | None = None, out: str | os.PathLike = "models-trained", *,
                 stages="all", data_file: str | os.PathLike | None = None,
                 data_dir: str | os.PathLike | None = None) -> PipelineResult:
    """Run the stages of the pipeline (see the module docstring) and write into ``out``.

    Parameters
    ----------
    config : PipelineConfig
        Default :class:`PipelineConfig` (paper settings).
    out : path
        Output folder (created).
    stages : "all", a stage name or a sequence of them
        ``fnn`` without ``data`` trains on ``data_file`` if given, else on ``<data_dir>/dyno.parquet`` if it
        exists, else generates the data first.  ``rnn`` without ``fnn`` uses ``<out>/fnn`` or else the
        shipped FNN.
    data_file : path, optional
        A user's dynamometer file in the dyno schema (CSV / Parquet) for the FNN.
    data_dir : path, optional
        Where the generated data go (default ``<out>/data``).
    """
    from ..data.generate import generate_dyno, generate_rnn_traces, save_traces
    from ..data.schema import FNN_INPUTS, FNN_OUTPUTS, RNN_INPUTS, RNN_STATES, load_dyno
    from ..io import package_versions, write_json_atomic
    from .models_report import FNN_HELDOUT, RNN_HELDOUT, compute_report, plot_rnn_validation, validate_rnn

    cfg = (config or PipelineConfig()).seeded()
    st = _stages(stages)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ddir = Path(data_dir) if data_dir is not None else out / "data"
    figs = out / "figures"
    timings: dict[str, float] = {}
    paths: dict[str, str] = {}
    t_all = time.perf_counter()
    res = PipelineResult(out=out, report={}, timings_s=timings, paths=paths)
    cfg.fnn.progress = cfg.fnn.progress and cfg.progress
    cfg.rnn.progress = cfg.rnn.progress and cfg.progress
    cfg.dyno.progress = cfg.dyno.progress and cfg.progress
    maps = envelope = None

    def calib():
        nonlocal maps, envelope
        if maps is None:
            from ..data.generate import default_calibration

            maps, envelope = default_calibration()
        return maps, envelope

    # ---------------------------------------------------------------- data
    merged = None
    if "data" in st or ("fnn" in st and data_file is None and not (ddir / "dyno.parquet").is_file()):
        t0 = time.perf_counter()
        m, e = calib()
        ds = generate_dyno(cfg.dyno, maps=m, envelope=e)
        ds.save(ddir, csv=cfg.csv, figure=cfg.figures)
        if cfg.figures:
            figs.mkdir(parents=True, exist_ok=True)
            from ..data.merge import plot_soot_histogram

            plot_soot_histogram(ds.steady, ds.transient, figs / "soot_histogram.png", cfg.dyno.soot_max_steady)
        merged = ds.merged
        res.dataset = ds
        paths["data"] = str(ddir)
        timings["data_s"] = time.perf_counter() - t0

    # ---------------------------------------------------------------- FNN
    fnn = None
    if "fnn" in st:
        from ..training.common import plot_grid
        from ..training.fnn import plot_fnn_predictions, train_fnn

        t0 = time.perf_counter()
        if data_file is not None:
            train_data = load_dyno(data_file, require="fnn")
            source = str(data_file)
        elif merged is not None:
            train_data, source = merged, "generated"
        else:
            train_data, source = load_dyno(ddir / "dyno.parquet", require="fnn"), str(ddir / "dyno.parquet")
        fr = train_fnn(train_data, cfg.fnn)
        fnn = fr.model
        fdir = out / "fnn"
        from ..nn.artifact import save_model

        fnn.info["training"]["data_source"] = source
        save_model(fnn, fdir)
        if fr.grid is not None:
            write_json_atomic(fdir / "grid.json", fr.grid.to_dict())
        paths.update(_export(fnn, fdir, "fnn"))
        test = fr.data.iloc[fr.split.test]
        keep_cols = ["time_s", "kind", *FNN_INPUTS, *FNN_OUTPUTS]
        (out / "heldout").mkdir(parents=True, exist_ok=True)
        from ..io import atomic_path

        with atomic_path(out / FNN_HELDOUT) as tmp:
            test[keep_cols].reset_index(drop=True).to_parquet(tmp, index=False)
        if cfg.figures:
            figs.mkdir(parents=True, exist_ok=True)
            if fr.grid is not None:
                plot_grid(fr.grid, figs / "fnn_grid.png", title="FNN hyperparameter search (1 epoch per point)")
            plot_fnn_predictions(fr, figs / "fnn_prediction.png")
        res.fnn_result = fr
        timings["fnn_s"] = time.perf_counter() - t0
        timings["fnn_train_s"] = fr.train_time_s

    # ---------------------------------------------------------------- RNN
    if "rnn" in st:
        from ..nn.artifact import load_fnn, save_model
        from ..training.common import plot_grid
        from ..training.rnn import train_rnn

        if fnn is None:
            fdir = out / "fnn"
            if (fdir / "manifest.json").is_file():
                fnn = load_fnn(fdir)
            else:
                from ..nn.artifact import default_model_dir

                fnn = load_fnn(default_model_dir("fnn"))
        t0 = time.perf_counter()
        m, e = calib()
        traces = generate_rnn_traces(fnn, cfg.rnn_data, maps=m, envelope=e, progress=cfg.progress)
        ddir.mkdir(parents=True, exist_ok=True)
        save_traces(traces, ddir / "rnn_traces.parquet")
        timings["rnn_data_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        rr = train_rnn([tr[["time_s", *RNN_STATES, *RNN_INPUTS]] for tr in traces], cfg.rnn)
        rnn = rr.model
        rdir = out / "rnn"
        # validation on the last 15 % of the WHTC (trace 0 when the WHTC is in the list)
        whtc_idx = next((i for i, tr in enumerate(traces) if str(tr["trace"].iloc[0]).lower() == "whtc"), 0)
        a, _ = rr.parts[whtc_idx]["test"]
        tail = traces[whtc_idx].iloc[a:].reset_index(drop=True)
        val = validate_rnn(rnn, fnn, tail)
        rnn.info["metrics"].update({"rnn_vs_fnn_nox_ppm": val["rnn_vs_fnn_nox_ppm"],
                                    "rnn_vs_fnn_soot_pct": val["rnn_vs_fnn_soot_pct"]})
        if cfg.rnn_data.mode != "map_driven" and str(traces[whtc_idx]["trace"].iloc[0]).lower() == "whtc":
            # the same WHTC tail driven as the paper's plant is driven (map actuators, no excitation): the
            # RNN must also be accurate where nothing is excited
            from dataclasses import replace as _replace

            md_cfg = _replace(cfg.rnn_data, mode="map_driven", cycles=("whtc",), n_extra=0)
            md = generate_rnn_traces(fnn, md_cfg, maps=m, envelope=e)[0]
            val_md = validate_rnn(rnn, fnn, md.iloc[a:].reset_index(drop=True))
            rnn.info["metrics"].update({"rnn_vs_fnn_nox_ppm_map_driven_whtc": val_md["rnn_vs_fnn_nox_ppm"],
                                        "rnn_vs_fnn_soot_pct_map_driven_whtc": val_md["rnn_vs_fnn_soot_pct"]})
        rnn.info["training"]["validation_trace"] = str(traces[whtc_idx]["trace"].iloc[0])
        rnn.info["training"]["traces"] = [str(tr["trace"].iloc[0]) for tr in traces]
        rnn.info["training"]["data_mode"] = cfg.rnn_data.mode
        rnn.info["training"]["rnn_data"] = asdict(cfg.rnn_data)
        from ..nn.artifact import arrays_sha256

        rnn.info["training"]["emission_head_fnn_sha256"] = arrays_sha256(fnn.arrays())
        save_model(rnn, rdir)
        if rr.grid is not None:
            write_json_atomic(rdir / "grid.json", rr.grid.to_dict())
        paths.update({"rnn_" + k: v for k, v in _export(rnn, rdir, "rnn").items()})
        (out / "heldout").mkdir(parents=True, exist_ok=True)
        from ..io import atomic_path

        cols = ["time_s", "kind", *dict.fromkeys([*FNN_INPUTS, *RNN_INPUTS]), "p_im_trg_kpa", "chi_egr_trg",
                *RNN_STATES]
        with atomic_path(out / RNN_HELDOUT) as tmp:
            tail[cols].to_parquet(tmp, index=False)
        if cfg.figures:
            figs.mkdir(parents=True, exist_ok=True)
            if rr.grid is not None:
                plot_grid(rr.grid, figs / "rnn_grid.png", title="RNN hyperparameter search (1 epoch per point)")
            plot_rnn_validation(val, figs / "rnn_validation.png")
        res.rnn_result = rr
        timings["rnn_s"] = time.perf_counter() - t0
        timings["rnn_train_s"] = rr.train_time_s

    timings["total_s"] = time.perf_counter() - t_all
    # ---------------------------------------------------------------- report
    if (out / "fnn" / "manifest.json").is_file() and (out / FNN_HELDOUT).is_file():
        rep = compute_report(out, jacobian=(out / "rnn" / "manifest.json").is_file(),
                             repeats=cfg.jacobian_repeats)
        rep["models_dir"] = "."
        rep["pipeline"] = {"stages": list(st), "timings_s": timings, "seed": cfg.seed,
                           "data_file": str(data_file) if data_file else None, "tiny": cfg.tiny_flag,
                           "versions": package_versions()}
        if res.fnn_result is not None:
            rep["fnn_training"] = {"chosen_momentum": res.fnn_result.model.info["training"]["config"]["chosen_momentum"],
                                   "chosen_lr": res.fnn_result.model.info["training"]["config"]["chosen_lr"],
                                   "rows": res.fnn_result.model.info["training"]["rows"]}
        if res.rnn_result is not None:
            rep["rnn_training"] = {k: res.rnn_result.model.info["training"]["config"][k]
                                   for k in ("chosen_momentum", "chosen_lr", "horizon", "epochs", "optimizer")}
            rep["rnn_training"]["test_metrics"] = {k: v for k, v in res.rnn_result.metrics.items()}
            rep["rnn_training"]["data_mode"] = cfg.rnn_data.mode
            extra = {k: v for k, v in res.rnn_result.model.info["metrics"].items() if k.endswith("_map_driven_whtc")}
            if extra:
                rep["rnn_validation_map_driven_whtc"] = extra
        if res.dataset is not None:
            rep["data"] = {"rows": res.dataset.manifest["rows"], "merge": res.dataset.manifest["merge"],
                           "soot_pct": res.dataset.manifest["soot_pct"]}
        write_json_atomic(out / "report.json", rep)
        res.report = rep
    rec_paths = dict(paths)
    if "data" in rec_paths:
        rec_paths["data"] = record_path(rec_paths["data"], out)
    write_json_atomic(out / "pipeline.json", {"config": cfg.to_dict(), "stages": list(st), "timings_s": timings,
                                              "data_dir": record_path(ddir, out), "paths": rec_paths})
    return res
