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

Unknown tables or keys, wrong types and out-of-range values raise
:class:`~lmpc.errors.ConfigurationError` naming the file and the key.  The shipped files live in
``lmpc/scenarios/`` (:func:`shipped_scenarios`); ``load_scenario("B")`` loads a shipped one by name,
``load_scenario("my.toml")`` a user file.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import ConfigurationError

__all__ = ["Scenario", "load_scenario", "shipped_scenarios", "scenario_dir", "PAPER_SCENARIOS"]

PAPER_SCENARIOS = ("baseline", "A", "B", "C", "D")
_CONTROLLERS = ("empc", "baseline")
_SCENARIO_KEYS = {"name": str, "description": str, "controller": str}
_LIMIT_KEYS = {"soot_limit_pct": (int, float), "soot_limit_exceedance": (int, float)}
# the EMPC table: EMPCConfig fields (minus soot_limit, which comes from [limits]) plus soot_constraint
_EMPC_EXTRA = {"soot_constraint": bool}


def scenario_dir() -> Path:
    """Folder of the shipped scenario files (package data ``lmpc/scenarios``)."""
    return Path(__file__).resolve().parent.parent / "scenarios"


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
        return self.controller == "baseline"

    def empc_config(self, **overrides: Any):
        """The :class:`~lmpc.control.empc.EMPCConfig` of this scenario (``overrides`` win)."""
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
        """A copy with another :math:`Soot^{lim}`."""
        import dataclasses

        return dataclasses.replace(self, soot_limit_pct=float(soot_limit_pct))

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "description": self.description, "controller": self.controller,
                "empc": dict(self.empc), "soot_constraint": self.soot_constraint,
                "soot_limit_pct": self.soot_limit_pct, "soot_limit_exceedance": self.soot_limit_exceedance,
                "path": None if self.path is None else str(self.path)}


def _check_type(where: str, key: str, value: Any, types: Any) -> None:
    ts = types if isinstance(types, tuple) else (types,)
    if (isinstance(value, bool) and bool not in ts) or not isinstance(value, ts):
        raise ConfigurationError(f"{where}: key {key!r} must be {_tname(types)}, got {type(value).__name__} {value!r}")


def _tname(types: Any) -> str:
    ts = types if isinstance(types, tuple) else (types,)
    return " or ".join({"int": "a number", "float": "a number", "str": "a string", "bool": "true/false",
                        "list": "an array"}.get(t.__name__, t.__name__) for t in ts)


def _empc_types() -> dict[str, Any]:
    from ..control.empc import EMPCConfig

    num = (int, float)
    out: dict[str, Any] = {}
    for name in EMPCConfig.field_names():
        if name == "soot_limit":
            continue
        default = getattr(EMPCConfig(), name)
        if isinstance(default, bool):
            out[name] = bool
        elif isinstance(default, int | float):
            out[name] = int if name in ("N", "sqp_max_iter") else num
        elif isinstance(default, str):
            out[name] = str
        elif isinstance(default, dict):
            out[name] = dict
        else:   # sequences (R, bands, ranges, du_max)
            out[name] = list
    out.update(_EMPC_EXTRA)
    return out


def parse_scenario(data: dict[str, Any], where: str = "<scenario>", path: Path | None = None) -> Scenario:
    """Validate a parsed TOML mapping (see the module docstring); ``where`` names the source in errors."""
    known = {"scenario", "empc", "limits"}
    for key in data:
        if key not in known:
            raise ConfigurationError(f"{where}: unknown table or key {key!r} (known tables: {sorted(known)})")
        if not isinstance(data[key], dict):
            raise ConfigurationError(f"{where}: {key!r} must be a table ([{key}])")
    sc = data.get("scenario", {})
    for key, value in sc.items():
        if key not in _SCENARIO_KEYS:
            raise ConfigurationError(f"{where}: unknown key 'scenario.{key}' (known: {sorted(_SCENARIO_KEYS)})")
        _check_type(where, f"scenario.{key}", value, _SCENARIO_KEYS[key])
    if "name" not in sc or not sc["name"].strip():
        raise ConfigurationError(f"{where}: key 'scenario.name' is required (a non-empty string)")
    controller = sc.get("controller", "empc")
    if controller not in _CONTROLLERS:
        raise ConfigurationError(f"{where}: key 'scenario.controller' must be one of {list(_CONTROLLERS)}, "
                                 f"got {controller!r}")
    lim = data.get("limits", {})
    for key, value in lim.items():
        if key not in _LIMIT_KEYS:
            raise ConfigurationError(f"{where}: unknown key 'limits.{key}' (known: {sorted(_LIMIT_KEYS)})")
        _check_type(where, f"limits.{key}", value, _LIMIT_KEYS[key])
    soot_lim = lim.get("soot_limit_pct")
    if soot_lim is not None and not soot_lim > 0:
        raise ConfigurationError(f"{where}: key 'limits.soot_limit_pct' must be > 0, got {soot_lim!r}")
    exc_ = lim.get("soot_limit_exceedance")
    if exc_ is not None and not 0 < exc_ < 1:
        raise ConfigurationError(f"{where}: key 'limits.soot_limit_exceedance' must be in (0, 1), got {exc_!r}")
    em = dict(data.get("empc", {}))
    types = _empc_types()
    for key, value in em.items():
        if key not in types:
            hint = " (set the limit in [limits] soot_limit_pct and switch it on with soot_constraint)" \
                if key == "soot_limit" else ""
            raise ConfigurationError(f"{where}: unknown key 'empc.{key}'{hint} (known: {sorted(types)})")
        _check_type(where, f"empc.{key}", value, types[key])
    if controller == "baseline" and em:
        raise ConfigurationError(f"{where}: a baseline scenario takes no [empc] table (got keys {sorted(em)})")
    constraint = bool(em.pop("soot_constraint", False))
    if constraint and soot_lim is None:
        raise ConfigurationError(f"{where}: key 'empc.soot_constraint' is true but 'limits.soot_limit_pct' is not set")
    s = Scenario(name=sc["name"].strip(), description=sc.get("description", ""), controller=controller, empc=em,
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
    return parse_scenario(data, where=str(path), path=path)
