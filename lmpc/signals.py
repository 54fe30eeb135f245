r"""Signal names and units: one vocabulary for data, networks, simulation and saved runs.

Two things live here:

* :class:`SignalSpec` -- name, unit and nominal magnitude of one column of an array that crosses a module
  boundary (model inputs/outputs, network I/O);
* :data:`VOCABULARY` -- every signal name that lmpc logs, saves, plots or reads from a data set or a network
  manifest, written once: ``name -> Signal(unit, description, aliases)``.  A name means one quantity in one
  unit everywhere.  Where older files or other contexts spell the same quantity differently (a saved run
  of an earlier version, a dynamometer column, a shipped network's input), that spelling is an *alias*
  of the one name: :func:`canonical` maps it, :meth:`lmpc.result.SimulationResult.load` and the study's
  run tables rename it when they read old files; nothing new is written under an alias.

Derived names follow three rules (:func:`lookup`): ``<name>_meas`` is a sensor reading of ``<name>`` (same
unit, the sensor's lag and delay; :class:`lmpc.engine.emissions.SensorDynamics`), ``est_<state>`` /
``true_<state>`` are the estimator's estimate / the plant's value of an engine state (estimator layer).

Fuel is in **mg/stroke** throughout: the engine model's :math:`u_\delta` (Wahlstrom-Eriksson: mg per
cylinder and cycle) is the same number, one injection per cylinder and four-stroke cycle.

``docs/signals.md`` is generated from :data:`VOCABULARY` (:func:`markdown_table`; a test checks that it is
up to date).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from .errors import ConfigurationError

__all__ = ["SignalSpec", "Signal", "VOCABULARY", "ALIASES", "lookup", "unit", "canonical", "canonical_names",
           "check", "is_known", "names", "markdown_table", "MEAS_SUFFIX"]

#: suffix of a sensor reading of a signal (same unit)
MEAS_SUFFIX = "_meas"


@dataclass(frozen=True)
class SignalSpec:
    """One signal: its name, its unit and a nominal magnitude (used for scaling)."""

    name: str
    unit: str
    nominal: float = 1.0

    def __str__(self) -> str:  # pragma: no cover - trivial
        return f"{self.name} [{self.unit}]"


def names(specs: tuple[SignalSpec, ...]) -> tuple[str, ...]:
    """Names of a tuple of signal specs."""
    return tuple(s.name for s in specs)


@dataclass(frozen=True)
class Signal:
    """One entry of the vocabulary: ``name [unit]``, what it is, where it appears, older spellings."""

    name: str
    unit: str
    description: str
    group: str
    aliases: tuple[str, ...] = ()


def _g(group: str, rows: Iterable[tuple]) -> list[Signal]:
    return [Signal(r[0], r[1], r[2], group, tuple(r[3]) if len(r) > 3 else ()) for r in rows]


_ENTRIES: list[Signal] = [
    # ---------------------------------------------------------------- time
    *_g("time", [
        ("t", "s", "simulated time (index of a SimulationResult and of its layer tables)"),
        ("time_s", "s", "time column of run tables and data sets", ("time",)),
    ]),
    # ---------------------------------------------------------------- engine model: states, inputs, outputs
    *_g("engine", [
        ("p_im", "Pa", "intake manifold pressure (state)"),
        ("p_em", "Pa", "exhaust manifold pressure (state)"),
        ("X_Oim", "-", "oxygen mass fraction in the intake manifold (state)"),
        ("X_Oem", "-", "oxygen mass fraction in the exhaust manifold (state)"),
        ("omega_t", "rad/s", "turbocharger speed (state)"),
        ("u_egr1", "%", "EGR actuator, first lag state (state)"),
        ("u_egr2", "%", "EGR actuator, second lag state (state)"),
        ("u_vgt", "%", "VGT position command; as a state: the VGT actuator lag state (100 = open)"),
        ("u_delta", "mg/stroke", "injected fuel, engine model input (mg per cylinder and cycle = per stroke); "
                                 "= w_inj_mg"),
        ("u_egr", "%", "EGR valve command, saturated, before the actuator delay (0 = closed)"),
        ("n_e", "rpm", "engine speed", ("N_e",)),
        ("n_t", "rpm", "turbocharger speed"),
        ("u_egr_act", "%", "EGR valve position (after delay and actuator dynamics)"),
        ("u_vgt_act", "%", "VGT position (after delay and actuator dynamics)"),
        ("u_egr_delayed", "%", "EGR command reaching the actuator now (after the transport delay)"),
        ("u_vgt_delayed", "%", "VGT command reaching the actuator now (after the transport delay)"),
        ("W_c", "kg/s", "compressor (fresh-air) mass flow"),
        ("W_egr", "kg/s", "EGR mass flow"),
        ("W_ei", "kg/s", "mass flow into the cylinders"),
        ("W_eo", "kg/s", "mass flow out of the cylinders (engine-out exhaust)"),
        ("W_f", "kg/s", "fuel mass flow"),
        ("W_t", "kg/s", "turbine mass flow"),
        ("x_egr", "-", "EGR fraction of the cylinder charge"),
        ("chi_egr", "-", "EGR rate W_egr / (W_egr + W_c)"),
        ("lambda_O", "-", "oxygen-fuel ratio of the cylinder charge", ("lambda_o",)),
        ("lambda_air", "-", "air-fuel ratio"),
        ("M_e", "N*m", "engine brake torque"),
        ("T_em", "K", "exhaust manifold temperature"),
        ("T_e", "K", "cylinder-out temperature"),
        ("T_c", "K", "compressor-out temperature"),
        ("T_im", "K", "intake manifold temperature"),
        ("T_1", "K", "temperature at inlet valve closing"),
        ("eta_c", "-", "compressor efficiency"),
        ("eta_tm", "-", "turbine mechanical efficiency"),
        ("eta_vol", "-", "volumetric efficiency"),
        ("BSR", "-", "blade speed ratio of the turbine"),
        ("P_c", "W", "compressor power"),
        ("Pt_eta_m", "W", "turbine power times mechanical efficiency"),
        ("x_r", "-", "residual gas fraction"),
        ("p_im_kpa", "kPa", "intake manifold pressure"),
    ]),
    # ---------------------------------------------------------------- emissions (heads, EM-1)
    *_g("emissions", [
        ("nox_ppm", "ppm", "engine-out NOx (molar, wet, as NO2); FNN/EM-1 output, RNN state"),
        ("soot_pct", "%", "engine-out soot as opacity; FNN/EM-1 output, RNN state"),
        ("nox_gps", "g/s", "engine-out NOx mass flow (EM-1)"),
        ("soot_gps", "g/s", "engine-out soot mass flow (EM-1)"),
        ("soot_mgm3", "mg/m3", "soot concentration at 0 degC, 1 atm (EM-1)"),
        ("ei_nox_gkg", "g/kg", "NOx emission index, per kg fuel (EM-1)"),
        ("ei_soot_gkg", "g/kg", "soot emission index, per kg fuel (EM-1)"),
        ("soot_fsn", "FSN", "filter smoke number (EM-1, AVL correlation)"),
        ("nox_gkwh", "g/kWh", "brake-specific NOx (EM-1)"),
        ("soot_gkwh", "g/kWh", "brake-specific soot (EM-1)"),
    ]),
    # ---------------------------------------------------------------- the closed loop (set-points, commands)
    *_g("loop", [
        ("p_im_trg_kpa", "kPa", "intake pressure target of the calibration maps at (n_e, w_inj_trg_mg)"),
        ("chi_trg", "-", "EGR-rate target of the calibration maps", ("chi_egr_trg",)),
        ("w_inj_trg_mg", "mg/stroke", "fuel target of the drive cycle (the driver's demand)", ("w_inj_trg",)),
        ("p_im_ref_kpa", "kPa", "intake pressure set-point handed to the airpath MPC (the supervisor's output; "
                                "the paper's adjusted p_im^adj under EMPC, = p_im_trg_kpa without)",
         ("p_im_adj_kpa",)),
        ("chi_ref", "-", "EGR-rate set-point handed to the airpath MPC (the paper's chi^adj under EMPC)",
         ("chi_adj",)),
        ("w_inj_ref_mg", "mg/stroke", "fuel requested by the supervisor (EMPC-adjusted; = w_inj_trg_mg without)",
         ("w_inj_sup", "w_inj_adj_mg")),
        ("w_inj_limit_mg", "mg/stroke", "fuel limit at this instant (full load; smoke when enabled)",
         ("w_inj_limit",)),
        ("w_inj_mg", "mg/stroke", "injected fuel (the supervisor's, limited) = the engine's u_delta",
         ("w_inj_cmd", "u_delta_mg")),
        ("u_egr_cmd", "%", "EGR valve command of the airpath controller"),
        ("u_vgt_cmd", "%", "VGT command of the airpath controller"),
        ("u_egr_ff", "%", "EGR command, feed-forward part (airpath MPC)"),
        ("u_vgt_ff", "%", "VGT command, feed-forward part (airpath MPC)"),
        ("u_egr_fb", "%", "EGR command, feedback part (airpath MPC)"),
        ("u_vgt_fb", "%", "VGT command, feedback part (airpath MPC)"),
    ]),
    # ---------------------------------------------------------------- data sets and network inputs
    *_g("data", [
        ("speed_rpm", "rpm", "engine speed column of data sets and network inputs (= n_e)"),
        ("torque_nm", "N m", "engine brake torque column of data sets (= M_e)"),
        ("p_rail_bar", "bar", "common-rail (injection) pressure"),
        ("soi_deg", "deg CA ATDC", "main injection timing after TDC (negative = before TDC)"),
        ("p_em_kpa", "kPa", "exhaust manifold pressure"),
        ("maf_kgh", "kg/h", "fresh-air mass flow W_c * 3600"),
        ("egr_pos_pct", "%", "EGR valve position in data sets, 0 = closed (= u_egr_act)"),
        ("vgt_pos_pct", "%", "VGT position in data sets, 100 = fully open (= u_vgt_act)"),
        ("nox_ppm_true", "ppm", "engine-out NOx before the analyser dynamics (generated data sets)"),
        ("soot_pct_true", "%", "engine-out soot opacity before the analyser dynamics (generated data sets)"),
        ("w_dem_mg", "mg/stroke", "fuel demanded by the transient schedule before limiting (generated data)"),
        ("fuel_factor", "-", "excitation factor on the fuel target (generated RNN traces)"),
        ("egr_offset_pct", "%", "excitation offset on the EGR map command (generated RNN traces)"),
        ("vgt_offset_pct", "%", "excitation offset on the VGT map command (generated RNN traces)"),
    ]),
    # ---------------------------------------------------------------- labels of data-set rows
    *_g("labels", [
        ("kind", "-", "how a data row was recorded: steady or transient"),
        ("segment", "-", "recording id; rows of one segment form one time series"),
        ("trace", "-", "name of a generated trace (cycle or schedule)"),
    ]),
]

#: name -> :class:`Signal` (the vocabulary; ``docs/signals.md`` is its table)
VOCABULARY: dict[str, Signal] = {}
#: alias -> canonical name
ALIASES: dict[str, str] = {}
for _s in _ENTRIES:
    if _s.name in VOCABULARY:  # pragma: no cover - a programming error in the table above
        raise RuntimeError(f"signal {_s.name!r} is declared twice")
    VOCABULARY[_s.name] = _s
for _s in _ENTRIES:
    for _a in _s.aliases:
        if _a in VOCABULARY or _a in ALIASES:  # pragma: no cover - a programming error in the table above
            raise RuntimeError(f"alias {_a!r} of {_s.name!r} is also a signal or another alias")
        ALIASES[_a] = _s.name
del _s

_STATES = ("p_im", "p_em", "X_Oim", "X_Oem", "omega_t", "u_egr1", "u_egr2", "u_vgt")


def canonical(name: str) -> str:
    """Return the vocabulary's name for ``name``.

    An alias is mapped, a derived name keeps its rule (``<alias>_meas`` -> ``<name>_meas``), any other name
    is returned unchanged.
    """
    if name in VOCABULARY:
        return name
    if name in ALIASES:
        return ALIASES[name]
    if name.endswith(MEAS_SUFFIX):
        base = name[: -len(MEAS_SUFFIX)]
        if base in ALIASES:
            return ALIASES[base] + MEAS_SUFFIX
    return name


def lookup(name: str) -> Signal | None:
    """Return the :class:`Signal` of ``name`` (aliases and derived names resolved), or None when unknown."""
    c = canonical(name)
    s = VOCABULARY.get(c)
    if s is not None:
        return s
    if c.endswith(MEAS_SUFFIX) and c[: -len(MEAS_SUFFIX)] in VOCABULARY:
        b = VOCABULARY[c[: -len(MEAS_SUFFIX)]]
        return Signal(c, b.unit, f"sensor reading of {b.name} ({b.description})", "sensors")
    for prefix, what in (("est_", "estimate"), ("true_", "plant value")):
        if c.startswith(prefix) and c[len(prefix):] in _STATES:
            b = VOCABULARY[c[len(prefix):]]
            return Signal(c, b.unit, f"{what} of the engine state {b.name} (estimator layer)", "estimator")
    return None


def is_known(name: str) -> bool:
    """Tell whether ``name`` is in the vocabulary (directly, as an alias or by a derivation rule)."""
    return lookup(name) is not None


def unit(name: str) -> str:
    """Return the unit of a signal.

    Raises
    ------
    ConfigurationError
        ``name`` is not in the vocabulary.
    """
    s = lookup(name)
    if s is None:
        raise ConfigurationError(f"signal {name!r} is not in the vocabulary (lmpc.signals.VOCABULARY; "
                                 "docs/signals.md lists the names)")
    return s.unit


def check(signal_names: Iterable[str], where: str = "signals") -> None:
    """Raise :class:`~lmpc.errors.ConfigurationError` naming every name of ``signal_names`` that is unknown.

    Parameters
    ----------
    signal_names : iterable of str
    where : str
        What the names belong to (for the message, e.g. a file or a result).
    """
    bad = sorted({n for n in signal_names if not is_known(n)})
    if bad:
        raise ConfigurationError(f"{where}: signal names not in the vocabulary: {bad} (lmpc.signals.VOCABULARY; "
                                 "docs/signals.md lists the names and units)")


def canonical_names(mapping: Mapping[str, object]) -> dict[str, str]:
    """Return the ``{old: new}`` renames that bring the keys of ``mapping`` to the vocabulary's names.

    A key that is an alias is renamed unless its canonical name is present as well (then the canonical
    column wins and the alias is left as it is).
    """
    keys = set(mapping)
    out: dict[str, str] = {}
    for k in mapping:
        c = canonical(k)
        if c != k and c not in keys and c not in out.values():
            out[k] = c
    return out


def markdown_table(group: str | None = None) -> str:
    """Return the vocabulary as a Markdown table (``name | unit | group | meaning | also read as``)."""
    rows = ["| name | unit | group | meaning | also read as |", "|---|---|---|---|---|"]
    for s in VOCABULARY.values():
        if group is not None and s.group != group:
            continue
        al = ", ".join(f"`{a}`" for a in s.aliases)
        rows.append(f"| `{s.name}` | {s.unit} | {s.group} | {s.description} | {al} |")
    return "\n".join(rows)
