"""The packages made from multi-concept modules keep one public namespace: ``lmpc.cycles`` and
``lmpc.data.generate`` export every name of their ``__all__``, each defined once in one submodule, and the
names the docs use resolve."""

from __future__ import annotations

import importlib
import inspect
import pkgutil

import pytest

PACKAGES = {
    "lmpc.cycles": ("drive_cycle", "envelope", "files", "regulatory", "case_study", "seeded", "user_csv", "load"),
    "lmpc.data.generate": ("common", "steady", "transient", "dyno", "rnn"),
}


@pytest.mark.parametrize("name", sorted(PACKAGES))
def test_package_exports_its_all_from_its_submodules(name):
    pkg = importlib.import_module(name)
    subs = {m.name for m in pkgutil.iter_modules(pkg.__path__)}
    assert subs == set(PACKAGES[name])
    assert len(pkg.__all__) == len(set(pkg.__all__))
    for attr in pkg.__all__:
        obj = getattr(pkg, attr)                     # AttributeError = a name lost in the split
        if inspect.isclass(obj) or inspect.isfunction(obj):
            home = obj.__module__
            assert home.startswith(name + "."), f"{name}.{attr} is defined in {home}"
            assert getattr(importlib.import_module(home), attr) is obj


def test_every_public_definition_has_one_home():
    """A class or function is defined in one submodule; the others import it (no copies)."""
    for name, subs in PACKAGES.items():
        seen: dict[str, str] = {}
        for sub in subs:
            mod = importlib.import_module(f"{name}.{sub}")
            for attr, obj in vars(mod).items():
                if (inspect.isclass(obj) or inspect.isfunction(obj)) and obj.__module__ == mod.__name__:
                    assert attr not in seen, f"{attr} defined in both {seen[attr]} and {mod.__name__}"
                    seen[attr] = mod.__name__


@pytest.mark.parametrize("dotted", [
    "lmpc.cycles.load_cycle", "lmpc.cycles.DriveCycle", "lmpc.cycles.Envelope", "lmpc.cycles.CaseStudySpec",
    "lmpc.cycles.seeded_trace", "lmpc.cycles.read_whtc_table", "lmpc.cycles.PLANT_N_MAX", "lmpc.cycles.FTP_HELP",
    "lmpc.data.generate.generate_dyno", "lmpc.data.generate.generate_rnn_traces", "lmpc.data.generate.DynoConfig",
    "lmpc.data.generate.RNNDataConfig", "lmpc.data.generate.NoiseModel", "lmpc.data.generate.simulate_closed_loop",
    "lmpc.data.generate.load_traces", "lmpc.control.baseline.MapSupervisor",
])
def test_documented_names_resolve(dotted):
    mod, _, attr = dotted.rpartition(".")
    assert hasattr(importlib.import_module(mod), attr)


def test_the_duplicate_supervisor_is_gone():
    import lmpc.sim.compose as compose
    import lmpc.studies.reproduce as reproduce

    assert not hasattr(compose, "BaselineSupervisor") and not hasattr(reproduce, "BaselineSupervisor")
    from lmpc.control.baseline import MapSupervisor
    from lmpc.data.generate import ExcitedMapSupervisor

    assert isinstance(ExcitedMapSupervisor(None, {"dp_im_kpa": [0.0], "dchi": [0.0], "fuel_factor": [1.0]}).base,
                      MapSupervisor)
