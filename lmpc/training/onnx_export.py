"""ONNX export of the FNN and the RNN one-step map.

The graphs are built with the ``onnx`` helper API from the NumPy runtime weights (no torch needed, the
graph is exactly the runtime's equations).

Graphs (opset 17, float64, dynamic batch dimension ``N``):

* FNN: input ``v [N, 10]`` -> ``y [N, 2]``:
  ``(v - in_offset) / in_scale -> (MatMul W_i^T, Add b_i, Relu) x L -> * out_scale + out_offset``.
* RNN: inputs ``x [N, 2]``, ``v [N, 4]`` (paper order) -> ``x_next [N, 2]``:
  ``Concat(x, v) -> (s - offset) / scale -> (MatMul, Add, Tanh) x 3 -> * x_scale + x_offset``.

:func:`verify_onnx` checks the file with ``onnx.checker`` and compares its outputs, evaluated by
onnxruntime (``pip install onnxruntime``; lmpc's ``[onnx]`` extra), with the runtime model.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import ConfigurationError
from ..io import atomic_path
from ..nn.fnn import FNN
from ..nn.rnn import RNN

__all__ = ["export_onnx", "evaluate_onnx", "verify_onnx", "OPSET"]

OPSET = 17


def _graph(model: FNN | RNN):
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    inits = []
    nodes = []

    def const(name: str, a) -> str:
        inits.append(numpy_helper.from_array(np.asarray(a, dtype=np.float64), name=name))
        return name

    D = TensorProto.DOUBLE
    if isinstance(model, FNN):
        inputs = [helper.make_tensor_value_info("v", D, ["N", model.sizes[0]])]
        outputs = [helper.make_tensor_value_info("y", D, ["N", model.sizes[-1]])]
        cur = "v"
        off, sc = model.in_offset, model.in_scale
        act = "Relu"
        out_off, out_sc = model.out_offset, model.out_scale
        last_act = model.output_relu
        out_name = "y"
    elif isinstance(model, RNN):
        inputs = [helper.make_tensor_value_info("x", D, ["N", model.nx]),
                  helper.make_tensor_value_info("v", D, ["N", model.nv])]
        outputs = [helper.make_tensor_value_info("x_next", D, ["N", model.nx])]
        nodes.append(helper.make_node("Concat", ["x", "v"], ["s0_raw"], axis=1))
        cur = "s0_raw"
        off = np.concatenate([model.x_offset, model.v_offset])
        sc = np.concatenate([model.x_scale, model.v_scale])
        act = "Tanh"
        out_off, out_sc = model.x_offset, model.x_scale
        last_act = True
        out_name = "x_next"
    else:
        raise ConfigurationError(f"export_onnx: expected an lmpc.nn FNN or RNN, got {type(model).__name__}")
    nodes.append(helper.make_node("Sub", [cur, const("in_offset", off)], ["s0_c"]))
    nodes.append(helper.make_node("Div", ["s0_c", const("in_scale", sc)], ["s0"]))
    cur = "s0"
    L = len(model.weights)
    for i, (W, b) in enumerate(zip(model.weights, model.biases), start=1):
        nodes.append(helper.make_node("MatMul", [cur, const(f"W{i}T", W.T)], [f"m{i}"]))
        nodes.append(helper.make_node("Add", [f"m{i}", const(f"b{i}", b)], [f"a{i}"]))
        cur = f"a{i}"
        if i < L or last_act:
            nodes.append(helper.make_node(act, [cur], [f"s{i}"]))
            cur = f"s{i}"
    nodes.append(helper.make_node("Mul", [cur, const("out_scale", out_sc)], ["out_scaled"]))
    nodes.append(helper.make_node("Add", ["out_scaled", const("out_offset", out_off)], [out_name]))
    graph = helper.make_graph(nodes, f"lmpc_{model.kind}", inputs, outputs, initializer=inits)
    onnx_model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)],
                                   producer_name="lmpc", doc_string=_doc(model))
    onnx_model.ir_version = 8
    onnx.checker.check_model(onnx_model, full_check=True)
    return onnx_model


def _doc(model) -> str:
    if isinstance(model, FNN):
        return ("lmpc FNN emission model: inputs " + ", ".join(f"{s.name} [{s.unit}]" for s in model.inputs)
                + "; outputs " + ", ".join(f"{s.name} [{s.unit}]" for s in model.outputs))
    return ("lmpc RNN x_next = f(x, v): x = " + ", ".join(f"{s.name} [{s.unit}]" for s in model.states)
            + "; v = " + ", ".join(f"{s.name} [{s.unit}]" for s in model.inputs) + f"; dt = {model.dt} s")


def export_onnx(model: FNN | RNN, path: str | os.PathLike) -> Path:
    """Write ``model`` as an ONNX file (atomically) and return its path; the graph passes ``onnx.checker``."""
    import onnx

    m = _graph(model)
    path = Path(path)
    with atomic_path(path) as tmp:
        onnx.save(m, str(tmp))
    return path


def evaluate_onnx(path: str | os.PathLike, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
    """Evaluate an ONNX file with onnxruntime (CPU) on ``feeds`` (float64 arrays by input name)."""
    try:
        import onnxruntime as ort  # type: ignore[import-not-found]
    except ImportError as exc:
        from ..qp.backends.base import install_hint

        raise ImportError(f"evaluating an ONNX file needs onnxruntime: {install_hint('onnxruntime', 'onnx')}") from exc
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return sess.run(None, {k: np.asarray(v, dtype=np.float64) for k, v in feeds.items()})


def verify_onnx(path: str | os.PathLike, model: FNN | RNN, n: int = 64, seed: int = 0) -> dict[str, object]:
    """Check the ONNX file and compare it with ``model`` on ``n`` random inputs in the normalised range.

    Returns ``{"checker": True, "engine": "onnxruntime", "max_abs_error": float}``; raises ImportError
    (with the install command) without onnxruntime.
    """
    import onnx

    onnx.checker.check_model(str(path), full_check=True)
    rng = np.random.default_rng(seed)
    if isinstance(model, FNN):
        V = model.in_offset + model.in_scale * rng.uniform(-2, 2, (n, model.sizes[0]))
        feeds = {"v": V}
        ref = model.predict(V)
    else:
        X = model.x_offset + model.x_scale * rng.uniform(-0.9, 0.9, (n, model.nx))
        V = model.v_offset + model.v_scale * rng.uniform(-1, 1, (n, model.nv))
        feeds = {"x": X, "v": V}
        ref = model.forward(X, V)
    out = evaluate_onnx(path, feeds)[0]
    return {"checker": True, "engine": "onnxruntime", "max_abs_error": float(np.max(np.abs(out - ref)))}
