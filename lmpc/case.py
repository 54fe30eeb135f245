"""Case files: one TOML that describes a whole run, validated with pydantic (JSON Schema exported).

A case file names the cycle (or an excerpt of it), the plant and its emission head, the sensors, the airpath
MPC (variant, backend, horizon, weights), the supervisor (a scenario -- shipped or a scenario TOML -- with
EMPC settings on top), the loop rates and the outputs.  Every table and key is optional; the defaults are
those of ``lmpc run``::

    [case]
    name = "B-whtc-1200"
    description = "EMPC-B over one minute of the WHTC"

    [cycle]
    name = "whtc"            # whtc, case-study, ftp, seeded-SEED or a CSV path
    t_start = 1200.0         # excerpt [s] (optional)
    duration = 60.0

    [plant]
    kind = "hierarchical"    # or "surrogate" (the RNN itself, EMPC alone)
    emissions = "fnn"        # emission head: the shipped FNN or "em1"
    sensors = false          # the EMPC measures NOx/soot through sensor dynamics
    [plant.engine]           # lmpc.engine.params.EngineParams fields that differ from the default engine
    T_amb = 290.0

    [airpath]
    preset = "fast"          # lmpc.control.airpath.make_airpath: fast, paper, stabilized, long
    variant = "qp"
    solver = "osqp"
    horizon = 10
    [airpath.weights]        # lmpc.control.airpath.AirpathWeights
    q_pim = 0.04

    [supervisor]
    scenario = "B"           # A, B, C, D, baseline or a scenario TOML (lmpc.sim.scenarios)
    variant = "rti"          # EMPC overrides ...
    [supervisor.empc]        # ... and any lmpc.control.empc.EMPCConfig field
    eta = 2e-3

    [loop]
    dt_plant = 0.005
    dt_airpath = 0.02

    [output]
    out = "out/my-case"

Unknown tables or keys are errors that name the file and the key, with a "did you mean" when a known key
is close (:func:`load_case`).  ``lmpc case schema`` prints the JSON Schema (:func:`json_schema`) for
editors.  ``lmpc run case.toml`` runs a case; every command-line option overrides the file
(:meth:`Case.with_overrides`); each run records the fully resolved case and the list of assumptions behind
the plant and data (:func:`assumptions`) in its manifest and report.
"""

from __future__ import annotations

import difflib
import json
import tomllib
from pathlib import Path
from typing import Any, Literal, overload

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from .errors import ConfigurationError, format_validation_error

__all__ = ["Case", "load_case", "parse_case", "json_schema", "assumptions", "format_validation_error",
           "shipped_cases", "case_dir", "to_toml", "ASSUMPTIONS"]


class _Table(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, validate_default=True)


class CaseInfo(_Table):
    """``[case]``: a name and a description for the outputs."""

    name: str = Field("case", description="name of the case (used in the outputs)")
    description: str = Field("", description="free text")


class CycleSpec(_Table):
    """``[cycle]``: the drive cycle and an optional excerpt of it."""

    name: str = Field("whtc", description="whtc, case-study, ftp, seeded-SEED or the path of a cycle CSV")
    t_start: float | None = Field(None, ge=0, description="start of the excerpt [s] (default: cycle start)")
    duration: float | None = Field(None, gt=0, description="length of the excerpt [s] (default: to the end)")
    ftp_file: str | None = Field(None, description="the FTP table (40 CFR 86 App. I (f)(2)) for name = 'ftp'")


class PlantSpec(_Table):
    """``[plant]``: the closed loop's plant, its emission head and the EMPC's measurement."""

    kind: Literal["hierarchical", "surrogate"] = Field(
        "hierarchical", description="the paper's hierarchical loop, or the RNN surrogate (EMPC alone)")
    emissions: Literal["fnn", "em1"] = Field("fnn", description="emission head of the plant")
    sensors: bool | Literal["production"] = Field(
        False, description="true: the EMPC measures NOx/soot through sensor dynamics; 'production': the "
                           "production sensor set of lmpc.estimation (needs an estimator)")
    estimator: Literal["none", "ekf", "mhe"] = Field(
        "none", description="state estimation from the production sensors (lmpc.estimation); 'none': full state")
    engine: dict[str, Any] = Field(
        default_factory=dict, description="lmpc.engine.params.EngineParams fields that differ from the default "
                                          "engine (plant and airpath MPC model alike; checked by EngineParams)")

    def engine_params(self):
        """Return the :class:`~lmpc.engine.params.EngineParams` of ``[plant.engine]`` (``None``: the default engine)."""
        if not self.engine:
            return None
        from .engine.params import EngineParams

        def tup(v: Any) -> Any:
            return tuple(tup(x) for x in v) if isinstance(v, list) else v

        return EngineParams().replace(**{k: tup(v) for k, v in self.engine.items()})

    @model_validator(mode="after")
    def _sensors_for_estimator(self):
        if self.sensors == "production" and self.estimator == "none":
            raise ValueError("sensors = 'production' needs an estimator ('ekf' or 'mhe'): the controllers "
                             "cannot read the production sensors directly")
        if self.sensors is True and self.estimator != "none":
            raise ValueError("an estimator reads the production sensors: use sensors = 'production' (or leave "
                             "sensors unset) with estimator = " + repr(self.estimator))
        return self


class AirpathWeightsSpec(_Table):
    """``[airpath.weights]``: :class:`lmpc.control.airpath.AirpathWeights` (unset keys keep the defaults)."""

    q_pim: float | None = None
    q_chi: float | None = None
    r_ff: list[float] | None = None
    r_fb: list[float] | None = None
    s_u: list[float] | None = None
    terminal_ff: float | None = None
    terminal_fb: float | None = None
    s_fb: list[float] | None = None


class AirpathSpec(_Table):
    """``[airpath]``: the airpath MPC (:class:`lmpc.control.airpath.AirpathMPC`)."""

    preset: Literal["fast", "paper", "stabilized", "long"] | None = Field(
        None, description="lmpc.control.airpath.make_airpath preset: 'fast' (one MPC on the measured state, "
                          "1-s grid) or 'paper' (feed-forward + feedback rate-based MPC, 0.2 s), ...; unset: "
                          "$LMPC_AIRPATH_PRESET, else 'fast'")
    variant: Literal["qp", "ipopt"] = Field("qp", description="successive-linearization QP or IPOPT")
    solver: str = Field("osqp", description="QP backend (lmpc.qp.backends names)")
    horizon: int = Field(10, ge=1, description="prediction horizon N (steps of dt_airpath) of the paper's "
                                               "feedback OCP (and of its feed-forward OCP on the 0.2-s grid)")
    condensed: bool = Field(False, description="solve the condensed QP instead of the sparse one")
    refine_tol: Literal["low", "mid", "high"] | float | None = Field(
        None, description="accuracy on demand (OSQP): re-solve the FF QP at this tolerance while its chi band is "
                          "violated (AirpathMPC refine_tol); unset: off")
    delays: Literal["states", "none"] = Field("states", description="actuator delays as model states")
    weights: AirpathWeightsSpec | None = None

    def options(self, dt: float) -> dict[str, Any]:
        """Return the options of :func:`lmpc.control.airpath.make_airpath` (``preset`` and AirpathMPC keywords)."""
        from .control.airpath import default_airpath_preset

        preset = self.preset or default_airpath_preset()
        opts: dict[str, Any] = {"preset": preset, "N": self.horizon, "dt": dt, "variant": self.variant,
                                "delays": self.delays}
        if self.variant == "qp":
            opts.update(solver=self.solver, condensed=self.condensed)
            if self.refine_tol is not None:
                opts["refine_tol"] = self.refine_tol
        if self.weights is not None:
            from .control.airpath import AirpathWeights, preset_weights

            # unset keys keep the preset's own weights
            opts["weights"] = AirpathWeights(**{**preset_weights(preset).to_dict(),
                                                **self.weights.model_dump(exclude_none=True)})
        return opts


class SupervisorSpec(_Table):
    """``[supervisor]``: the scenario and EMPC settings on top of it."""

    scenario: str = Field("B", description="A, B, C, D, baseline or the path of a scenario TOML")
    variant: Literal["lti", "rti", "sqp", "ipopt"] | None = Field(None, description="EMPC solution variant")
    solver: str | None = Field(None, description="QP backend of the EMPC (default: the scenario's)")
    preview: bool = Field(False, description="preview the speed and fuel demand from the cycle")
    soot_limit_pct: float | None = Field(None, gt=0, description="Soot^lim [%] (default: the scenario's)")
    empc: dict[str, Any] = Field(default_factory=dict,
                                 description="lmpc.control.empc.EMPCConfig fields (checked by EMPCConfig)")

    def load(self):
        """Return the :class:`~lmpc.sim.scenarios.Scenario` with this table's settings applied.

        The settings are ``soot_limit_pct`` and ``empc.soot_constraint``.
        """
        import dataclasses

        from .sim.scenarios import load_scenario

        sc = load_scenario(self.scenario)
        changes: dict[str, Any] = {}
        if self.soot_limit_pct is not None:
            changes["soot_limit_pct"] = float(self.soot_limit_pct)
        if "soot_constraint" in self.empc:
            changes["soot_constraint"] = bool(self.empc["soot_constraint"])
        return dataclasses.replace(sc, **changes) if changes else sc

    def overrides(self) -> dict[str, Any]:
        """EMPC settings on top of the scenario's (``EMPCConfig`` fields)."""
        out = {k: v for k, v in self.empc.items() if k != "soot_constraint"}
        for k in ("variant", "solver"):
            if getattr(self, k) is not None:
                out[k] = getattr(self, k)
        if self.preview:
            out["preview"] = True
        return out


class LoopSpec(_Table):
    """``[loop]``: the rates of the closed loop (the supervisor's is the EMPC's ``dt``)."""

    dt_plant: float = Field(0.005, gt=0, description="plant integration step [s]")
    dt_airpath: float = Field(0.02, gt=0, description="airpath MPC period [s]")
    log_dt: float = Field(0.02, gt=0, description="logging period [s]")

    @field_validator("dt_airpath")
    @classmethod
    def _multiple_of_plant(cls, v: float, info) -> float:
        dp = info.data.get("dt_plant")
        if dp and abs(v / dp - round(v / dp)) > 1e-9:
            raise ValueError(f"must be a multiple of dt_plant ({dp})")
        return v


class OutputSpec(_Table):
    """``[output]``: where the run is saved."""

    out: str | None = Field(None, description="folder for the run (Parquet tables, manifest, report.md)")


class Case(_Table):
    """A whole run (module docstring).  Build with :func:`load_case` / :func:`parse_case`."""

    case: CaseInfo = Field(default_factory=CaseInfo)
    cycle: CycleSpec = Field(default_factory=CycleSpec)
    plant: PlantSpec = Field(default_factory=PlantSpec)
    airpath: AirpathSpec = Field(default_factory=AirpathSpec)
    supervisor: SupervisorSpec = Field(default_factory=SupervisorSpec)
    loop: LoopSpec = Field(default_factory=LoopSpec)
    output: OutputSpec = Field(default_factory=OutputSpec)

    def with_overrides(self, overrides: dict[str, Any], where: str = "command line") -> Case:
        """Return a copy with ``{"table.key": value}`` overrides (``None`` values are ignored), validated again."""
        data = self.model_dump()
        for dotted, value in overrides.items():
            if value is None:
                continue
            table, key = dotted.split(".", 1)
            data.setdefault(table, {})[key] = value
        return parse_case(data, where=where)

    def resolved(self) -> dict[str, Any]:
        """Return the fully resolved case (every default filled in), as TOML-ready data."""
        return self.model_dump(mode="json")


def json_schema() -> dict[str, Any]:
    """Return the JSON Schema of a case file (for editors: ``lmpc case schema > case.schema.json``)."""
    schema = Case.model_json_schema()
    schema["title"] = "lmpc case file"
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    return schema


@overload
def _relative_to(base: Path, value: str, shipped: tuple[str, ...] = ()) -> str: ...
@overload
def _relative_to(base: Path, value: None, shipped: tuple[str, ...] = ()) -> None: ...
def _relative_to(base: Path, value: str | None, shipped: tuple[str, ...] = ()) -> str | None:
    """Return a file named in a case file, relative to the case file's folder (shipped names stay names)."""
    if value is None or value in shipped or value.startswith("seeded-") or Path(value).is_absolute():
        return value
    cand = base / value
    return str(cand) if cand.is_file() else value


def parse_case(data: dict[str, Any], where: str = "<case>", base: Path | None = None) -> Case:
    """Validate parsed TOML data as a :class:`Case`; the supervisor's scenario and EMPC settings too.

    ``base`` is the case file's folder: files named in the case (a scenario TOML, a cycle CSV, the FTP
    table) are relative to it.
    """
    try:
        case = Case.model_validate(data)
    except ValidationError as exc:
        raise format_validation_error(exc, where, Case) from None
    if base is not None:
        from .sim.scenarios import shipped_scenarios

        case.supervisor.scenario = _relative_to(base, case.supervisor.scenario, tuple(shipped_scenarios()))
        case.cycle.name = _relative_to(base, case.cycle.name, ("whtc", "ftp", "case-study"))
        case.cycle.ftp_file = _relative_to(base, case.cycle.ftp_file)
    from .sim.scenarios import empc_table_model

    try:
        empc_table_model().model_validate(case.supervisor.empc)
    except ValidationError as exc:
        raise format_validation_error(exc, where, empc_table_model(), prefix=("supervisor", "empc")) from None
    try:
        sc = case.supervisor.load()
    except ConfigurationError as exc:
        raise ConfigurationError(f"{where}: key 'supervisor.scenario': {exc}") from None
    if sc.soot_constraint and sc.soot_limit_pct is None:
        raise ConfigurationError(f"{where}: key 'supervisor.empc.soot_constraint' is true but no soot limit is set "
                                 "(supervisor.soot_limit_pct or the scenario's limits.soot_limit_pct)")
    if not sc.is_baseline:
        try:
            sc.empc_config(**case.supervisor.overrides())
        except (ConfigurationError, TypeError) as exc:
            raise ConfigurationError(f"{where}: [supervisor] / [supervisor.empc]: {exc}") from None
    elif case.supervisor.empc:
        raise ConfigurationError(f"{where}: the baseline scenario takes no [supervisor.empc] table "
                                 f"(got keys {sorted(case.supervisor.empc)})")
    if case.plant.engine:
        _check_engine(case, where)
    if case.airpath.weights is not None:
        from .control.airpath import AirpathWeights

        try:
            AirpathWeights(**case.airpath.weights.model_dump(exclude_none=True))
        except (ConfigurationError, ValueError) as exc:
            raise ConfigurationError(f"{where}: [airpath.weights]: {exc}") from None
    return case


def case_dir() -> Path:
    """Folder of the shipped case files (package data ``lmpc/cases``): the paper's scenarios over the WHTC."""
    from importlib import resources

    return Path(str(resources.files("lmpc") / "cases"))


def shipped_cases() -> dict[str, Path]:
    """Shipped case names -> files."""
    return {p.stem: p for p in sorted(case_dir().glob("*.toml"))}


def _check_engine(case: Case, where: str) -> None:
    """``[plant.engine]``: known :class:`EngineParams` names (with a "did you mean") and valid values."""
    import dataclasses

    from .engine.params import EngineParams

    known = [f.name for f in dataclasses.fields(EngineParams)]
    for k in case.plant.engine:
        if k not in known:
            close = difflib.get_close_matches(k, known, n=1, cutoff=0.6)
            hint = f"; did you mean 'plant.engine.{close[0]}'?" if close else ""
            raise ConfigurationError(f"{where}: unknown key 'plant.engine.{k}'{hint} (the fields of "
                                     "lmpc.engine.params.EngineParams)")
    if case.plant.kind == "surrogate":
        raise ConfigurationError(f"{where}: [plant.engine] needs plant.kind = 'hierarchical' (the surrogate has "
                                 "no engine model)")
    try:
        case.plant.engine_params()
    except (ConfigurationError, TypeError, ValueError) as exc:
        raise ConfigurationError(f"{where}: [plant.engine]: {exc}") from None


def load_case(path: str | Path) -> Case:
    """Read and validate a case file -- a path, or the name of a shipped case (``"B"``).

    Errors name the file and the key.
    """
    shipped = shipped_cases()
    p = shipped[str(path)] if str(path) in shipped and not Path(path).is_file() else Path(path)
    if not p.is_file():
        close = difflib.get_close_matches(str(path), list(shipped), n=1)
        hint = f"; did you mean the shipped case {close[0]!r}?" if close else ""
        raise ConfigurationError(f"case file {str(p)!r} not found (shipped cases: {', '.join(shipped)}){hint}")
    try:
        with open(p, "rb") as fh:
            data = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigurationError(f"{p}: invalid TOML ({exc})") from None
    return parse_case(data, where=str(p), base=p.parent)


#: What stands in for the proprietary parts of the paper (README "assumptions"), recorded with every run.
ASSUMPTIONS: tuple[str, ...] = (
    "ASSUMED plant: the published Wahlstrom-Eriksson mean-value diesel model (13-L class) stands in for the "
    "paper's GT-Power engine model; parameters and calibration maps are lmpc's (lmpc/engine/maps)",
    "ASSUMED emission head: the FNN trained on data generated from that plant (lmpc/resources/models/fnn) "
    "stands in for the paper's FNN on dynamometer data; EM-1 is the alternative head",
    "ASSUMED data: the steady-state and transient dynamometer data are generated from the plant (lmpc data "
    "generate), not measured",
    "ASSUMED RNN: identified on actuator-excited co-simulation traces of the plant + FNN (seeded EGR/VGT/fuel "
    "offsets around the maps, no airpath controller; lmpc/resources/models/rnn)",
    "ASSUMED cycles: the WHTC is the regulation's table; the US heavy-duty FTP is not shipped (user-supplied); "
    "the case-study trace is lmpc's reconstruction of the paper's figure",
)


def assumptions(case: Case | None = None) -> list[str]:
    """Return the assumptions behind a run of ``case`` (the plant and data stand-ins, plus the case's choices)."""
    out = list(ASSUMPTIONS)
    if case is not None:
        if case.plant.kind == "surrogate":
            out.append("ASSUMED plant for this run: the RNN itself closes the loop at 0.1 s with a perfect "
                       "airpath (not the paper's plant)")
        if case.plant.emissions == "em1":
            out.append("ASSUMED emission head for this run: EM-1 instead of the FNN")
        if case.plant.sensors is True:
            out.append("ASSUMED sensors: first-order NOx sensor and opacimeter dynamics (lmpc.engine.emissions)")
        if case.plant.engine:
            out.append("ASSUMED engine for this run: the default engine with "
                       + ", ".join(f"{k} = {v}" for k, v in case.plant.engine.items())
                       + "; the calibration maps, the envelope and the shipped networks were made for the default "
                         "engine (docs/data-format.md: retrain on your own data)")
        if case.plant.estimator != "none":
            out.append(f"ASSUMED production sensors (noise, offset, lag, delay per channel; lmpc.estimation.sensors), "
                       f"states estimated by the {case.plant.estimator.upper()}")
    return out


def to_toml(data: dict[str, Any]) -> str:
    """Return ``data`` (a resolved case: tables of scalars, arrays and sub-tables) as TOML text."""

    def val(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, int | float):
            return repr(v)
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list | tuple):
            return "[" + ", ".join(val(x) for x in v) + "]"
        raise TypeError(f"cannot write {type(v).__name__} to TOML")

    lines: list[str] = []

    def table(name: str, d: dict[str, Any]) -> None:
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict) and v is not None}
        subs = {k: v for k, v in d.items() if isinstance(v, dict)}
        lines.append(f"[{name}]")
        lines.extend(f"{k} = {val(v)}" for k, v in scalars.items())
        lines.append("")
        for k, v in subs.items():
            if v:
                table(f"{name}.{k}", v)

    for name, d in data.items():
        table(name, d)
    return "\n".join(lines).rstrip() + "\n"


def load_case_cycle(case: Case):
    """Return the case's drive cycle, cut to its excerpt."""
    from .cycles import load_cycle

    cyc = load_cycle(case.cycle.name, ftp_path=case.cycle.ftp_file)
    if case.cycle.t_start is not None or case.cycle.duration is not None:
        t0 = float(case.cycle.t_start or 0.0)
        t1 = t0 + case.cycle.duration if case.cycle.duration is not None else float(cyc.time[-1])
        if t0 >= float(cyc.time[-1]):
            raise ConfigurationError(f"cycle.t_start = {t0} s is past the end of {cyc.name!r} "
                                     f"({float(cyc.time[-1]):g} s)")
        cyc = cyc.excerpt(t0, t1)
    return cyc


def plant_options(case: Case) -> tuple[dict[str, Any], dict[str, Any]]:
    """Return the airpath MPC's constructor options and the loop's options.

    The loop's options are the rates and, when ``[plant.engine]`` changes the engine, the plant (the
    airpath MPC's model then gets the same parameters).
    """
    airpath = case.airpath.options(case.loop.dt_airpath)
    loop: dict[str, Any] = {"dt_plant": case.loop.dt_plant, "dt_airpath": case.loop.dt_airpath,
                            "log_dt": case.loop.log_dt}
    params = case.plant.engine_params()
    if params is not None:
        from .engine.plant import EnginePlant

        loop["plant"] = EnginePlant(params=params, dt=case.loop.dt_plant)
        airpath["params"] = params
    return airpath, loop


def run_case_file(case: Case, *, progress: bool = False):
    """Run ``case`` once; return the :class:`~lmpc.studies.reproduce.CaseRun`.

    Its configuration (and the loop's manifest) carry the resolved case and its :func:`assumptions`.
    """
    from .studies.reproduce import default_rnn, hierarchical_runner, rnn_surrogate_runner, run_case

    cyc = load_case_cycle(case)
    sc = case.supervisor.load()
    surrogate = case.plant.kind == "surrogate"
    model = None if sc.is_baseline and not surrogate else default_rnn()
    if surrogate:
        runner = rnn_surrogate_runner(model)
    else:
        airpath_options, loop_options = plant_options(case)
        runner = hierarchical_runner(emission_head=case.plant.emissions, sensors=case.plant.sensors is True,
                                     estimator=case.plant.estimator, airpath_options=airpath_options,
                                     **loop_options)
    over = {} if sc.is_baseline else case.supervisor.overrides()
    run = run_case(cyc, sc, model=model, runner=runner, soot_limit_pct=None, progress=progress, **over)
    record: dict[str, Any] = {"case": case.resolved(), "assumptions": assumptions(case)}
    run.config.update(record)
    if run.result is not None and isinstance(getattr(run.result, "config", None), dict):
        run.result.config.update(record)
    return run


def run_summary(run) -> dict[str, Any]:
    """Return the JSON summary of a run (what ``lmpc run --json`` prints)."""
    return {"cycle": run.cycle, "scenario": run.scenario,
            "metrics": None if run.metrics is None else run.metrics.to_dict(),
            "stats": {k: v.to_dict() for k, v in run.stats.items()}, "wall_s": run.wall_s}


def run_report(run, case: Case) -> str:
    """Return the ``report.md`` text of one run.

    The metrics and layer statistics (pandas ``to_markdown``), the resolved case and the assumptions.
    """
    import pandas as pd

    lines = [f"# lmpc run: {case.case.name}", "", case.case.description or "", "",
             f"Cycle `{run.cycle}`, scenario `{run.scenario}`, wall time {run.wall_s:.1f} s.", ""]
    if run.metrics is not None:
        m = run.metrics.to_dict()
        lines += ["## Metrics", "", pd.DataFrame({"metric": list(m), "value": list(m.values())})
                  .to_markdown(index=False, floatfmt=".6g"), ""]
    if run.stats:
        st = pd.DataFrame({k: v.to_dict() for k, v in run.stats.items()}).T
        lines += ["## Layer statistics", "", st.to_markdown(floatfmt=".4g"), ""]
    lines += ["## Assumptions", ""] + [f"- {a}" for a in assumptions(case)] + ["", "## Resolved case", "",
              "```toml", to_toml(case.resolved()).rstrip(), "```", ""]
    return "\n".join(lines)


def save_run(run, case: Case, out: str | Path) -> Path:
    """Write the run (:meth:`CaseRun.save`), ``case.toml`` (the resolved case) and ``report.md`` into ``out``."""
    from .io import write_text_atomic

    d = run.save(Path(out))
    write_text_atomic(d / "case.toml", to_toml(case.resolved()))
    write_text_atomic(d / "report.md", run_report(run, case))
    return d


def reproduce_options(case: Case) -> dict[str, Any]:
    """Return the :func:`lmpc.studies.reproduce.reproduce` options a case sets (``lmpc reproduce --case``).

    The study always runs the paper's baseline and EMPC-A..D; the case sets the plant, the sensors, the
    airpath MPC, the EMPC variant and backend, the cycle (case-study, whtc or ftp) and its excerpt.
    """
    opts: dict[str, Any] = {"plant": case.plant.kind, "emission_head": case.plant.emissions,
                            "sensors": case.plant.sensors is True, "estimator": case.plant.estimator,
                            "airpath_options": case.airpath.options(case.loop.dt_airpath),
                            "variant": case.supervisor.variant or "rti", "solver": case.supervisor.solver or "osqp",
                            "ftp_path": case.cycle.ftp_file}
    if case.plant.engine:
        raise ConfigurationError("lmpc reproduce runs the paper's study on the default engine; a case with "
                                 "[plant.engine] runs with lmpc run")
    name = case.cycle.name
    if name not in ("case-study", "whtc", "ftp"):
        raise ConfigurationError(f"lmpc reproduce runs the paper's cycles (case-study, whtc, ftp); the case's "
                                 f"cycle.name is {name!r} (use lmpc run for other cycles)")
    if case.cycle.t_start is not None or case.cycle.duration is not None:
        t0 = float(case.cycle.t_start or 0.0)
        window = (t0, t0 + case.cycle.duration if case.cycle.duration is not None else 1e9)
        if name == "whtc":
            opts["whtc_window"] = window
        elif name == "case-study":
            opts["case_study_window"] = window
        else:
            raise ConfigurationError("lmpc reproduce: an excerpt (cycle.t_start/duration) is supported for the "
                                     "case-study and the WHTC, not the FTP")
    return opts


def record_study(out_dir: str | Path, case: Case, notes: list[str] | None = None) -> None:
    """Record ``case`` (resolved) and its assumptions with a finished study in ``out_dir``.

    Writes ``case.toml``, a section in ``report.md``, and ``case``/``assumptions`` in each run's
    ``case.json`` and ``manifest.json``.
    """
    from .io import write_json_atomic, write_text_atomic
    from .studies.reproduce import ASSUMPTIONS_HEADING

    out = Path(out_dir)
    record: dict[str, Any] = {"case": case.resolved(), "assumptions": assumptions(case)}
    write_text_atomic(out / "case.toml", to_toml(record["case"]))
    for f in sorted((out / "runs").glob("*/*.json")):
        if f.name in ("case.json", "manifest.json"):
            data = json.loads(f.read_text())
            if f.name == "manifest.json":
                data.setdefault("config", {}).update(record)
            else:
                data.setdefault("config", {}).update(record)
            write_json_atomic(f, data)
    rep = out / "report.md"
    if rep.is_file():
        text = rep.read_text()
        text = (text.split(ASSUMPTIONS_HEADING)[0].rstrip() + "\n" + ASSUMPTIONS_HEADING + "\n"
                + "\n".join(f"- {a}" for a in record["assumptions"]))
        text += "\n" + "".join(f"- {n}\n" for n in (notes or []))
        text += "\n## Resolved case\n\n```toml\n" + to_toml(record["case"]).rstrip() + "\n```\n"
        write_text_atomic(rep, text)
