r"""Fuel-path maps: rail (injection) pressure and main start of injection (**ASSUMED**).

The Wahlstrom-Eriksson plant has no fuel path; the paper's FNN needs injection pressure and main
injection timing, so lmpc adds smooth ECU-like maps of engine speed and injected fuel
(plant spec section 6).  These maps are assumptions anchored to public facts about the Scania XPI
common rail (up to 2400 bar) and typical heavy-duty calibrations, not data of any real engine.

With :math:`\tilde n = (n_e - 500)/1500` and :math:`\tilde q = u_\delta / 250`:

.. math::

    p_{rail}\,[\mathrm{bar}] = \mathrm{sat}\big(500 + 1700\,(0.35\,\tilde n + 0.65\,\tilde q),\ 500,\ 2400\big)

    \theta_{SOI}\,[^\circ\mathrm{CA\ ATDC}] = -(3 + 7\,\tilde n) + 2\,\tilde q

A dynamometer mapping perturbs both around the map: :class:`FuelPath` carries offsets that are added to
the map values.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ASSUMPTION = "fuel-path maps (rail pressure, SOI) are ASSUMED, plant spec section 6"


def rail_pressure_map(n_e, u_delta):
    """Nominal rail pressure [bar] for engine speed ``n_e`` [rpm] and fuel ``u_delta`` [mg/stroke]."""
    n = (np.asarray(n_e, dtype=float) - 500.0) / 1500.0
    q = np.asarray(u_delta, dtype=float) / 250.0
    return np.clip(500.0 + 1700.0 * (0.35 * n + 0.65 * q), 500.0, 2400.0)


def soi_map(n_e, u_delta):
    """Nominal main start of injection [deg CA ATDC, negative = before TDC]."""
    n = (np.asarray(n_e, dtype=float) - 500.0) / 1500.0
    q = np.asarray(u_delta, dtype=float) / 250.0
    return -(3.0 + 7.0 * n) + 2.0 * q


@dataclass
class FuelPath:
    """The fuel-path maps plus offsets (a mapping experiment moves rail pressure and timing off the map).

    ``p_rail = rail_pressure_map(n_e, u_delta) + dp_rail_bar`` (clipped to 300..2500 bar),
    ``soi = soi_map(n_e, u_delta) + dsoi_deg``.
    """

    dp_rail_bar: float = 0.0
    dsoi_deg: float = 0.0

    def __call__(self, n_e, u_delta):
        """Return ``(p_rail [bar], soi [deg])`` at ``n_e`` [rpm] and ``u_delta`` [mg/stroke], offsets applied."""
        p_rail = np.clip(rail_pressure_map(n_e, u_delta) + self.dp_rail_bar, 300.0, 2500.0)
        soi = soi_map(n_e, u_delta) + self.dsoi_deg
        return p_rail, soi
