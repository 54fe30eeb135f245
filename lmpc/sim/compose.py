"""The case composition pieces the loop, real time and the studies share.

The shipped RNN with the EMPC's input partition, the supervisor of a scenario (the look-up-table baseline
:class:`~lmpc.control.baseline.MapSupervisor` or an EMPC), and the loop's emission head (FNN or EM-1 on the
plant outputs).

They live in ``sim/`` (the floor that composes plant, emission head and controllers) so that
:mod:`lmpc.sim.realtime` does not import the studies above it; :mod:`lmpc.studies.reproduce` re-exports them.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from ..errors import ConfigurationError
from .scenarios import Scenario

__all__ = ["EmissionHead", "default_rnn", "make_supervisor"]


def default_rnn():
    """Return the shipped RNN (``lmpc/resources/models/rnn``) with the EMPC's input partition."""
    from ..nn.artifact import default_model_dir, load_rnn

    d = default_model_dir("rnn")
    if not (d / "manifest.json").is_file():
        raise ConfigurationError(f"the trained RNN is not shipped at {d} (no manifest.json there); train it with "
                                 "the data pipeline (lmpc models ...) or pass model=")
    m = load_rnn(d)
    return m.with_inputs(["p_im_kpa", "chi_egr", "w_inj_mg"], ["speed_rpm"])


def make_supervisor(scenario: Scenario, model: Any, maps: Any, **overrides: Any):
    """Build the supervisor of a scenario.

    Returns :class:`~lmpc.control.baseline.MapSupervisor` (the look-up tables, "w/o EMPC") for the baseline,
    else an :class:`~lmpc.control.empc.EconomicMPC` of ``model`` with the scenario's configuration.
    """
    if scenario.is_baseline:
        from ..control.baseline import MapSupervisor

        return MapSupervisor(maps)
    from ..control.empc import EconomicMPC

    return EconomicMPC(model, maps, scenario.empc_config(**overrides))


class EmissionHead:
    r"""The loop's emission head: plant outputs -> ``{"nox_ppm", "soot_pct"}`` of the FNN (or EM-1).

    ``head`` is ``"fnn"`` (the shipped ``lmpc/resources/models/fnn``, the paper's "GT-Power + FNN" plant), ``"em1"`` (the
    ASSUMED EM-1 correlations) or a head object (:func:`lmpc.engine.hifi.evaluate_head`).  The last
    evaluation is cached on the plant signals: the loop logs the emissions at every 20 ms and the EMPC
    measures them at every 0.1 s on the same plant outputs, so each instant is evaluated once.
    """

    #: plant signals the heads read (FNN: :data:`lmpc.engine.hifi._PLANT_SIGNALS`; EM-1 adds the gas states)
    _KEY_SKIP = ("x",)

    def __init__(self, head: Any = "fnn") -> None:
        from ..engine.fuelpath import FuelPath

        if isinstance(head, str):
            key = head.lower()
            if key == "fnn":
                from ..nn.artifact import default_model_dir, load_fnn

                d = default_model_dir("fnn")
                if not (d / "manifest.json").is_file():
                    raise ConfigurationError(f"the FNN emission head is not shipped at {d} (no manifest.json there);"
                                             " train it (lmpc models ...) or run with --emissions em1")
                head, self.name = load_fnn(d), "fnn"
            elif key in ("em1", "em-1"):
                from ..engine.emissions import EM1

                head, self.name = EM1(), "em1"
            else:
                raise ConfigurationError(f"emission head must be 'fnn', 'em1' or a head object, got {head!r}")
        else:
            self.name = type(head).__name__
        self.head = head
        self.fuel_path = FuelPath()
        self._keys: tuple[str, ...] | None = None
        self._last_key: tuple[float, ...] | None = None
        self._last: dict[str, float] = {}
        self.evaluations = 0

    def __call__(self, y: Mapping[str, Any]) -> dict[str, float]:
        """Return ``{"nox_ppm", "soot_pct"}`` of the emission head at the plant outputs ``y`` (cached while ``y`` repeats)."""
        from ..engine.hifi import evaluate_head

        if self._keys is None:
            self._keys = tuple(k for k in y if k not in self._KEY_SKIP and np.ndim(y[k]) == 0)
        key = tuple(y[k] for k in self._keys)
        if key != self._last_key:
            e = evaluate_head(self.head, y, self.fuel_path)
            self._last = {"nox_ppm": float(e["nox_ppm"][0]), "soot_pct": float(e["soot_pct"][0])}
            self._last_key = key
            self.evaluations += 1
        return dict(self._last)

    def __repr__(self) -> str:
        return f"EmissionHead({self.name})"
