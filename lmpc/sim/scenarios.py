"""Scenario files: the paper's EMPC-A..D and the baseline as TOML, a validating loader, user scenarios.

A scenario file has three tables; every key is optional except ``scenario.name``::

    [scenario]
    name = "B"
    description = "High NOx penalty eta without soot limit"
    controller = "empc"            # or "baseline" (set-points from the maps, w_inj = w_trg)

    [empc]                         # any field of lmpc.control.empc.EMPCConfig (weights, bands, horizon...)
    eta = 0.01
    soot_constraint = false        # impose Soot <= soot_limit_pct + eps (scenarios C, D)

    [limits]
    soot_limit_pct = 2.0           # the study's Soot^lim: the EMPC constraint (C, D) and the metric R (all)
    soot_limit_exceedance = 0.0522 # optional: lmpc reproduce re-derives soot_limit_pct so that the WHTC
                                   # baseline exceeds it this share of the time (paper Table IV)

Unknown tables or keys (with a "did you mean"), wrong types and out-of-range values raise
:class:`~lmpc.errors.ConfigurationError` naming the file and the key; the structure is checked by pydantic
(:func:`scenario_file_model`).  A scenario is the ``[supervisor]`` part of a case file (:mod:`lmpc.case`).  The shipped files live in
``lmpc/scenarios/`` (:func:`shipped_scenarios`); ``load_scenario("B")`` loads a shipped one by name,
``load_scenario("my.toml")`` a user file.
"""

from __future__ import annotations

import functools
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from ..errors import ConfigurationError

#: the controllers a scenario file may name
ControllerName = Literal["empc", "baseline"]

__all__ = ["Scenario", "load_scenario", "shipped_scenarios", "scenario_dir", "PAPER_SCENARIOS"]

PAPER_SCENARIOS = ("baseline", "A", "B", "C", "D")


def scenario_dir() -> Path:
    """Folder of the shipped scenario files (package data ``lmpc/scenarios``)."""
    from importlib import resources

    return Path(str(resources.files("lmpc") / "scenarios"))


def shipped_scenarios() -> dict[str, Path]:
    """Shipped scenario names -> files."""
    return {p.stem: p for p in sorted(scenario_dir().glob("*.toml"))}


@dataclass
class Scenario:
    """A validated scenario (see the module docstring).

    Attributes
    ----------
    name, description : str
    controller : {"empc", "baseline"}
    empc : dict
        :class:`~lmpc.control.empc.EMPCConfig` fields of this scenario (``soot_limit`` set from the limits
        when ``soot_constraint`` is true).
    soot_constraint : bool
    soot_limit_pct : float or None
    soot_limit_exceedance : float or None
    path : Path or None
    """

    name: str
    description: str = ""
    controller: str = "empc"
    empc: dict[str, Any] = field(default_factory=dict)
    soot_constraint: bool = False
    soot_limit_pct: float | None = None
    soot_limit_exceedance: float | None = None
    path: Path | None = None

    @property
    def is_baseline(self) -> bool:
        """Whether this is the baseline scenario (the map supervisor, no EMPC)."""
        return self.controller == "baseline"

    def empc_config(self, **overrides: Any):
        """Return the :class:`~lmpc.control.empc.EMPCConfig` of this scenario (``overrides`` win)."""
        from ..control.empc import EMPCConfig

        d = dict(self.empc)
        d["soot_limit"] = self.soot_limit_pct if self.soot_constraint else None
        d.update(overrides)
        where = f"scenario {self.name!r}" + (f" ({self.path})" if self.path else "")
        try:
            return EMPCConfig(**d)
        except ConfigurationError as exc:
            raise ConfigurationError(f"{where}: {exc}") from None

    def with_soot_limit(self, soot_limit_pct: float) -> Scenario:
        """Return a copy with another :math:`Soot^{lim}`."""
        import dataclasses

        return dataclasses.replace(self, soot_limit_pct=float(soot_limit_pct))

    def to_dict(self) -> dict[str, Any]:
        """Return the scenario as JSON-ready data."""
        return {"name": self.name, "description": self.description, "controller": self.controller,
                "empc": dict(self.empc), "soot_constraint": self.soot_constraint,
                "soot_limit_pct": self.soot_limit_pct, "soot_limit_exceedance": self.soot_limit_exceedance,
                "path": None if self.path is None else str(self.path)}


@functools.cache
def empc_table_model() -> type[Any]:
    """Return the pydantic model of an ``[empc]`` table.

    Each :class:`~lmpc.control.empc.EMPCConfig` field (minus ``soot_limit``, which comes from ``[limits]``)
    with its type, plus ``soot_constraint``; values are range-checked by ``EMPCConfig`` itself.
    """
    import typing

    from pydantic import ConfigDict, create_model

    from ..control.empc import EMPCConfig

    hints = typing.get_type_hints(EMPCConfig)
    fields: dict[str, Any] = {}
    for name in EMPCConfig.field_names():
        if name == "soot_limit":
            continue
        t = hints[name]
        text = str(t)
        if "Sequence" in text:
            t = list[float]
        elif "dict" in text:
            t = dict[str, Any]
        fields[name] = (t | None, None)
    fields["soot_constraint"] = (bool, False)
    return create_model("EMPCTable", __config__=ConfigDict(extra="forbid", strict=True), **fields)


@functools.cache
def scenario_file_model() -> type[Any]:
    """Return the pydantic model of a whole scenario file (module docstring)."""
    from pydantic import ConfigDict, Field, create_model

    cfg = ConfigDict(extra="forbid", strict=True)
    head = create_model("ScenarioTable", __config__=cfg, name=(str, Field(min_length=1)), description=(str, ""),
                        controller=(ControllerName, "empc"))
    limits = create_model("LimitsTable", __config__=cfg, soot_limit_pct=(float | None, Field(None, gt=0)),
                          soot_limit_exceedance=(float | None, Field(None, gt=0, lt=1)))
    return create_model("ScenarioFile", __config__=cfg, scenario=(head, ...), empc=(empc_table_model(), None),
                        limits=(limits, None))


def parse_scenario(data: dict[str, Any], where: str = "<scenario>", path: Path | None = None) -> Scenario:
    """Validate a parsed TOML mapping (see the module docstring); ``where`` names the source in errors.

    Structure and types are checked by pydantic (:func:`scenario_file_model`; unknown keys get a "did you
    mean"), the values of the EMPC settings by :class:`~lmpc.control.empc.EMPCConfig`.
    """
    from pydantic import ValidationError

    from ..errors import format_validation_error

    em = data.get("empc")
    em_raw = em if isinstance(em, dict) else {}
    if "soot_limit" in em_raw:
        raise ConfigurationError(f"{where}: unknown key 'empc.soot_limit': set the limit in [limits] "
                                 "soot_limit_pct and switch it on with soot_constraint")
    if "scenario" in data and isinstance(data["scenario"], dict) and "name" not in data["scenario"]:
        raise ConfigurationError(f"{where}: key 'scenario.name' is required (a non-empty string)")
    try:
        m = scenario_file_model().model_validate(data)
    except ValidationError as exc:
        raise format_validation_error(exc, where, scenario_file_model()) from None
    controller = m.scenario.controller
    em = {k: v for k, v in (m.empc.model_dump(exclude_none=True) if m.empc is not None else {}).items()}
    constraint = bool(em.pop("soot_constraint", False))
    soot_lim = m.limits.soot_limit_pct if m.limits is not None else None
    exc_ = m.limits.soot_limit_exceedance if m.limits is not None else None
    if controller == "baseline" and (em or constraint):
        raise ConfigurationError(f"{where}: a baseline scenario takes no [empc] table (got keys "
                                 f"{sorted(em) + (['soot_constraint'] if constraint else [])})")
    if constraint and soot_lim is None:
        raise ConfigurationError(f"{where}: key 'empc.soot_constraint' is true but 'limits.soot_limit_pct' is not set")
    s = Scenario(name=m.scenario.name.strip(), description=m.scenario.description, controller=controller, empc=em,
                 soot_constraint=constraint, soot_limit_pct=None if soot_lim is None else float(soot_lim),
                 soot_limit_exceedance=None if exc_ is None else float(exc_), path=path)
    if controller == "empc":
        s.empc_config()   # validates values (ranges, variants, solver options) now, naming the file
    return s


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a shipped scenario by name (``"A"``..``"D"``, ``"baseline"``) or a TOML file by path."""
    shipped = shipped_scenarios()
    key = str(name_or_path)
    if key in shipped:
        path = shipped[key]
    else:
        path = Path(name_or_path)
        if not path.is_file():
            raise ConfigurationError(f"unknown scenario {key!r}: not a shipped scenario ({sorted(shipped)}) and not "
                                     "an existing TOML file")
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigurationError(f"{path}: invalid TOML ({exc})") from None
    except UnicodeDecodeError as exc:     # a binary or Latin-1 file: TOML is UTF-8 text
        raise ConfigurationError(f"{path}: not a UTF-8 text file (TOML must be UTF-8): byte {exc.start} "
                                 f"is {exc.object[exc.start:exc.start + 1]!r}") from None
    return parse_scenario(data, where=str(path), path=path)
