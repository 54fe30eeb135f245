"""Model artifacts: a folder with ``weights.npz`` and ``manifest.json``, loadable without torch.

Layout of a saved model::

    <dir>/weights.npz      W1, b1, ..., WL, bL and the normalisation arrays (float64)
    <dir>/manifest.json    what the weights mean and where they came from

Manifest fields (``format = "lmpc-nn-artifact"``, ``format_version = 1``):

``kind``            ``"fnn"`` or ``"rnn"``
``architecture``    ``sizes`` (layer widths, input first), ``activation`` (``relu`` / ``tanh``),
                    ``output_activation``, the layer equation as text
``inputs``          list of ``{name, unit}`` (FNN inputs / RNN network inputs ``v`` in network order)
``outputs``         FNN outputs; ``states`` for the RNN
``normalization``   the offsets and scales (a human-readable mirror of the arrays in the weights file; it
                    must equal them)
``sample_time_s``, ``controls``, ``disturbances``   (RNN only) sample time and default input partition
``weights``         ``file``, ``sha256`` (content hash of the arrays, see :func:`arrays_sha256`) and
                    ``arrays`` (name -> shape)
``seed``, ``training_data_sha256``, ``metrics``, ``training``   provenance and accuracy figures
``versions``        package versions at save time

:func:`load_model` refuses (``ModelLoadError`` naming the file and the field) a manifest whose weights
are missing, have another shape, another hash, or whose normalisation mirror differs from the arrays.
Both files are written atomically, weights first, so an interrupted save leaves a hash mismatch rather
than a silently wrong model.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ModelLoadError
from ..io import atomic_path, package_versions, write_json_atomic
from ..signals import SignalSpec
from .fnn import FNN
from .rnn import RNN

__all__ = ["save_model", "load_model", "load_fnn", "load_rnn", "read_manifest", "arrays_sha256",
           "MANIFEST", "WEIGHTS", "FORMAT", "FORMAT_VERSION"]

MANIFEST = "manifest.json"
WEIGHTS = "weights.npz"
FORMAT = "lmpc-nn-artifact"
FORMAT_VERSION = 1

_NORM = {"fnn": ("in_offset", "in_scale", "out_offset", "out_scale"),
         "rnn": ("x_offset", "x_scale", "v_offset", "v_scale")}


def arrays_sha256(arrays: dict[str, np.ndarray]) -> str:
    """sha256 over the arrays in name order: name, dtype, shape and the C-order little-endian bytes.

    Independent of the zip container (whose time stamps change from save to save), so the same weights
    always give the same hash.
    """
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(np.asarray(arrays[name], dtype="<f8"))
        h.update(name.encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _specs(specs: tuple[SignalSpec, ...]) -> list[dict[str, Any]]:
    return [{"name": s.name, "unit": s.unit, "nominal": s.nominal} for s in specs]


def save_model(model: FNN | RNN, directory: str | os.PathLike, *, seed: int | None = None,
               training_data_sha256: str | None = None, metrics: dict[str, Any] | None = None,
               training: dict[str, Any] | None = None, extra: dict[str, Any] | None = None) -> Path:
    """Write ``model`` to ``directory`` (created if needed) as ``weights.npz`` + ``manifest.json``.

    Provenance arguments left at ``None`` are taken from ``model.info`` when present there.
    Returns the path of the manifest.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    arrays = {k: np.asarray(v, dtype=float) for k, v in model.arrays().items()}
    info = getattr(model, "info", {}) or {}
    manifest: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "kind": model.kind,
    }
    if isinstance(model, FNN):
        manifest["architecture"] = {
            "sizes": list(model.sizes), "activation": "relu",
            "output_activation": "relu" if model.output_relu else "linear",
            "equation": "y0=(v-in_offset)/in_scale; y_i=relu(W_i y_{i-1}+b_i); y=out_offset+out_scale*y_L",
        }
        manifest["inputs"] = _specs(model.inputs)
        manifest["outputs"] = _specs(model.outputs)
    elif isinstance(model, RNN):
        manifest["architecture"] = {
            "sizes": list(model.sizes), "activation": "tanh", "output_activation": "tanh",
            "equation": "s0=[(x-x_offset)/x_scale; (v-v_offset)/v_scale]; s_i=tanh(W_i s_{i-1}+b_i); "
                        "x_next=x_offset+x_scale*s_L",
        }
        manifest["states"] = _specs(model.states)
        manifest["inputs"] = _specs(model.inputs)
        manifest["sample_time_s"] = model.dt
        manifest["controls"] = list(model.controls)
        manifest["disturbances"] = list(model.disturbances)
    else:
        raise ModelLoadError(f"save_model: expected an lmpc.nn FNN or RNN, got {type(model).__name__}")
    manifest["normalization"] = {k: arrays[k].tolist() for k in _NORM[model.kind]}
    manifest["weights"] = {"file": WEIGHTS, "sha256": arrays_sha256(arrays),
                           "arrays": {k: list(v.shape) for k, v in arrays.items()}}
    manifest["seed"] = seed if seed is not None else info.get("seed")
    manifest["training_data_sha256"] = (training_data_sha256 if training_data_sha256 is not None
                                        else info.get("training_data_sha256"))
    manifest["metrics"] = metrics if metrics is not None else info.get("metrics", {})
    manifest["training"] = training if training is not None else info.get("training", {})
    if extra:
        manifest.update(extra)
    manifest["versions"] = package_versions()

    with atomic_path(directory / WEIGHTS) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)  # type: ignore[arg-type]  # numpy's stubs check **kwds against allow_pickle: bool; these are array names
    return write_json_atomic(directory / MANIFEST, manifest)


def read_manifest(directory: str | os.PathLike) -> dict[str, Any]:
    """Parse and check the top-level fields of ``directory/manifest.json``."""
    path = Path(directory) / MANIFEST
    if not path.is_file():
        raise ModelLoadError(f"{path}: no manifest (expected {MANIFEST} next to {WEIGHTS})")
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ModelLoadError(f"{path}: not valid JSON: {exc}") from exc
    if not isinstance(manifest, dict):
        raise ModelLoadError(f"{path}: expected a JSON object, got {type(manifest).__name__}")
    if manifest.get("format") != FORMAT:
        raise ModelLoadError(f"{path}: field 'format': expected {FORMAT!r}, got {manifest.get('format')!r}")
    if manifest.get("format_version") != FORMAT_VERSION:
        raise ModelLoadError(f"{path}: field 'format_version': expected {FORMAT_VERSION}, "
                             f"got {manifest.get('format_version')!r}")
    if manifest.get("kind") not in _NORM:
        raise ModelLoadError(f"{path}: field 'kind': expected one of {sorted(_NORM)}, got {manifest.get('kind')!r}")
    for key in ("architecture", "inputs", "normalization", "weights"):
        if key not in manifest:
            raise ModelLoadError(f"{path}: missing field {key!r}")
    return manifest


def _field(manifest: dict, path: Path, *keys: str):
    obj: Any = manifest
    for i, k in enumerate(keys):
        if not isinstance(obj, dict) or k not in obj:
            raise ModelLoadError(f"{path}: missing field {'.'.join(keys[:i + 1])!r}")
        obj = obj[k]
    return obj


def load_model(directory: str | os.PathLike) -> FNN | RNN:
    """Load and verify an artifact folder; returns an :class:`FNN` or :class:`RNN` (``.info`` = manifest).

    Every malformed artifact raises :class:`~lmpc.errors.ModelLoadError` naming the file (and the field where
    the check knows it); a field of the wrong type is reported as such rather than as a traceback.
    """
    directory = Path(directory)
    try:
        return _load_model(directory)
    except ModelLoadError:
        raise
    except (TypeError, ValueError, KeyError, AttributeError, IndexError) as exc:
        raise ModelLoadError(f"{directory / MANIFEST}: malformed manifest (a field of the wrong type or shape): "
                             f"{type(exc).__name__}: {exc}") from None


def _load_model(directory: Path) -> FNN | RNN:
    mpath = directory / MANIFEST
    manifest = read_manifest(directory)
    kind = manifest["kind"]
    wfile = directory / str(_field(manifest, mpath, "weights", "file"))
    if not wfile.is_file():
        raise ModelLoadError(f"{wfile}: weights file named by {mpath} field 'weights.file' does not exist")
    try:
        with np.load(wfile, allow_pickle=False) as z:
            arrays = {k: np.asarray(z[k], dtype=float) for k in z.files}
    except Exception as exc:
        raise ModelLoadError(f"{wfile}: cannot read the weights: {exc}") from exc

    expected = _field(manifest, mpath, "weights", "arrays")
    if not isinstance(expected, dict):
        raise ModelLoadError(f"{mpath}: field 'weights.arrays': expected an object name -> shape")
    for name, shape in expected.items():
        if name not in arrays:
            raise ModelLoadError(f"{wfile}: array {name!r} listed in {mpath} field 'weights.arrays' is missing")
        if list(arrays[name].shape) != list(shape):
            raise ModelLoadError(f"{wfile}: array {name!r}: shape {list(arrays[name].shape)} does not match "
                                 f"{mpath} field 'weights.arrays.{name}' = {list(shape)}")
    extra = sorted(set(arrays) - set(expected))
    if extra:
        raise ModelLoadError(f"{wfile}: arrays {extra} are not listed in {mpath} field 'weights.arrays'")
    digest = arrays_sha256(arrays)
    if digest != _field(manifest, mpath, "weights", "sha256"):
        raise ModelLoadError(f"{wfile}: content sha256 {digest} does not match {mpath} field 'weights.sha256' "
                             f"= {manifest['weights'].get('sha256')!r} (weights changed or manifest of another model)")

    for name in sorted(arrays):
        if not np.all(np.isfinite(arrays[name])):
            bad = int(np.size(arrays[name]) - np.count_nonzero(np.isfinite(arrays[name])))
            raise ModelLoadError(f"{wfile}: array {name!r} holds {bad} non-finite value(s) (NaN/inf); the model "
                                 "would give NaN predictions")
    for name in _NORM[kind]:
        if name.endswith("_scale") and name in arrays and not np.all(np.abs(arrays[name]) > 1e-12):
            raise ModelLoadError(f"{wfile}: normalisation array {name!r} = {arrays[name].tolist()} has a zero "
                                 "scale (expected all |scale| > 0: a zero scale divides by zero)")
    if kind == "rnn":
        dt = manifest.get("sample_time_s", 0.1)
        if not (isinstance(dt, (int, float)) and not isinstance(dt, bool) and np.isfinite(dt) and dt > 0):
            raise ModelLoadError(f"{mpath}: field 'sample_time_s': expected a number of seconds > 0, got {dt!r}")
        trained = (manifest.get("training") or {}).get("config", {}).get("dt") \
            if isinstance(manifest.get("training"), dict) else None
        if isinstance(trained, (int, float)) and abs(float(trained) - float(dt)) > 1e-9:
            raise ModelLoadError(f"{mpath}: field 'sample_time_s' = {dt} s differs from the sample time the RNN "
                                 f"was identified at (field 'training.config.dt' = {trained} s)")

    sizes = list(_field(manifest, mpath, "architecture", "sizes"))
    L = len(sizes) - 1
    for i in range(1, L + 1):
        for nm, shp in ((f"W{i}", [sizes[i], sizes[i - 1]]), (f"b{i}", [sizes[i]])):
            if nm not in arrays:
                raise ModelLoadError(f"{wfile}: array {nm!r} required by {mpath} field 'architecture.sizes' "
                                     f"= {sizes} is missing")
            if list(arrays[nm].shape) != shp:
                raise ModelLoadError(f"{wfile}: array {nm!r}: shape {list(arrays[nm].shape)} does not match "
                                     f"{mpath} field 'architecture.sizes' = {sizes} (expected {shp})")
    if f"W{L + 1}" in arrays:
        raise ModelLoadError(f"{wfile}: has more layers than {mpath} field 'architecture.sizes' = {sizes}")
    for nm in _NORM[kind]:
        if nm not in arrays:
            raise ModelLoadError(f"{wfile}: normalisation array {nm!r} is missing")
        mirror = np.asarray(_field(manifest, mpath, "normalization", nm), dtype=float)
        if mirror.shape != arrays[nm].shape or not np.allclose(mirror, arrays[nm], rtol=1e-12, atol=0.0):
            raise ModelLoadError(f"{mpath}: field 'normalization.{nm}' = {mirror.tolist()} does not match the "
                                 f"array in {wfile} = {arrays[nm].tolist()}")

    def specs(key: str) -> tuple[SignalSpec, ...]:
        items = _field(manifest, mpath, key)
        try:
            return tuple(SignalSpec(str(s["name"]), str(s["unit"]), float(s.get("nominal", 1.0))) for s in items)
        except (TypeError, KeyError) as exc:
            raise ModelLoadError(f"{mpath}: field {key!r}: expected a list of {{name, unit}}: {exc}") from exc

    Ws = [arrays[f"W{i}"] for i in range(1, L + 1)]
    bs = [arrays[f"b{i}"] for i in range(1, L + 1)]
    try:
        if kind == "fnn":
            out_act = manifest["architecture"].get("output_activation", "relu")
            if out_act not in ("relu", "linear"):
                raise ModelLoadError(f"{mpath}: field 'architecture.output_activation': expected 'relu' or "
                                     f"'linear', got {out_act!r}")
            model: FNN | RNN = FNN(Ws, bs, arrays["in_offset"], arrays["in_scale"], arrays["out_offset"],
                                   arrays["out_scale"], specs("inputs"), specs("outputs"),
                                   output_relu=(out_act == "relu"), info=manifest)
        else:
            model = RNN(Ws, bs, arrays["x_offset"], arrays["x_scale"], arrays["v_offset"], arrays["v_scale"],
                        specs("states"), specs("inputs"), dt=float(manifest.get("sample_time_s", 0.1)),
                        controls=manifest.get("controls"), disturbances=manifest.get("disturbances"),
                        info=manifest)
    except ModelLoadError:
        raise
    except Exception as exc:  # DimensionError / ConfigurationError from the constructors
        raise ModelLoadError(f"{mpath}: manifest does not match its weights: {exc}") from exc
    return model


def load_fnn(directory: str | os.PathLike) -> FNN:
    """:func:`load_model` that insists on ``kind = "fnn"``."""
    m = load_model(directory)
    if not isinstance(m, FNN):
        raise ModelLoadError(f"{Path(directory) / MANIFEST}: field 'kind': expected 'fnn', got {m.kind!r}")
    return m


def load_rnn(directory: str | os.PathLike) -> RNN:
    """:func:`load_model` that insists on ``kind = "rnn"``."""
    m = load_model(directory)
    if not isinstance(m, RNN):
        raise ModelLoadError(f"{Path(directory) / MANIFEST}: field 'kind': expected 'rnn', got {m.kind!r}")
    return m


def default_model_dir(name: str) -> Path:
    """Folder of a shipped model, ``lmpc/resources/models/<name>`` (``name`` is e.g. ``"fnn"`` or ``"rnn"``)."""
    from ..paths import models_dir

    return models_dir() / name
