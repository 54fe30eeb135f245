"""Issue 15: fuzz the user-facing inputs -- cycle CSV, scenario TOML, model manifests (hypothesis).

For every generated input the loader either succeeds or raises an lmpc error (a clear message naming the file,
row, column, key or field); no other exception (a traceback) may escape.
"""

from __future__ import annotations

import json
import math
import shutil
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lmpc.errors import LmpcError

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow],
                    derandomize=True)

_CELL = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-10**6, 10**6).map(str),
    st.sampled_from(["", "M", "m", "nan", "inf", "-", "1e9", "0x10", "1,5", "  ", "#", '"1"', "1e-400", "1e400"]),
    st.text(max_size=6),
)
_COLUMNS = ["time_s", "speed_rpm", "torque_nm", "torque_pct", "fuel_mg", "motoring", "t", "speed_pct", "x"]


def _check(load, path):
    try:
        load(path)
    except LmpcError as exc:
        assert str(exc).strip(), "an lmpc error must carry a message"


@st.composite
def csv_texts(draw):
    cols = draw(st.lists(st.sampled_from(_COLUMNS), min_size=0, max_size=5))
    sep = draw(st.sampled_from([",", ";", "\t", " "]))
    n = draw(st.integers(0, 6))
    rows = [sep.join(draw(st.lists(_CELL, min_size=0, max_size=len(cols) + 1))) for _ in range(n)]
    if draw(st.booleans()):      # a plausible, increasing time column to reach the deeper checks
        rows = [sep.join([str(0.1 * k)] + draw(st.lists(_CELL, min_size=len(cols) - 1, max_size=len(cols) - 1))
                         if cols else [str(k)]) for k in range(n)]
    text = "\n".join([sep.join(cols)] + rows)
    return text.encode("utf-8") if draw(st.booleans()) else draw(st.binary(max_size=64)) + text.encode("latin-1", "replace")


@SETTINGS
@given(csv_texts())
def test_cycle_csv_fuzz(data):
    from lmpc.cycles import load_cycle

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "cycle.csv"
        p.write_bytes(data)
        _check(load_cycle, p)


# ---------------------------------------------------------------------------------------------- TOML
def _toml_key(k: str) -> str:
    return k if k and all(c.isalnum() or c in "_-" for c in k) and k.isascii() else json.dumps(k)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"


_SCALAR = st.one_of(st.booleans(), st.integers(-10**9, 10**9), st.floats(allow_nan=True, allow_infinity=True),
                    st.text(max_size=8), st.sampled_from(["empc", "baseline", "rti", "ipopt", "osqp", "B"]))
_VALUE = st.recursive(_SCALAR, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                       st.dictionaries(st.sampled_from(["a", "tol", "bogus", "N"]),
                                                                       inner, max_size=3)), max_leaves=6)
_KEYS = {"scenario": ["name", "description", "controller", "bogus"],
         "empc": ["alpha", "beta", "gamma", "eta", "zeta", "R", "N", "variant", "solver", "soot_constraint", "dt",
                  "ipopt_options", "solver_options", "fallback", "du_max", "bogus"],
         "limits": ["soot_limit_pct", "soot_limit_exceedance", "bogus"], "bogus": ["x"]}


@st.composite
def toml_docs(draw):
    if draw(st.integers(0, 9)) == 0:
        return draw(st.binary(max_size=80))
    lines = []
    for sec in draw(st.lists(st.sampled_from(sorted(_KEYS)), unique=True, max_size=4)):
        lines.append(f"[{sec}]")
        for k in draw(st.lists(st.sampled_from(_KEYS[sec]), unique=True, max_size=5)):
            lines.append(f"{_toml_key(k)} = {_toml_value(draw(_VALUE))}")
    return "\n".join(lines).encode("utf-8")


@SETTINGS
@given(toml_docs())
def test_scenario_toml_fuzz(data):
    from lmpc.sim.scenarios import load_scenario

    def load(p):
        sc = load_scenario(str(p))
        if not sc.is_baseline:
            sc.empc_config()

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "scenario.toml"
        p.write_bytes(data)
        _check(load, p)


# ---------------------------------------------------------------------------------------------- manifests
@pytest.fixture(scope="module")
def rnn_copy():
    from lmpc.nn.artifact import default_model_dir

    d = Path(tempfile.mkdtemp(prefix="lmpc-fuzz-"))
    shutil.copytree(default_model_dir("rnn"), d / "rnn")
    yield d / "rnn", json.loads((d / "rnn" / "manifest.json").read_text())
    shutil.rmtree(d, ignore_errors=True)


def _paths(obj, prefix=()):
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj[:3]):
            yield from _paths(v, prefix + (i,))


_JSON = st.recursive(st.one_of(st.none(), st.booleans(), st.integers(-5, 10**6), st.floats(allow_nan=True),
                               st.text(max_size=5)),
                     lambda inner: st.one_of(st.lists(inner, max_size=3), st.dictionaries(st.text(max_size=3), inner,
                                                                                           max_size=2)), max_leaves=4)


@SETTINGS
@given(data=st.data())
def test_model_manifest_fuzz(rnn_copy, data):
    from lmpc.nn.artifact import load_model

    d, manifest = rnn_copy
    paths = [p for p in _paths(manifest) if p and p[0] not in ("metrics", "training", "versions")]
    man = json.loads(json.dumps(manifest))
    for _ in range(data.draw(st.integers(1, 3))):
        path = data.draw(st.sampled_from(paths))
        obj = man
        try:
            for k in path[:-1]:
                obj = obj[k]
            if data.draw(st.booleans()) and isinstance(obj, dict):
                obj.pop(path[-1], None)
            else:
                obj[path[-1]] = data.draw(_JSON)
        except (KeyError, IndexError, TypeError):
            pass
    raw = json.dumps(man).encode() if data.draw(st.integers(0, 7)) else data.draw(st.binary(max_size=40))
    (d / "manifest.json").write_bytes(raw)
    try:
        _check(load_model, d)
    finally:
        (d / "manifest.json").write_text(json.dumps(manifest))
