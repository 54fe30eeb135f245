"""Atomic writes, content hashes and run manifests.

Results and artifacts are written to a temporary file in the target folder and renamed into place, so
an interrupted run never leaves a half-written file behind.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import sys
import tempfile
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path
from typing import Any


@contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = ""):
    """Yield a temporary path next to ``path`` and move it into place when the block succeeds.

    The file is flushed to disk (``fsync``) and renamed to ``path``, then the folder is flushed, so a crash
    leaves either the old or the whole new file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix or path.suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        _fsync(tmp)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp creates 0600; give the file normal permissions
        os.replace(tmp, path)
        _fsync(path.parent, directory=True)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _fsync(path: str | os.PathLike, directory: bool = False) -> None:
    """``fsync`` a file (or a folder, so a rename in it is durable; skipped where folders cannot be opened)."""
    try:
        fd = os.open(path, (os.O_RDONLY | getattr(os, "O_DIRECTORY", 0)) if directory else os.O_RDONLY)
    except OSError:
        if directory:
            return
        raise
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def pinned_to_core(cpu: int | None):
    """Run the block pinned to one core (the benchmarks' "on one core").

    The previous CPU affinity is restored afterwards; BLAS/OpenMP thread pools are limited to one thread
    inside.  ``cpu`` None or negative, or a platform without affinity: no pinning.
    """
    if cpu is None or cpu < 0 or not hasattr(os, "sched_setaffinity"):
        yield
        return
    from threadpoolctl import threadpool_limits

    old = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {int(cpu)})
    try:
        # BLAS pools sized for every core would time-share the one core (a 42x42 triangular solve: 5 ms
        # instead of 0.12 ms with one thread on a loaded machine)
        with threadpool_limits(limits=1):
            yield
    finally:
        os.sched_setaffinity(0, old)


@contextmanager
def stdout_to_stderr():
    """Send file descriptor 1 to stderr inside the block (C libraries print banners there).

    A benchmark's stdout then carries only its JSON object.
    """
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_atomic(path: str | os.PathLike, writer: Callable[[Path], Any]) -> Path:
    """Call ``writer(tmp_path)`` and move the result to ``path`` atomically."""
    with atomic_path(path) as tmp:
        writer(tmp)
    return Path(path)


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically (:func:`write_atomic`); return the path."""
    return write_atomic(path, lambda p: p.write_text(text, encoding="utf-8"))


def write_json_atomic(path: str | os.PathLike, obj: Any) -> Path:
    """Write ``obj`` as indented JSON to ``path`` atomically (NumPy values converted); return the path."""
    return write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=False, default=json_default) + "\n")


def json_default(o: Any):
    """Return ``o`` as a JSON value: NumPy scalars and arrays as numbers and lists, paths as strings.

    The ``default`` of :func:`json.dumps` for the package's records.

    Raises
    ------
    TypeError
        For any other type.
    """
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"object of type {type(o).__name__} is not JSON serializable")


def sha256_file(path: str | os.PathLike) -> str:
    """Return the SHA-256 hex digest of the file at ``path`` (read in 1 MiB chunks)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def sha256_bytes(data: bytes) -> str:
    """Return the SHA-256 hex digest of ``data``."""
    return hashlib.sha256(data).hexdigest()


def package_versions(names: tuple[str, ...] = ("numpy", "scipy", "casadi", "osqp", "clarabel", "torch",
                                               "qpsolvers", "cvxpy", "pandas", "pyarrow")) -> dict[str, str]:
    """Installed versions of the packages that matter for reproducibility (absent ones are omitted)."""
    from importlib import metadata

    out = {"python": sys.version.split()[0], "lmpc": _lmpc_version()}
    for n in names:
        try:
            out[n] = metadata.version(n)
        except metadata.PackageNotFoundError:
            pass
    return out


def _lmpc_version() -> str:
    from importlib import metadata

    try:
        return metadata.version("diesel-lmpc")
    except metadata.PackageNotFoundError:  # pragma: no cover - running from a source tree
        return "0+unknown"


def machine_info() -> dict[str, Any]:
    """Return the platform, processor, CPU count and Python version (for benchmark and run manifests)."""
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": sys.version.split()[0],
    }
