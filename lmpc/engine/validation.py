"""Validation of the plant against the targets of plant spec section 5.

:func:`validate` returns a list of :class:`Check` rows (group, name, target, value, tolerance, passed);
the tests and ``lmpc plant validate [--json]`` both use it.  Groups:

``equations``  spec 5.2: thesis cylinder-temperature variant, no actuator dynamics, at the 5 published
               points of the independent re-implementation.  The printed states are rounded (7
               significant digits), so the derivative tolerance is the spec bound plus the effect of
               that rounding, ``sum_j |df_i/dx_j| * (half a unit of the last printed digit of x_j)``;
               the torque must match to 0.001 N*m.
``steady``     spec 5.3: the 15 steady states of the converged model; +-0.3 % on pressures, flows and
               torque, +-0.002 on x_egr, +-0.01 on lambda_O.  Where the printed target has fewer
               digits than 0.3 % resolves (small W_egr), half a unit of its last digit is the tolerance.
``internals``  spec 5.3 cylinder internals at 1500 rpm / 110 mg / 80 % / 75 % (+-0.05 %).
``steps``      spec 5.4: the step responses (non-minimum phase, sign reversal, lambda_O dip) with
               values near the table (extremes and finals +-0.5 % or +-0.003 / +-0.02 for fractions and
               lambda_O, times +-0.03 s).
``dc_map``     spec 5.6: the sign of dW_c/du_vgt on the 40-point map (entries with |target| < 0.05 g/s
               per % have no sign requirement) and its value within 0.02 + 2 %.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import asdict, dataclass

import numpy as np

from .params import DEFAULT_PARAMS, EngineParams

GROUPS: tuple[str, ...] = ("equations", "steady", "internals", "steps", "dc_map")


@dataclass(frozen=True)
class Check:
    """One validation target and its outcome."""

    group: str
    name: str
    target: float
    value: float
    tolerance: float
    passed: bool
    unit: str = ""
    note: str = ""

    def to_dict(self) -> dict:
        """Return the check as a plain dict."""
        return asdict(self)


def _check(group, name, target, value, tol, unit="", note="") -> Check:
    value = float(value)
    ok = bool(np.isfinite(value) and abs(value - target) <= tol)
    return Check(group, name, float(target), value, float(tol), ok, unit, note)


def _flag(group, name, condition: bool, value: float, note: str) -> Check:
    return Check(group, name, 1.0, float(value), 0.0, bool(condition), "", note)


def _half_unit(s: str) -> float:
    if "." not in s:
        return 0.5
    return 0.5 * 10.0 ** (-len(s.split(".")[1]))


# ----------------------------------------------------------------------------------------- 5.2
EQ_POINTS = (
    # n_e, u = [u_delta, u_egr, u_vgt], x = [p_im, p_em, X_Oim, X_Oem, omega_t], M_e
    ("1200", ("61.658437", "78.002933", "75.186447"),
     ("105913.878", "113120.981", "0.2137622", "0.1277686", "2946.1682"), 420.040),
    ("1500", ("89.755237", "78.668555", "100.0"),
     ("126027.357", "131293.078", "0.2218201", "0.1147581", "5046.3849"), 612.272),
    ("1800", ("139.694578", "79.738052", "100.0"),
     ("188452.668", "194548.995", "0.2249623", "0.1101169", "8073.1562"), 977.949),
    ("2000", ("207.178912", "80.003051", "100.0"),
     ("260455.752", "277694.703", "0.2186994", "0.0927947", "10380.9400"), 1504.825),
    ("800", ("105.115568", "75.499110", "37.859070"),
     ("114343.801", "118407.585", "0.2123607", "0.0810099", "3490.6562"), 860.657),
)
_EQ_SPEC_TOL = np.array([0.02, 0.02, 1e-13, 1e-13, 1e-4])


def check_equations(params: EngineParams = DEFAULT_PARAMS) -> list[Check]:
    """Spec 5.2 equation check (thesis variant, no actuator dynamics)."""
    import casadi as ca

    from .model import build_rhs_function

    p = params.replace(thesis_cylinder_temperature=True, actuator_dynamics=False)
    F = build_rhs_function(p)
    x_s = ca.SX.sym("x", 8)
    u_s = ca.SX.sym("u", 4)
    xd, _ = F(x_s, u_s)
    jac = ca.Function("j", [x_s, u_s], [ca.jacobian(xd, x_s), ca.jacobian(xd, u_s)])
    rows: list[Check] = []
    names = ("dp_im/dt", "dp_em/dt", "dX_Oim/dt", "dX_Oem/dt", "domega_t/dt")
    units = ("Pa/s", "Pa/s", "1/s", "1/s", "rad/s^2")
    for ne, us, xs, M in EQ_POINTS:
        u = np.array([float(v) for v in us] + [float(ne)])
        x5 = np.array([float(v) for v in xs])
        x = np.concatenate([x5, [u[1], u[1], u[2]]])
        xdot, y = (np.array(v).ravel() for v in F(x, u))
        Jx, Ju = (np.abs(np.array(m)) for m in jac(x, u))
        # a printed 100.0 % VGT is the saturation bound itself, i.e. exact
        hu = [0.0 if float(v) == 100.0 else _half_unit(v) for v in us]
        dx_round = np.array([_half_unit(v) for v in xs] + [hu[1], hu[1], hu[2]])
        du_round = np.array(hu + [0.0])
        bound = _EQ_SPEC_TOL + (Jx @ dx_round + Ju @ du_round)[:5]
        tag = f"{ne} rpm/{us[0]} mg"
        for i in range(5):
            rows.append(_check("equations", f"{tag}: {names[i]}", 0.0, xdot[i], bound[i], units[i],
                               "spec bound + rounding of the printed point"))
        from .model import OUTPUT_INDEX

        rows.append(_check("equations", f"{tag}: M_e", M, y[OUTPUT_INDEX["M_e"]], 1e-3, "N*m"))
    return rows


# ----------------------------------------------------------------------------------------- 5.3
STEADY_COLUMNS = ("p_im", "p_em", "X_Oim", "X_Oem", "omega_t", "W_c", "W_egr", "W_t", "x_egr", "lambda_O",
                  "lambda_air", "M_e", "T_em", "T_c", "eta_c", "eta_tm", "BSR")
STEADY_TABLE = """\
1500 110 80 75 149592 153648 0.2251 0.1138 6260.0 0.2445 0.0139 0.2527 0.054 2.09 2.15 793.3 730 352 0.658 0.624 0.613
1500 110 80 30 184986 212412 0.1997 0.1090 7151.6 0.2345 0.0819 0.2428 0.259 2.27 2.63 769.6 691 375 0.731 0.550 0.549
1500 110 40 60 160431 167921 0.2237 0.1195 6664.7 0.2573 0.0189 0.2655 0.069 2.22 2.30 789.8 713 360 0.682 0.613 0.602
1500 110 0 60 170093 182550 0.2314 0.1324 7162.2 0.2921 0 0.3003 0 2.43 2.43 784.8 701 368 0.679 0.618 0.607
1500 110 0 100 145222 148915 0.2314 0.1168 6179.2 0.2511 0 0.2594 0 2.09 2.09 793.7 739 349 0.633 0.636 0.624
1200 100 30 50 137074 142532 0.2246 0.1161 5367.7 0.1815 0.0114 0.1875 0.059 2.14 2.21 762.4 698 339 0.664 0.600 0.590
1200 150 30 50 175159 177199 0.2292 0.1010 6937.4 0.2397 0.0042 0.2487 0.017 1.84 1.86 1209.9 782 368 0.720 0.576 0.571
1200 200 20 45 225042 229927 0.2283 0.0940 8386.7 0.3026 0.0069 0.3146 0.022 1.75 1.77 1651.1 826 402 0.735 0.566 0.562
1000 60 50 60 106343 111845 0.2181 0.1355 2789.8 0.1097 0.0176 0.1127 0.138 2.75 2.91 436.7 577 310 0.377 0.682 0.615
800 100 30 40 113260 117913 0.2190 0.0924 3413.3 0.0997 0.0098 0.1037 0.090 1.78 1.88 814.6 688 316 0.562 0.568 0.560
1800 150 50 70 216528 230046 0.2213 0.1131 8852.3 0.3976 0.0372 0.4111 0.086 2.11 2.21 1062.0 756 404 0.684 0.631 0.620
2000 200 30 80 267272 297644 0.2195 0.1006 10566.6 0.5311 0.0530 0.5511 0.091 1.90 2.00 1427.7 823 447 0.638 0.638 0.628
600 30 0 80 101749 103906 0.2314 0.1887 1680.1 0.0750 0 0.0759 0 5.72 5.72 209.3 418 301 0.200 0.818 0.833
1500 250 0 70 297284 294774 0.2314 0.1000 10775.3 0.4953 0 0.5141 0 1.81 1.81 2043.5 836 451 0.703 0.648 0.638
1200 250 0 50 265597 261034 0.2314 0.0880 9458.9 0.3620 0 0.3770 0 1.66 1.66 2104.8 861 427 0.735 0.588 0.582
"""
_REL = ("p_im", "p_em", "W_c", "W_egr", "W_t", "M_e")
_UNITS = {"p_im": "Pa", "p_em": "Pa", "W_c": "kg/s", "W_egr": "kg/s", "W_t": "kg/s", "M_e": "N*m",
          "x_egr": "-", "lambda_O": "-"}


def steady_table() -> list[tuple[tuple[float, float, float, float], dict[str, str]]]:
    """Return the spec 5.3 table: ``((n_e, u_delta, u_egr, u_vgt), {column: printed value})``."""
    out = []
    for line in STEADY_TABLE.strip().splitlines():
        f = line.split()
        n_e, u_delta, u_egr, u_vgt = (float(v) for v in f[:4])
        out.append(((n_e, u_delta, u_egr, u_vgt), dict(zip(STEADY_COLUMNS, f[4:]))))
    return out


def check_steady_states(params: EngineParams = DEFAULT_PARAMS) -> list[Check]:
    """Spec 5.3: the 15 steady states."""
    from .steady import steady_state

    rows: list[Check] = []
    for (ne, ud, ue, uv), tgt in steady_table():
        ss = steady_state(ne, ud, ue, uv, params=params)
        tag = f"{ne:.0f}/{ud:.0f}/{ue:.0f}/{uv:.0f}"
        for name in _REL:
            tv = float(tgt[name])
            tol = max(0.003 * abs(tv), _half_unit(tgt[name])) if tv != 0 else 1e-9
            rows.append(_check("steady", f"{tag}: {name}", tv, ss[name], tol, _UNITS[name]))
        rows.append(_check("steady", f"{tag}: x_egr", float(tgt["x_egr"]), ss["x_egr"], 0.002))
        rows.append(_check("steady", f"{tag}: lambda_O", float(tgt["lambda_O"]), ss["lambda_O"], 0.01))
    return rows


def check_internals(params: EngineParams = DEFAULT_PARAMS) -> list[Check]:
    """Spec 5.3 cylinder internals at 1500 rpm / 110 mg / EGR 80 % / VGT 75 %."""
    from .steady import steady_state

    ss = steady_state(1500, 110, 80, 75, params=params)
    targets = {"eta_vol": 0.9357, "T_e": 810.06, "x_r": 0.02578, "T_1": 313.75, "W_ei": 0.25836,
               "W_f": 0.00825}
    return [_check("internals", f"1500/110/80/75: {k}", v, ss[k], max(5e-4 * abs(v), 0.0)) for k, v in
            targets.items()]


# ----------------------------------------------------------------------------------------- 5.4
def _step_run(params, n_e, ud0, ue0, uv0, ud1, ue1, uv1, t_end=9.0):
    from .plant import simulate

    t = np.array([0.0, 1.0, 1.0 + t_end])
    return simulate(t, [ud0, ud1, ud1], [ue0, ue1, ue1], [uv0, uv1, uv1], n_e, params=params)


def check_steps(params: EngineParams = DEFAULT_PARAMS) -> list[Check]:
    """Spec 5.4 step responses (step at t = 1 s from the steady state, 9 s after the step)."""
    rows: list[Check] = []
    g = "steps"
    tt = 0.03

    def analyse(r, name, scale=1.0):
        v = r[name] * scale
        before = v[r.t <= 1.0][-1]
        after = r.t > 1.0
        va, ta = v[after], r.t[after] - 1.0
        return before, va, ta

    # 1: VGT 75 -> 65
    r = _step_run(params, 1500, 110, 80, 75, 110, 80, 65)
    b, v, ts = analyse(r, "W_c")
    i = int(np.argmin(v))
    rows += [_check(g, "VGT 75->65: W_c before", 0.2445, b, 0.003 * 0.2445, "kg/s"),
             _check(g, "VGT 75->65: W_c min", 0.2396, v[i], 0.005 * 0.2396, "kg/s"),
             _check(g, "VGT 75->65: t(W_c min)", 0.21, ts[i], tt, "s"),
             _check(g, "VGT 75->65: W_c final", 0.2486, v[-1], 0.005 * 0.2486, "kg/s"),
             _flag(g, "VGT 75->65: W_c non-minimum phase (min < before)", v[i] < b, v[i] - b, "NMP"),
             _flag(g, "VGT 75->65: negative DC gain (final > before)", v[-1] > b, v[-1] - b, "sign")]
    b, v, ts = analyse(r, "p_im", 1e-3)
    rows.append(_check(g, "VGT 75->65: p_im final", 155.12, v[-1], 0.005 * 155.12, "kPa"))
    b, v, ts = analyse(r, "x_egr")
    i = int(np.argmax(v))
    rows += [_check(g, "VGT 75->65: x_egr max", 0.0824, v[i], 0.003),
             _check(g, "VGT 75->65: x_egr final", 0.0705, v[-1], 0.003)]
    b, v, ts = analyse(r, "n_t", 1e-3)
    rows.append(_check(g, "VGT 75->65: n_t min", 59.69, v.min(), 0.005 * 59.69, "krpm"))
    # 2: VGT 30 -> 25
    r = _step_run(params, 1500, 110, 80, 30, 110, 80, 25)
    b, v, ts = analyse(r, "W_c")
    i = int(np.argmin(v))
    rows += [_check(g, "VGT 30->25: W_c min", 0.2176, v[i], 0.005 * 0.2176, "kg/s"),
             _check(g, "VGT 30->25: t(W_c min)", 0.32, ts[i], tt, "s"),
             _check(g, "VGT 30->25: W_c final", 0.2203, v[-1], 0.005 * 0.2203, "kg/s"),
             _flag(g, "VGT 30->25: positive DC gain (final < before), sign reversal vs 75->65",
                   v[-1] < b, v[-1] - b, "sign reversal")]
    b, v, ts = analyse(r, "lambda_O")
    i = int(np.argmin(v))
    rows += [_check(g, "VGT 30->25: lambda_O min", 2.186, v[i], 0.02),
             _check(g, "VGT 30->25: lambda_O final", 2.205, v[-1], 0.02)]
    b, v, ts = analyse(r, "x_egr")
    rows.append(_check(g, "VGT 30->25: x_egr max", 0.3186, v.max(), 0.003))
    # 3: EGR 40 -> 50
    r = _step_run(params, 1500, 110, 40, 60, 110, 50, 60)
    b, v, ts = analyse(r, "p_im", 1e-3)
    i = int(np.argmax(v))
    rows += [_check(g, "EGR 40->50: p_im max", 160.60, v[i], 0.005 * 160.60, "kPa"),
             _check(g, "EGR 40->50: t(p_im max)", 0.17, ts[i], tt, "s"),
             _check(g, "EGR 40->50: p_im final", 159.53, v[-1], 0.005 * 159.53, "kPa"),
             _flag(g, "EGR 40->50: p_im non-minimum phase (rises, then ends below)",
                   bool(v[i] > b and v[-1] < b), v[i] - b, "NMP")]
    b, v, ts = analyse(r, "x_egr")
    rows.append(_check(g, "EGR 40->50: x_egr final", 0.0750, v[-1], 0.003))
    # 4: fuel 100 -> 150
    r = _step_run(params, 1200, 100, 30, 50, 150, 30, 50)
    b, v, ts = analyse(r, "lambda_O")
    i = int(np.argmin(v))
    rows += [_check(g, "fuel 100->150: lambda_O min", 1.423, v[i], 0.02),
             _check(g, "fuel 100->150: t(lambda_O min)", 0.18, ts[i], tt, "s"),
             _check(g, "fuel 100->150: lambda_O final", 1.841, v[-1], 0.02),
             _flag(g, "fuel 100->150: lambda_O dips below its final value", v[i] < v[-1] - 0.1,
                   v[i] - v[-1], "turbo lag")]
    b, v, ts = analyse(r, "M_e")
    rows += [_check(g, "fuel 100->150: M_e at 0.09 s", 1200.4, np.interp(0.09, ts, v), 0.005 * 1200.4, "N*m"),
             _check(g, "fuel 100->150: M_e final", 1209.9, v[-1], 0.005 * 1209.9, "N*m")]
    b, v, ts = analyse(r, "p_im", 1e-3)
    rows.append(_check(g, "fuel 100->150: p_im final", 175.04, v[-1], 0.005 * 175.04, "kPa"))
    return rows


# ----------------------------------------------------------------------------------------- 5.6
DC_MAP_VGT = (25, 30, 40, 50, 60, 70, 80, 90)
DC_MAP = {
    0: (-12.4, -9.15, -5.19, -3.20, -2.09, -1.39, -0.93, -0.61),
    20: (-0.88, -0.91, -1.11, -1.11, -0.98, -0.81, -0.62, -0.44),
    40: (2.51, 1.46, 0.17, -0.38, -0.56, -0.56, -0.48, -0.36),
    60: (3.29, 2.14, 0.64, -0.08, -0.38, -0.45, -0.42, -0.33),
    80: (3.46, 2.30, 0.76, -0.00, -0.33, -0.42, -0.40, -0.32),
}


def check_dc_map(params: EngineParams = DEFAULT_PARAMS) -> list[Check]:
    """Spec 5.6: dW_c/du_vgt [g/s per %] at 1500 rpm / 110 mg."""
    from .steady import dc_gain, steady_states

    rows: list[Check] = []
    for ue, targets in DC_MAP.items():
        sss = steady_states([(1500, 110, ue, uv) for uv in DC_MAP_VGT], params=params)
        for uv, tv, ss in zip(DC_MAP_VGT, targets, sss):
            g = dc_gain(ss, "W_c", "u_vgt", params) * 1e3
            ok_val = abs(g - tv) <= 0.02 + 0.02 * abs(tv)
            ok_sign = abs(tv) < 0.05 or np.sign(g) == np.sign(tv)
            rows.append(Check("dc_map", f"egr {ue}/vgt {uv}: dW_c/du_vgt", tv, float(g),
                              0.02 + 0.02 * abs(tv), bool(ok_val and ok_sign), "g/s/%",
                              "sign required" if abs(tv) >= 0.05 else "no sign requirement"))
    return rows


_CHECKS = {"equations": check_equations, "steady": check_steady_states, "internals": check_internals,
           "steps": check_steps, "dc_map": check_dc_map}


def validate(groups: Iterable[str] | None = None, params: EngineParams | None = None) -> list[Check]:
    """Run the validation groups (default: all of :data:`GROUPS`) and return the table."""
    from ..errors import ConfigurationError

    params = params if params is not None else DEFAULT_PARAMS
    groups = tuple(GROUPS if groups is None else groups)
    bad = [g for g in groups if g not in _CHECKS]
    if bad:
        raise ConfigurationError(f"groups: expected names from {GROUPS}, got {bad}")
    rows: list[Check] = []
    for g in groups:
        rows += _CHECKS[g](params)
    return rows


def format_table(rows: list[Check]) -> str:
    """Return a Markdown table of the checks (pandas ``to_markdown``) with a summary line."""
    import pandas as pd

    df = pd.DataFrame({"group": [r.group for r in rows], "check": [r.name for r in rows],
                       "target": [r.target for r in rows], "value": [r.value for r in rows],
                       "tol": [r.tolerance for r in rows], "ok": ["yes" if r.passed else "NO" for r in rows]})
    n_fail = sum(not r.passed for r in rows)
    return df.to_markdown(index=False, floatfmt=".6g") + f"\n{len(rows) - n_fail}/{len(rows)} checks passed"
