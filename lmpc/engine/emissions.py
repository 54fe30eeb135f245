r"""EM-1 "truth" emissions of the open plant: NOx and soot (**ASSUMED**).

The paper's plant emissions come from an OEM's proprietary dynamometer data.  lmpc replaces them by the
semi-empirical model EM-1 of the plant spec (section 7.2): a static map of the plant's airpath signals
and the fuel-path maps (:mod:`lmpc.engine.fuelpath`), plus optional analyser dynamics.  **The structure
and every coefficient are assumptions** anchored to public order-of-magnitude facts (spec section 7.2),
not a fit to any engine; :data:`ASSUMPTION` says so in one line that outputs and manifests can carry.

NOx (emission index as NO2, per kg of fuel):

.. math::

    EI_{NOx} = EI_{N0}\,e^{k_O (X_{Oim}-X_{Oc})}\,e^{-k_\theta(\theta_{SOI}-\theta_0)}
               \Big(\frac{p_{rail}}{p_{rail,0}}\Big)^{a_p} e^{k_T (T_{im}-T_{im,0})}
               \Big(\frac{u_\delta}{150}\Big)^{a_u}\ [\mathrm{g/kg}],
    \qquad \dot m_{NOx} = EI_{NOx} W_f\ [\mathrm{g/s}]

Soot (engine-out, per kg of fuel):

.. math::

    EI_{soot} = \big[EI_{S,floor} + EI_{S0}\,e^{-k_\lambda(\lambda_O-\lambda_{ref})}\big]
                \Big(\frac{p_{rail}}{p_{rail,0}}\Big)^{-b_p} e^{k_{\theta,s}(\theta_{SOI}-\theta_0)},
    \qquad \dot m_{soot} = EI_{soot} W_f

with :math:`p_{rail,0}(n_e,u_\delta)` and :math:`\theta_0(n_e,u_\delta)` the nominal maps of spec section
6, so the rail-pressure and timing factors are 1 when ``p_rail_bar``/``soi_deg`` are not given.

Unit conversions (spec section 7.2, the same definitions everywhere):

* NOx, molar ppm (wet, as NO2): :math:`\mathrm{ppm} = 10^6 (\dot m_{NOx}/46.0055)/(10^3 W_{eo}/28.7)`;
* soot concentration at 0 degC, 1 atm: :math:`C\,[\mathrm{mg/m^3}] = 10^3 \dot m_{soot}/(W_{eo}/1.293)`;
* opacity (Beer-Lambert): :math:`N\,[\%] = 100\,(1 - e^{-\sigma_m C L_A})`, :math:`L_A = 0.43` m, C in
  g/m^3 and the mass-specific extinction :math:`\sigma_m = 10` m^2/g **(ASSUMED; the top of the
  5-10 m^2/g range of diesel soot)**.  With this choice a no-EGR point at lambda_O = 1.3 reads about
  23 % (1.2: 33 %, 1.1: 46 %), so open-loop mapping points near the smoke limit exceed the paper's 20 %
  training cut-off, while calibrated transient operation at lambda_O = 1.6-2.0 reads 7-1.6 %
  ("a few %").  A lower sigma_m (e.g. 7) would put lambda_O = 1.3 at only 17 %;
* filter smoke number (AVL correlation):
  :math:`C = \frac{1}{0.405}\,4.95\,FSN\,e^{0.38\,FSN}`, inverted exactly with a Newton iteration;
* brake-specific: :math:`e\,[\mathrm{g/kWh}] = \dot m\,[\mathrm{g/s}]\cdot 3.6\cdot10^6/(M_e\,\omega_e)`.

Sensors: :class:`SensorDynamics` adds a transport delay and a first-order lag per signal (defaults,
**ASSUMED typical**: NOx analyser 0.2 s + tau 0.7 s, opacimeter 0.2 s + tau 0.15 s), in a streaming form
(``reset``/``step``) and a batch form (``apply``) that give identical results.  Measured signals carry
the suffix ``_meas``.

This module imports only NumPy at import time.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field

import numpy as np

from ..errors import ConfigurationError, DimensionError
from ..signals import SignalSpec
from .fuelpath import rail_pressure_map, soi_map

ASSUMPTION = (
    "EM-1 emissions (NOx, soot, opacity with sigma_m = 10 m2/g, sensor lags) are ASSUMED semi-empirical "
    "correlations of plant spec section 7.2, not fitted to engine data"
)

#: Molar mass of NO2 [g/mol] (NOx is reported as NO2).
M_NO2 = 46.0055
#: Molar mass of the exhaust gas [g/mol].
M_EXHAUST = 28.7
#: Density of exhaust gas at 0 degC, 1 atm [kg/m^3] (taken as that of air).
RHO_EXHAUST_NORMAL = 1.293
#: O2 mass fraction of air (plant parameter X_Oc).
X_OC = 0.2314
#: Intake manifold temperature of the plant [K] (plant parameter T_im).
T_IM_PLANT = 300.6185731707316

#: Names of the required input signals (plant outputs, SI units except u_delta [mg/stroke], n_e [rpm]).
REQUIRED_INPUTS = ("W_f", "W_eo", "u_delta", "n_e", "X_Oim", "lambda_O", "T_im")
#: Optional inputs; absent means "on the nominal fuel-path maps" (correction factors 1).
OPTIONAL_INPUTS = ("p_rail_bar", "soi_deg", "M_e")

INPUT_SPECS: tuple[SignalSpec, ...] = (
    SignalSpec("W_f", "kg/s", 8e-3),
    SignalSpec("W_eo", "kg/s", 0.3),
    SignalSpec("u_delta", "mg/stroke", 110.0),
    SignalSpec("n_e", "rpm", 1500.0),
    SignalSpec("X_Oim", "-", 0.23),
    SignalSpec("lambda_O", "-", 2.0),
    SignalSpec("T_im", "K", 300.0),
    SignalSpec("M_e", "N*m", 800.0),
    SignalSpec("p_rail_bar", "bar", 1400.0),
    SignalSpec("soi_deg", "deg CA ATDC", -6.0),
)


@dataclass(frozen=True)
class EM1Coefficients:
    """Coefficients of EM-1 (spec section 7.2 defaults; all **ASSUMED**).

    Attributes
    ----------
    ei_n0 : float
        NOx emission index at the reference [g/kg].
    k_o : float
        Sensitivity to the intake O2 mass fraction [1/unit fraction].
    k_theta : float
        NOx timing sensitivity [1/degCA] (advance = more negative SOI raises NOx).
    a_p : float
        NOx rail-pressure exponent [-].
    k_t : float
        NOx intake-temperature sensitivity [1/K].
    t_im0 : float
        Reference intake temperature [K].
    a_u : float
        NOx load exponent on ``u_delta/u_ref`` [-].
    u_ref : float
        Reference fuel for the load factor [mg/stroke].
    x_oc : float
        O2 mass fraction of air [-].
    ei_s_floor, ei_s0 : float
        Soot emission index floor and amplitude [g/kg].
    k_lambda, lambda_ref : float
        Soot sensitivity to lambda_O [-] and its reference [-].
    b_p : float
        Soot rail-pressure exponent (soot ~ ratio^-b_p) [-].
    k_theta_s : float
        Soot timing sensitivity [1/degCA] (retarding raises soot).
    sigma_m : float
        Mass-specific extinction of soot [m^2/g] (range 5-10; 10 chosen, see module docstring).
    l_a : float
        Effective optical path of the opacimeter [m].
    """

    ei_n0: float = 40.0
    k_o: float = 50.0
    k_theta: float = 0.05
    a_p: float = 0.3
    k_t: float = 0.008
    t_im0: float = 300.6
    a_u: float = 0.2
    u_ref: float = 150.0
    x_oc: float = X_OC
    ei_s_floor: float = 0.01
    ei_s0: float = 0.08
    k_lambda: float = 3.5
    lambda_ref: float = 2.0
    b_p: float = 1.2
    k_theta_s: float = 0.06
    sigma_m: float = 10.0
    l_a: float = 0.43

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not math.isfinite(value):
                raise ConfigurationError(f"EM1Coefficients.{name} must be finite, got {value!r}")
        for name in ("ei_n0", "u_ref", "x_oc", "ei_s0", "sigma_m", "l_a", "t_im0"):
            if getattr(self, name) <= 0:
                raise ConfigurationError(f"EM1Coefficients.{name} must be > 0, got {getattr(self, name)!r}")
        if self.ei_s_floor < 0:
            raise ConfigurationError(f"EM1Coefficients.ei_s_floor must be >= 0, got {self.ei_s_floor!r}")


# --------------------------------------------------------------------------------------------------
# unit conversions (vectorised)


def nox_ppm_from_gps(nox_gps, W_eo):
    r"""NOx molar ppm (wet, as NO2): :math:`10^6 (\dot m/46.0055)/(10^3 W_{eo}/28.7)`.

    Parameters
    ----------
    nox_gps : array_like
        NOx mass flow [g/s].
    W_eo : array_like
        Exhaust (cylinder-out) mass flow [kg/s], > 0.
    """
    W = np.maximum(np.asarray(W_eo, dtype=float), 1e-12)
    return 1e6 * (np.asarray(nox_gps, dtype=float) / M_NO2) / (W * 1e3 / M_EXHAUST)


def soot_mgm3_from_gps(soot_gps, W_eo):
    r"""Soot concentration at 0 degC, 1 atm [mg/m^3]: :math:`10^3 \dot m_{soot}/(W_{eo}/1.293)`."""
    W = np.maximum(np.asarray(W_eo, dtype=float), 1e-12)
    return 1e3 * np.asarray(soot_gps, dtype=float) / (W / RHO_EXHAUST_NORMAL)


def opacity_from_mgm3(c_mgm3, sigma_m: float = 10.0, l_a: float = 0.43):
    r"""Opacity [%] by Beer-Lambert: :math:`100(1-e^{-\sigma_m C L_A})`, C converted to g/m^3."""
    c = np.asarray(c_mgm3, dtype=float) * 1e-3
    return 100.0 * (1.0 - np.exp(-sigma_m * c * l_a))


def mgm3_from_opacity(opacity_pct, sigma_m: float = 10.0, l_a: float = 0.43):
    """Inverse of :func:`opacity_from_mgm3` (opacity in [0, 100) %)."""
    n = np.asarray(opacity_pct, dtype=float)
    return -1e3 * np.log1p(-n / 100.0) / (sigma_m * l_a)


def mgm3_from_fsn(fsn):
    r"""AVL correlation :math:`C\,[\mathrm{mg/m^3}] = \frac{1}{0.405}\,4.95\,FSN\,e^{0.38\,FSN}`."""
    f = np.asarray(fsn, dtype=float)
    return (4.95 / 0.405) * f * np.exp(0.38 * f)


def fsn_from_mgm3(c_mgm3):
    """Filter smoke number from concentration: exact inverse of :func:`mgm3_from_fsn` (Newton, C >= 0).

    The correlation is quoted as valid for FSN up to about 8; larger values are returned unclipped.
    """
    c = np.maximum(np.asarray(c_mgm3, dtype=float), 0.0)
    a = 4.95 / 0.405
    # g(f) = a f e^{0.38 f} - c is convex increasing; Newton from the linearised guess converges from
    # above after the first step.  Start at the log-form guess to stay in the quadratic region.
    f = np.log1p(0.38 * c / a) / 0.38
    for _ in range(50):
        e = np.exp(0.38 * f)
        g = a * f * e - c
        dg = a * e * (1.0 + 0.38 * f)
        step = g / dg
        f = np.maximum(f - step, 0.0)
        if np.all(np.abs(step) <= 1e-13 * (1.0 + np.abs(f))):
            break
    return f


def brake_specific(gps, M_e, n_e):
    r"""Brake-specific emission [g/kWh]: :math:`\dot m\cdot 3.6\cdot10^6/(M_e\,\pi n_e/30)`.

    NaN where the brake power is not positive (motoring, idle at zero torque).
    """
    P = np.asarray(M_e, dtype=float) * np.pi * np.asarray(n_e, dtype=float) / 30.0
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(P > 0, np.asarray(gps, dtype=float) * 3.6e6 / np.where(P > 0, P, 1.0), np.nan)


# --------------------------------------------------------------------------------------------------
# the emission head


class EM1:
    r"""EM-1 emission head (spec section 7.2; **ASSUMED** structure and coefficients).

    A callable object: ``EM1()(signals)`` maps plant signals (names in :data:`REQUIRED_INPUTS`, optional
    ``p_rail_bar``, ``soi_deg``, ``M_e``) to emission signals, vectorised over arrays of any broadcastable
    shape (time-major traces, batches of operating points).

    Parameters
    ----------
    coeffs : EM1Coefficients
        Model coefficients.
    fsn : bool
        Also output ``soot_fsn`` (filter smoke number, AVL correlation).
    brake_specific : bool
        Also output ``nox_gkwh`` and ``soot_gkwh`` (needs ``M_e``; NaN where the brake power <= 0).

    Notes
    -----
    Outputs: ``nox_ppm`` [ppm], ``nox_gps`` [g/s], ``ei_nox_gkg`` [g/kg], ``soot_pct`` [% opacity],
    ``soot_mgm3`` [mg/m^3], ``soot_gps`` [g/s], ``ei_soot_gkg`` [g/kg].  See the module docstring for the
    equations; the fuel-path factors are 1 when ``p_rail_bar``/``soi_deg`` are absent.
    """

    name = "EM-1"
    assumption = ASSUMPTION

    def __init__(self, coeffs: EM1Coefficients | None = None, *, fsn: bool = False,
                 brake_specific: bool = False) -> None:
        if coeffs is None:
            coeffs = EM1Coefficients()
        if not isinstance(coeffs, EM1Coefficients):
            raise ConfigurationError(f"coeffs must be an EM1Coefficients, got {type(coeffs).__name__}")
        self.coeffs = coeffs
        self.fsn = bool(fsn)
        self.brake_specific = bool(brake_specific)
        outs = [
            SignalSpec("nox_ppm", "ppm", 500.0),
            SignalSpec("nox_gps", "g/s", 0.2),
            SignalSpec("ei_nox_gkg", "g/kg", 30.0),
            SignalSpec("soot_pct", "%", 2.0),
            SignalSpec("soot_mgm3", "mg/m3", 3.0),
            SignalSpec("soot_gps", "g/s", 1e-3),
            SignalSpec("ei_soot_gkg", "g/kg", 0.1),
        ]
        if self.fsn:
            outs.append(SignalSpec("soot_fsn", "FSN", 0.2))
        if self.brake_specific:
            outs += [SignalSpec("nox_gkwh", "g/kWh", 5.0), SignalSpec("soot_gkwh", "g/kWh", 0.02)]
        self.outputs: tuple[SignalSpec, ...] = tuple(outs)
        self.inputs: tuple[SignalSpec, ...] = INPUT_SPECS

    def __repr__(self) -> str:
        return f"EM1(coeffs={self.coeffs!r}, fsn={self.fsn}, brake_specific={self.brake_specific})"

    def _get(self, signals: Mapping[str, np.ndarray], name: str) -> np.ndarray:
        try:
            value = signals[name]
        except KeyError:
            raise ConfigurationError(
                f"EM-1 needs the input signal {name!r}; got {sorted(signals)}; required: "
                f"{list(REQUIRED_INPUTS)}") from None
        return np.asarray(value, dtype=float)

    def emission_indices(self, signals: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """NOx and soot emission indices [g/kg fuel] (see the class docstring)."""
        c = self.coeffs
        u = np.maximum(self._get(signals, "u_delta"), 0.0)
        n = self._get(signals, "n_e")
        x_o = self._get(signals, "X_Oim")
        lam = self._get(signals, "lambda_O")
        t_im = self._get(signals, "T_im")
        p0 = rail_pressure_map(n, u)
        th0 = soi_map(n, u)
        p = np.asarray(signals["p_rail_bar"], dtype=float) if "p_rail_bar" in signals else p0
        th = np.asarray(signals["soi_deg"], dtype=float) if "soi_deg" in signals else th0
        if np.any(np.asarray(p) <= 0):
            raise ConfigurationError("p_rail_bar must be > 0 bar")
        ratio = p / p0
        d_th = th - th0
        ei_nox = (c.ei_n0 * np.exp(c.k_o * (x_o - c.x_oc)) * np.exp(-c.k_theta * d_th)
                  * ratio ** c.a_p * np.exp(c.k_t * (t_im - c.t_im0)) * (u / c.u_ref) ** c.a_u)
        with np.errstate(over="ignore"):
            smoke = np.exp(-c.k_lambda * (lam - c.lambda_ref))
        ei_soot = (c.ei_s_floor + c.ei_s0 * smoke) * ratio ** (-c.b_p) * np.exp(c.k_theta_s * d_th)
        return ei_nox, ei_soot

    def __call__(self, signals: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Evaluate EM-1 on ``signals``; returns a dict with the names of :attr:`outputs`."""
        c = self.coeffs
        ei_nox, ei_soot = self.emission_indices(signals)
        w_f = np.maximum(self._get(signals, "W_f"), 0.0)
        w_eo = self._get(signals, "W_eo")
        try:
            shape = np.broadcast_shapes(np.shape(ei_nox), np.shape(w_f), np.shape(w_eo))
        except ValueError as exc:
            raise DimensionError(f"EM-1 input signals do not broadcast: {exc}") from None
        nox_gps = ei_nox * w_f          # g/kg * kg/s = g/s
        soot_gps = ei_soot * w_f
        soot_mgm3 = soot_mgm3_from_gps(soot_gps, w_eo)
        out = {
            "nox_ppm": nox_ppm_from_gps(nox_gps, w_eo),
            "nox_gps": nox_gps,
            "ei_nox_gkg": ei_nox,
            "soot_pct": opacity_from_mgm3(soot_mgm3, c.sigma_m, c.l_a),
            "soot_mgm3": soot_mgm3,
            "soot_gps": soot_gps,
            "ei_soot_gkg": ei_soot,
        }
        if self.fsn:
            out["soot_fsn"] = fsn_from_mgm3(soot_mgm3)
        if self.brake_specific:
            m_e = self._get(signals, "M_e")
            n_e = self._get(signals, "n_e")
            out["nox_gkwh"] = brake_specific(nox_gps, m_e, n_e)
            out["soot_gkwh"] = brake_specific(soot_gps, m_e, n_e)
        return {k: np.broadcast_to(v, shape).copy() if np.shape(v) != shape else v for k, v in out.items()}


# --------------------------------------------------------------------------------------------------
# sensor dynamics


@dataclass(frozen=True)
class SensorChannel:
    r"""One sensor: transport delay ``delay_s`` [s] and first-order lag ``tau_s`` [s].

    .. math:: \tau\,\dot y(t) + y(t) = u(t - d)
    """

    delay_s: float
    tau_s: float

    def __post_init__(self) -> None:
        for name in ("delay_s", "tau_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigurationError(f"SensorChannel.{name} must be a finite number >= 0, got {v!r}")


#: NOx analyser / sensor: 0.2 s transport delay, tau 0.7 s (**ASSUMED typical**, spec section 7.2).
NOX_SENSOR = SensorChannel(0.2, 0.7)
#: Opacimeter: 0.2 s transport delay, tau 0.15 s (**ASSUMED typical**, spec section 7.2).
OPACIMETER = SensorChannel(0.2, 0.15)


def default_channels() -> dict[str, SensorChannel]:
    """Return the default sensor of every EM-1 output that an analyser measures."""
    return {
        "nox_ppm": NOX_SENSOR,
        "nox_gps": NOX_SENSOR,
        "soot_pct": OPACIMETER,
        "soot_mgm3": OPACIMETER,
        "soot_gps": OPACIMETER,
    }


MEAS_SUFFIX = "_meas"


@dataclass
class SensorDynamics:
    r"""Transport delay plus first-order lag per signal; true in, measured (``NAME_meas``) out.

    For each channel, :math:`\tau\dot y + y = u(t-d)`.  Discretisation (the same in :meth:`step` and
    :meth:`apply`, so both give identical results): the input is taken piecewise linear between its
    samples and held at the initial value before the first one; the delayed input
    :math:`v_k = u(t_k - d)` is interpolated in the sample history, and the lag is integrated exactly
    for a :math:`v` linear between :math:`v_k` and :math:`v_{k+1}` (first-order hold):

    .. math::

        y_{k+1} = a\,y_k + (1-a)\,v_k + (v_{k+1}-v_k)\big(1 - \tfrac{\tau}{h}(1-a)\big),
        \qquad a = e^{-h/\tau},\ h = t_{k+1}-t_k

    (:math:`\tau = 0`: :math:`y_{k+1} = v_{k+1}`).  This is exact for piecewise-linear inputs when the
    delay is a multiple of the step.

    Parameters
    ----------
    channels : Mapping[str, SensorChannel], optional
        Sensor per signal name; default :func:`default_channels` (NOx and opacimeter, ASSUMED).
    """

    channels: dict[str, SensorChannel] = field(default_factory=default_channels)

    def __post_init__(self) -> None:
        self.channels = dict(self.channels)
        for k, v in self.channels.items():
            if not isinstance(v, SensorChannel):
                raise ConfigurationError(f"channel {k!r} must be a SensorChannel, got {type(v).__name__}")
        self._t: float | None = None
        self._hist_t: list[float] = []
        self._hist_u: dict[str, list[np.ndarray]] = {}
        self._y: dict[str, np.ndarray] = {}
        self._v: dict[str, np.ndarray] = {}

    @property
    def outputs(self) -> tuple[str, ...]:
        """Names of the measured signals."""
        return tuple(k + MEAS_SUFFIX for k in self.channels)

    def _pick(self, values: Mapping[str, np.ndarray], what: str) -> dict[str, np.ndarray]:
        missing = [k for k in self.channels if k not in values]
        if missing:
            raise ConfigurationError(f"SensorDynamics.{what}: missing signals {missing}; got {sorted(values)}")
        return {k: np.array(values[k], dtype=float) for k in self.channels}

    # streaming form -----------------------------------------------------------------------------
    def reset(self, initial: Mapping[str, np.ndarray], t0: float = 0.0) -> dict[str, np.ndarray]:
        """Start at steady state: every sensor reads ``initial`` and its history holds it before ``t0``."""
        vals = self._pick(initial, "reset")
        self._t = float(t0)
        self._hist_t = [self._t]
        self._hist_u = {k: [v] for k, v in vals.items()}
        self._y = {k: v.copy() for k, v in vals.items()}
        self._v = {k: v.copy() for k, v in vals.items()}
        return {k + MEAS_SUFFIX: v.copy() for k, v in self._y.items()}

    def step(self, values: Mapping[str, np.ndarray], dt: float) -> dict[str, np.ndarray]:
        """Advance by ``dt`` [s]; ``values`` are the true signals at the new time; returns measured ones."""
        if self._t is None:
            raise ConfigurationError("SensorDynamics.step called before reset(initial)")
        if not (math.isfinite(dt) and dt > 0):
            raise ConfigurationError(f"SensorDynamics.step: dt must be > 0, got {dt!r}")
        vals = self._pick(values, "step")
        t_new = self._t + float(dt)
        self._hist_t.append(t_new)
        ht = np.asarray(self._hist_t)
        out = {}
        for k, ch in self.channels.items():
            hist = self._hist_u[k]
            hist.append(vals[k])
            v_new = _interp_hist(t_new - ch.delay_s, ht, np.asarray(hist))
            self._y[k] = _lag_update(self._y[k], self._v[k], v_new, dt, ch.tau_s)
            self._v[k] = v_new
            out[k + MEAS_SUFFIX] = self._y[k].copy()
        self._t = t_new
        # prune history older than needed (keep one sample before t - max delay)
        d_max = max((ch.delay_s for ch in self.channels.values()), default=0.0)
        cut = int(np.searchsorted(ht, t_new - d_max, side="right")) - 2
        if cut > 0:
            del self._hist_t[:cut]
            for hist in self._hist_u.values():
                del hist[:cut]
        return out

    # batch form ---------------------------------------------------------------------------------
    def apply(self, t, values: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Measured traces for whole true traces ``values[name]`` of shape ``(T, ...)`` on times ``t``.

        ``values[name][0]`` is taken as the steady state before ``t[0]`` (as :meth:`reset`).  Returns
        ``{name + '_meas': (T, ...)}``; identical to ``reset(values[0])`` followed by ``step`` calls.
        """
        t = np.asarray(t, dtype=float)
        if t.ndim != 1 or t.size < 1:
            raise DimensionError(f"SensorDynamics.apply: t must be 1-D and non-empty, got shape {t.shape}")
        if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
            raise ConfigurationError("SensorDynamics.apply: t must be finite and strictly increasing")
        vals = self._pick(values, "apply")
        out = {}
        for k, ch in self.channels.items():
            u = vals[k]
            if u.shape[:1] != t.shape:
                raise DimensionError(f"SensorDynamics.apply: {k!r} has shape {u.shape}, expected ({t.size}, ...)")
            v = _interp_hist(t - ch.delay_s, t, u)
            y = np.empty_like(v)
            y[0] = u[0]
            h = np.diff(t)
            if ch.tau_s == 0:
                y[1:] = v[1:]
            else:
                a = np.exp(-h / ch.tau_s)
                c1 = (1.0 - a)
                c2 = 1.0 - ch.tau_s / h * (1.0 - a)
                extra = (1,) * (v.ndim - 1)
                a = a.reshape(-1, *extra)
                c1 = c1.reshape(-1, *extra)
                c2 = c2.reshape(-1, *extra)
                forcing = c1 * v[:-1] + c2 * (v[1:] - v[:-1])
                if np.allclose(h, h[0], rtol=0, atol=1e-12 * max(1.0, abs(t[-1]))) and v.ndim == 1:
                    from scipy.signal import lfilter  # lazy: only the batch form needs it

                    y[1:], _ = lfilter([1.0], [1.0, -a[0]], forcing, zi=[a[0] * y[0]])
                else:
                    for i in range(t.size - 1):
                        y[i + 1] = a[i] * y[i] + forcing[i]
            out[k + MEAS_SUFFIX] = y
        return out


def _interp_hist(tq, ht: np.ndarray, hu: np.ndarray):
    """Linear interpolation of samples ``hu`` (first axis = time ``ht``) at ``tq``; held outside."""
    tq = np.asarray(tq, dtype=float)
    if hu.ndim == 1:
        return np.interp(tq, ht, hu)
    flat = hu.reshape(hu.shape[0], -1)
    res = np.stack([np.interp(tq, ht, flat[:, j]) for j in range(flat.shape[1])], axis=-1)
    return res.reshape(tq.shape + hu.shape[1:])


def _lag_update(y, v0, v1, h: float, tau: float):
    if tau == 0:
        return np.array(v1, dtype=float)
    a = math.exp(-h / tau)
    return a * y + (1.0 - a) * v0 + (v1 - v0) * (1.0 - tau / h * (1.0 - a))


def measure(t, truth: Mapping[str, np.ndarray], sensors: SensorDynamics | None = None) -> dict[str, np.ndarray]:
    """Return the true and the measured traces together: ``truth`` plus ``sensors.apply(t, truth)``."""
    sensors = SensorDynamics() if sensors is None else sensors
    out = dict(truth)
    out.update(sensors.apply(t, {k: truth[k] for k in sensors.channels}))
    return out


__all__ = [
    "ASSUMPTION",
    "EM1",
    "EM1Coefficients",
    "NOX_SENSOR",
    "OPACIMETER",
    "REQUIRED_INPUTS",
    "OPTIONAL_INPUTS",
    "SensorChannel",
    "SensorDynamics",
    "brake_specific",
    "default_channels",
    "fsn_from_mgm3",
    "measure",
    "mgm3_from_fsn",
    "mgm3_from_opacity",
    "nox_ppm_from_gps",
    "opacity_from_mgm3",
    "soot_mgm3_from_gps",
]
