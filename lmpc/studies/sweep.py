r"""Parameter sweeps over a grid of cells, on a serial, process-pool or Dask executor, resumable.

A *sweep* applies a cell function ``cell_fn(config: dict) -> dict`` to every cell of a grid (for instance
variant x horizon x tolerance x warm start x sparse/condensed x backend of a closed-loop study) and writes one
file per cell as soon as the cell finishes::

    out_dir/
        sweep.json                 manifest: name, axes, cells, versions, created/updated, counts
        cells/<cell_id>.json       one record per cell: config, result, status, traceback, timings, versions, host
        cells/<cell_id>.parquet    the cell's table, when the cell function returns one

Example
-------
>>> from lmpc.studies.sweep import grid, run_sweep
>>> cells = grid(variant=["rti", "sqp"], horizon=[10, 20], exclude=lambda c: c["variant"] == "sqp"
...              and c["horizon"] > 10)                                           # doctest: +SKIP
>>> res = run_sweep("tradeoff", "mypkg.cells:closed_loop", cells, "out/tradeoff",
...                 executor="process:2")                                          # doctest: +SKIP
>>> res.to_pandas()                                                                # doctest: +SKIP

Cell functions
--------------
``cell_fn`` receives a *copy* of its cell's configuration and nothing else; it must not read global state, so
that a cell's result does not depend on the executor, the worker or the order in which cells run.  It returns

* a ``dict`` of JSON-serialisable results (numbers, strings, lists, nested dicts; NumPy scalars and arrays are
  converted), or
* a tuple ``(dict, pandas.DataFrame)``: the table is written as ``cells/<cell_id>.parquet`` (before the JSON
  record, so a record with status ``ok`` always has its table), or
* a :class:`CellOutput`.

For the process pool and Dask executors, ``cell_fn`` must be importable by the workers: a module-level function,
given as the function object or as a ``"module:function"`` string.  Lambdas and nested functions are refused by
the process pool with a :class:`~lmpc.errors.ConfigurationError`.

Cell ids and seeds
------------------
A cell's id is the first 16 hex digits of the SHA-256 of the canonical JSON (sorted keys, no spaces) of
``{"sweep": name, "config": config}`` -- it depends on the sweep name and the configuration only, never on the
cell's position in the grid.  Values are compared as JSON: ``1`` and ``1.0`` are different configurations.

**Seed.** If a configuration has no ``"seed"`` key, the cell function receives ``config["seed"] =``
:func:`derive_seed` ``(cell_id)``: an integer in :math:`[0, 2^{31})` from the SHA-256 of the cell id.  Every cell
therefore has its own reproducible seed whichever executor runs it.  The seed is stored in the record and shown
as a column by :meth:`SweepResult.to_pandas`.  To give several cells the *same* random numbers (common random
numbers, e.g. to compare variants on the same disturbance), put ``seed`` in the configuration or in the axes.

Resume, errors, interrupts
--------------------------
Each finished cell is written atomically (temporary file, then rename: :mod:`lmpc.io`).  Running the same sweep
again in the same ``out_dir`` skips every cell whose record exists with status ``ok``; cells recorded with status
``error`` are run again unless ``retry_errors=False``; a cell whose table file does not match the SHA-256 in its
record (truncated, overwritten) is run again too.  An exception in the cell function is recorded (status
``error``, exception type, message and traceback text) and the other cells go on.  A ``KeyboardInterrupt`` (or
SIGTERM, or any other exception out of the sweep) stops it: the cells finished so far stay on disk, pending work
is cancelled, the manifest is marked ``interrupted`` (with a ``reason``) and the exception is re-raised.  A
manifest left at ``running`` by a process that died (SIGKILL) reads as ``interrupted``
(:func:`load_sweep`, :func:`manifest_state`; the manifest records ``pid`` and ``host``).  Pool workers die with
their parent (``PR_SET_PDEATHSIG`` on Linux and a watchdog thread), so a killed sweep leaves no processes.

Executors
---------
Anything with ``map_unordered(fn, items)`` yielding ``(item, result_or_exception)`` pairs (the
:class:`~lmpc.studies.executors.Executor` protocol); :mod:`lmpc.studies.executors` provides the serial, process-pool
and Dask executors and :func:`~lmpc.studies.executors.make_executor` (``"serial"``, ``"process[:N]"``, ``"dask"``,
``"dask:local[:N]"``, ``"tcp://HOST:PORT"``).
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import itertools
import json
import os
import platform
import socket
import time
import traceback
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from ..errors import ConfigurationError, DataError
from ..io import json_default, machine_info, package_versions, sha256_file, write_atomic, write_json_atomic
from .executors import Executor, fn_label, make_executor

__all__ = [
    "CellOutput",
    "Grid",
    "SEED_KEY",
    "SweepResult",
    "canonical_json",
    "cell_id",
    "demo_cell",
    "derive_seed",
    "grid",
    "load_sweep",
    "resolve_cell_fn",
    "run_sweep",
]

#: Key of the seed in a cell's configuration (added by :func:`run_sweep` when absent).
SEED_KEY = "seed"
CELL_SCHEMA = "lmpc.sweep.cell/1"
SWEEP_SCHEMA = "lmpc.sweep/1"
_ID_LEN = 16


# ----------------------------------------------------------------------------------------------------------------
# grid, canonical JSON, ids, seeds
# ----------------------------------------------------------------------------------------------------------------
class Grid(list):
    """A list of cell configurations that also remembers the axes it was built from (``.axes``).

    Behaves as ``list[dict]``; :func:`run_sweep` records ``axes`` and ``n_excluded`` in the manifest.
    """

    axes: dict[str, list[Any]]
    n_excluded: int

    def __init__(self, cells: Iterable[dict], axes: Mapping[str, Sequence[Any]], n_excluded: int = 0):
        super().__init__(cells)
        self.axes = {k: list(v) for k, v in axes.items()}
        self.n_excluded = int(n_excluded)


def grid(axes: Mapping[str, Sequence[Any]] | None = None, /, *, exclude: Callable[[dict], bool] | None = None,
         **more_axes: Sequence[Any]) -> Grid:
    """Cartesian product of the axes, in a stable order, without the excluded combinations.

    Parameters
    ----------
    axes : mapping, optional
        Axis name -> sequence of values (positional; use it for an axis named ``exclude``).
    exclude : callable, optional
        Predicate ``exclude(config) -> bool``; the combinations for which it is true are left out (invalid
        combinations, e.g. ``sqp`` iterations with the ``lti`` variant).
    **more_axes : sequence
        More axes, after those of ``axes``.

    Returns
    -------
    Grid
        A list of ``dict`` configurations.  The order is that of :func:`itertools.product` over the axes in the
        order given: the first axis varies slowest, the last fastest.  A fixed parameter is an axis with one
        value (``cycle=["whtc"]``).

    Raises
    ------
    ConfigurationError
        An axis is not a list/tuple/range/array (a string would be iterated letter by letter), is empty, has a
        value that is not JSON-serialisable, is given twice, or ``exclude`` is not callable.
    """
    merged: dict[str, list[Any]] = {}
    for source in (axes or {}), more_axes:
        if not isinstance(source, Mapping):
            raise ConfigurationError(f"grid: axes must be a mapping of name -> values, got {type(source).__name__}")
        for name, values in source.items():
            if not isinstance(name, str) or not name:
                raise ConfigurationError(f"grid: axis names must be non-empty strings, got {name!r}")
            if name in merged:
                raise ConfigurationError(f"grid: axis {name!r} is given twice")
            merged[name] = _axis_values(name, values)
    if exclude is not None and not callable(exclude):
        raise ConfigurationError(f"grid: exclude must be a callable config -> bool, got {type(exclude).__name__}")
    names = list(merged)
    cells: list[dict] = []
    n_excluded = 0
    for combo in itertools.product(*(merged[n] for n in names)):
        cfg = dict(zip(names, combo))
        if exclude is not None and exclude(dict(cfg)):
            n_excluded += 1
            continue
        cells.append(cfg)
    return Grid(cells, merged, n_excluded)


def _axis_values(name: str, values: Any) -> list[Any]:
    if isinstance(values, (str, bytes, Mapping)) or not isinstance(values, Iterable):
        raise ConfigurationError(
            f"grid: axis {name!r} must be a list, tuple or range of values, got {type(values).__name__} "
            f"{values!r}; wrap a fixed value in a list: {name}=[{values!r}]")
    out = [_plain(v, f"axis {name!r}") for v in values]
    if not out:
        raise ConfigurationError(f"grid: axis {name!r} has no values")
    return out


def _plain(value: Any, where: str) -> Any:
    """``value`` as plain JSON types (NumPy scalars/arrays converted); ConfigurationError if impossible."""
    try:
        return json.loads(json.dumps(value, default=json_default))
    except (TypeError, ValueError) as exc:
        raise ConfigurationError(f"{where}: value {value!r} is not JSON-serialisable ({exc})") from None


def canonical_json(obj: Any) -> str:
    """Canonical JSON text of ``obj``: sorted keys, no whitespace, NumPy types converted."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=json_default, allow_nan=True)


def cell_id(name: str, config: Mapping[str, Any]) -> str:
    """Stable id of a cell: 16 hex digits of the SHA-256 of ``{"sweep": name, "config": config}`` as canonical JSON.

    Raises
    ------
    ConfigurationError
        ``config`` is not a mapping with string keys or is not JSON-serialisable.
    """
    if not isinstance(config, Mapping):
        raise ConfigurationError(f"cell config must be a dict, got {type(config).__name__}")
    bad = [k for k in config if not isinstance(k, str)]
    if bad:
        raise ConfigurationError(f"cell config keys must be strings, got {bad[0]!r} in {dict(config)!r}")
    try:
        text = canonical_json({"sweep": str(name), "config": dict(config)})
    except (TypeError, ValueError) as exc:
        raise ConfigurationError(f"cell config {dict(config)!r} is not JSON-serialisable ({exc})") from None
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:_ID_LEN]


def derive_seed(cid: str) -> int:
    """Seed of a cell without an explicit one: ``int(sha256("seed:" + cell_id)[:8], 16) & 0x7FFFFFFF``."""
    return int(hashlib.sha256(f"seed:{cid}".encode()).hexdigest()[:8], 16) & 0x7FFFFFFF


# ----------------------------------------------------------------------------------------------------------------
# cell functions and their execution (runs on the worker)
# ----------------------------------------------------------------------------------------------------------------
@dataclass
class CellOutput:
    """What a cell function may return: JSON-serialisable ``result`` and, optionally, a ``table`` (DataFrame)."""

    result: dict
    table: Any = None


def resolve_cell_fn(cell_fn: Callable[[dict], Any] | str) -> Callable[[dict], Any]:
    """Return the cell function itself, from a callable or a ``"module:function"`` string.

    Raises
    ------
    ConfigurationError
        The string is malformed, its module cannot be imported, or it does not name a callable.
    """
    if callable(cell_fn):
        return cell_fn
    if not isinstance(cell_fn, str) or cell_fn.count(":") != 1 or not all(cell_fn.split(":")):
        raise ConfigurationError(
            f"cell_fn must be a callable or a 'module:function' string, got {cell_fn!r}")
    mod_name, attr = cell_fn.split(":")
    try:
        obj: Any = importlib.import_module(mod_name)
    except ImportError as exc:
        raise ConfigurationError(f"cell_fn={cell_fn!r}: cannot import module {mod_name!r} ({exc})") from None
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ConfigurationError(f"cell_fn={cell_fn!r}: module {mod_name!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    if not callable(obj):
        raise ConfigurationError(f"cell_fn={cell_fn!r} names a {type(obj).__name__}, not a function")
    return obj


def _utcnow() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


@functools.lru_cache(maxsize=1)
def _worker_env() -> tuple[dict[str, str], str]:
    return package_versions(), platform.platform()


def _host() -> dict[str, Any]:
    versions, plat = _worker_env()
    return {"hostname": socket.gethostname(), "pid": os.getpid(), "platform": plat}


def _execute_cell(cell_fn: Callable[[dict], Any] | str, task: dict) -> dict:
    """Run one cell (on the worker): returns the record (without the table written) and the table, if any.

    Exceptions of the cell function become an ``error`` record; ``KeyboardInterrupt``/``SystemExit`` propagate.
    """
    config = dict(task["config"])
    started, t0, c0 = _utcnow(), time.perf_counter(), time.process_time()
    result: dict | None = None
    table = None
    error = None
    try:
        fn = resolve_cell_fn(cell_fn)
        out = fn(dict(config))
        if isinstance(out, CellOutput):
            res, table = out.result, out.table
        elif isinstance(out, tuple) and len(out) == 2 and isinstance(out[0], Mapping):
            res, table = out
        else:
            res = out
        if not isinstance(res, Mapping):
            raise TypeError(f"cell_fn must return a dict (or (dict, DataFrame)), got {type(res).__name__}")
        if table is not None and not hasattr(table, "to_parquet"):
            raise TypeError(f"the table returned by cell_fn must be a pandas DataFrame, got {type(table).__name__}")
        try:
            result = json.loads(json.dumps(dict(res), default=json_default))
        except (TypeError, ValueError) as exc:
            raise TypeError(f"cell_fn result is not JSON-serialisable: {exc}") from exc
    except Exception as exc:  # noqa: BLE001 - a failing cell is data, not a crash of the sweep
        result, table = None, None
        error = {"type": type(exc).__name__, "message": str(exc), "traceback": traceback.format_exc()}
    versions, _ = _worker_env()
    return {
        "cell_id": task["cell_id"],
        "status": "ok" if error is None else "error",
        "config": config,
        "result": result,
        "error": error,
        "timings": {"started": started, "finished": _utcnow(), "elapsed_s": time.perf_counter() - t0,
                    "cpu_s": time.process_time() - c0},
        "versions": versions,
        "host": _host(),
        "_table": table,
    }


def demo_cell(config: dict) -> dict:
    """Return random statistics: a small cell function to try executors (``"lmpc.studies.sweep:demo_cell"``).

    Draws ``config.get("n", 64)`` normal samples with ``numpy.random.default_rng(config["seed"])``, scales them
    by ``config.get("scale", 1.0)`` and returns their mean, standard deviation and maximum, and
    ``config.get("iters", 3)`` times the quadratic form of the first (at most 8) samples with a random matrix.
    Deterministic given the configuration.
    """
    import numpy as np

    rng = np.random.default_rng(int(config[SEED_KEY]))
    n = int(config.get("n", 64))
    x = rng.standard_normal(n) * float(config.get("scale", 1.0))
    m = min(n, 8)
    a = rng.standard_normal((m, m))
    acc = 0.0
    for _ in range(int(config.get("iters", 3))):
        acc += float(x[:m] @ a @ x[:m])
    return {"mean": float(x.mean()), "std": float(x.std()), "max": float(x.max()), "quad": acc,
            "stats": {"n": n}}


# ----------------------------------------------------------------------------------------------------------------
# results
# ----------------------------------------------------------------------------------------------------------------
@dataclass
class SweepResult:
    """Records of a sweep's cells, in the order of the cells given to :func:`run_sweep`.

    Attributes
    ----------
    name, out_dir : the sweep's name and folder.
    records : one record per cell (the content of ``cells/<cell_id>.json``); ``None`` for a cell not run yet.
    cell_ids : ids of the cells, same order.
    computed, skipped : ids of the cells computed by this run and of those found finished on disk.
    """

    name: str
    out_dir: Path
    cell_ids: list[str]
    records: list[dict | None]
    computed: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    #: the manifest's state as read by :func:`load_sweep` (``running`` of a dead process reads ``interrupted``)
    state: str | None = None

    @property
    def failed(self) -> list[dict]:
        """Records of the cells with status ``error``."""
        return [r for r in self.records if r is not None and r.get("status") != "ok"]

    @property
    def ok(self) -> bool:
        """True when every cell finished with status ``ok``."""
        return all(r is not None and r.get("status") == "ok" for r in self.records)

    def to_pandas(self, timings: bool = False):
        """One row per cell: ``cell_id``, ``status``, the config columns and the flattened scalar results.

        Nested result dicts become ``outer.inner`` columns; lists and other non-scalars are left out (they are in
        :attr:`records`).  A result key equal to a config key is prefixed ``result.``.  ``error`` holds the
        exception type and message of failed cells.  With ``timings=True``, ``elapsed_s`` and ``cpu_s`` too (left
        out by default: they differ from run to run).  Rows follow the order of the cells, whatever the
        completion order.
        """
        import pandas as pd

        rows = []
        for cid, rec in zip(self.cell_ids, self.records):
            row: dict[str, Any] = {"cell_id": cid, "status": "pending" if rec is None else rec.get("status")}
            if rec is None:
                rows.append(row)
                continue
            config = rec.get("config") or {}
            for k, v in config.items():
                row[k] = v if _is_scalar(v) else canonical_json(v)
            for k, v in _flatten(rec.get("result") or {}).items():
                row[f"result.{k}" if k in config or k in ("cell_id", "status", "error") else k] = v
            err = rec.get("error")
            row["error"] = f"{err.get('type')}: {err.get('message')}" if err else None
            if timings:
                row["elapsed_s"] = rec.get("timings", {}).get("elapsed_s")
                row["cpu_s"] = rec.get("timings", {}).get("cpu_s")
            rows.append(row)
        return pd.DataFrame(rows)

    def table(self, cid: str):
        """Return the table (DataFrame) written by cell ``cid``; DataError if it has none."""
        import pandas as pd

        path = self.out_dir / "cells" / f"{cid}.parquet"
        if not path.is_file():
            raise DataError(f"cell {cid!r} of sweep {self.name!r} has no table ({path} does not exist)")
        return pd.read_parquet(path)

    def tables(self):
        """Return the tables of all cells that have one, concatenated, with a leading ``cell_id`` column."""
        import pandas as pd

        frames = []
        for cid, rec in zip(self.cell_ids, self.records):
            if rec is not None and rec.get("table"):
                df = self.table(cid)
                df.insert(0, "cell_id", cid)
                frames.append(df)
        return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame({"cell_id": []})


def _is_scalar(v: Any) -> bool:
    return v is None or isinstance(v, (bool, int, float, str))


def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flatten(v, key + "."))
        elif _is_scalar(v):
            out[key] = v
    return out


# ----------------------------------------------------------------------------------------------------------------
# run_sweep
# ----------------------------------------------------------------------------------------------------------------
def _read_record(path: Path) -> dict | None:
    try:
        rec = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        warnings.warn(f"sweep: ignoring unreadable cell record {path} ({exc}); the cell will be recomputed",
                      stacklevel=3)
        return None
    return rec if isinstance(rec, dict) else None


def _record_is_done(rec: dict | None, name: str, cfg: Mapping[str, Any], cells_dir: Path) -> bool:
    if rec is None or rec.get("status") != "ok" or rec.get("sweep") != name:
        return False
    stored = dict(rec.get("config") or {})
    if SEED_KEY not in cfg:
        stored.pop(SEED_KEY, None)
    if canonical_json(stored) != canonical_json(cfg):
        return False
    tab = rec.get("table")
    if not tab:
        return True
    path = cells_dir / tab["file"]
    if not path.is_file():
        return False
    if tab.get("sha256") and sha256_file(path) != tab["sha256"]:     # a damaged or foreign table
        warnings.warn(f"sweep: the table {path} does not match its recorded sha256; the cell will be recomputed",
                      stacklevel=3)
        return False
    return True


def _validate_cells(name: str, cells: Iterable[Mapping[str, Any]]) -> tuple[list[dict], list[str]]:
    if isinstance(cells, (str, bytes, Mapping)) or not isinstance(cells, Iterable):
        raise ConfigurationError(f"cells must be a list of dict configurations (see grid()), got "
                                 f"{type(cells).__name__}")
    configs: list[dict] = []
    ids: list[str] = []
    seen: dict[str, int] = {}
    for i, c in enumerate(cells):
        if not isinstance(c, Mapping):
            raise ConfigurationError(f"cells[{i}] must be a dict, got {type(c).__name__} {c!r}")
        cfg = _plain(dict(c), f"cells[{i}]")
        cid = cell_id(name, cfg)
        if cid in seen:
            raise ConfigurationError(f"cells[{i}] duplicates cells[{seen[cid]}]: {cfg!r}")
        seen[cid] = i
        configs.append(cfg)
        ids.append(cid)
    return configs, ids


def run_sweep(name: str, cell_fn: Callable[[dict], Any] | str, cells: Iterable[Mapping[str, Any]],
              out_dir: str | os.PathLike, executor: str | Executor | None = None, progress: bool = True,
              retries: int = 0, retry_errors: bool = True) -> SweepResult:
    """Run ``cell_fn`` over ``cells``, writing each finished cell atomically; resume a previous run.

    Parameters
    ----------
    name : str
        Name of the sweep (part of every cell id; recorded in the manifest).  One sweep per ``out_dir``.
    cell_fn : callable or str
        ``cell_fn(config) -> dict`` (or ``(dict, DataFrame)`` / :class:`CellOutput`); a module-level function or
        a ``"module:function"`` string for the process pool and Dask executors.  See the module docstring.
    cells : list of dict
        The configurations, e.g. from :func:`grid`.  JSON-serialisable, no duplicates.
    out_dir : path
        Folder of the sweep: ``sweep.json`` and ``cells/<cell_id>.json`` (and ``.parquet``).
    executor : str, Executor or None
        An executor or a :func:`~lmpc.studies.executors.make_executor` specification; default a process pool
        with one worker per core.
        An executor built here from a specification is closed at the end; an executor object passed in is not.
    progress : bool
        Show a tqdm progress bar (on stderr).
    retries : int
        Extra attempts, within this run, for a cell that fails (an exception in ``cell_fn`` or a lost worker).
    retry_errors : bool
        Run again the cells recorded with status ``error`` by a previous run (default).  If False they are kept as
        they are and reported in :attr:`SweepResult.failed`.

    Returns
    -------
    SweepResult

    Raises
    ------
    ConfigurationError
        Bad name, cells, cell function, executor or retries, or ``out_dir`` holds another sweep.
    KeyboardInterrupt
        Re-raised after the manifest is marked ``interrupted``; every cell finished so far is on disk.
    """
    if not isinstance(name, str) or not name.strip():
        raise ConfigurationError(f"name must be a non-empty string, got {name!r}")
    if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
        raise ConfigurationError(f"retries must be an integer >= 0, got {retries!r}")
    fn_ref = cell_fn if isinstance(cell_fn, str) else resolve_cell_fn(cell_fn)
    if isinstance(cell_fn, str):
        resolve_cell_fn(cell_fn)  # fail early, here, with a clear message
    configs, ids = _validate_cells(name, cells)
    out = Path(out_dir)
    cells_dir = out / "cells"
    manifest_path = out / "sweep.json"
    previous = _read_record(manifest_path) if manifest_path.exists() else None
    if previous is not None and previous.get("name") not in (None, name):
        raise ConfigurationError(
            f"out_dir {str(out)!r} holds sweep {previous.get('name')!r}, not {name!r}; use another out_dir")
    cells_dir.mkdir(parents=True, exist_ok=True)

    own_executor = not (executor is not None and not isinstance(executor, str))
    ex = make_executor(executor)

    records: list[dict | None] = []
    todo: list[int] = []
    skipped: list[str] = []
    for i, (cfg, cid) in enumerate(zip(configs, ids)):
        rec = _read_record(cells_dir / f"{cid}.json")
        if _record_is_done(rec, name, cfg, cells_dir):
            skipped.append(cid)
            records.append(rec)
        elif rec is not None and rec.get("status") == "error" and not retry_errors and rec.get("sweep") == name:
            skipped.append(cid)
            records.append(rec)
        else:
            records.append(None)
            todo.append(i)

    manifest = {
        "schema": SWEEP_SCHEMA,
        "name": name,
        "cell_fn": fn_label(cell_fn),
        "executor": repr(ex),
        "created": (previous or {}).get("created") or _utcnow(),
        "updated": _utcnow(),
        "state": "running",
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "axes": getattr(cells, "axes", None),
        "n_excluded": getattr(cells, "n_excluded", None),
        "n_cells": len(ids),
        "counts": {},
        "cells": [{"cell_id": cid, "config": cfg} for cid, cfg in zip(ids, configs)],
        "seed": f"config[{SEED_KEY!r}] if given, else derive_seed(cell_id) = "
                "int(sha256('seed:' + cell_id)[:8], 16) & 0x7FFFFFFF",
        "versions": package_versions(),
        "machine": machine_info(),
    }

    def write_manifest(state: str, reason: str | None = None) -> None:
        manifest["state"] = state
        if reason:
            manifest["reason"] = reason
        else:
            manifest.pop("reason", None)
        manifest["updated"] = _utcnow()
        statuses = [("pending" if r is None else r.get("status", "error")) for r in records]
        manifest["counts"] = {s: statuses.count(s) for s in ("ok", "error", "pending")}
        write_json_atomic(manifest_path, manifest)

    write_manifest("running")
    bar = _progress_bar(progress, name, len(ids), len(ids) - len(todo))
    computed: list[str] = []
    task_fn = functools.partial(_execute_cell, fn_ref)
    state, reason = "interrupted", None
    restore_term = _sigterm_as_interrupt()
    try:
        attempt = 0
        pending = todo
        while pending and attempt <= retries:
            attempt += 1
            tasks: list[dict[str, Any]] = [{"cell_id": ids[i], "config": _with_seed(configs[i], ids[i]), "index": i,
                      "seed_derived": SEED_KEY not in configs[i]} for i in pending]
            failed_now: list[int] = []
            stream = ex.map_unordered(task_fn, tasks)
            try:
                for task, res in stream:
                    if isinstance(res, BaseException) and not isinstance(res, Exception):
                        raise res  # a KeyboardInterrupt/SystemExit inside a worker stops the sweep here too
                    i = task["index"]
                    rec = _finish_record(name, task, res, attempt, cells_dir)
                    records[i] = rec
                    if ids[i] not in computed:
                        computed.append(ids[i])
                    if rec["status"] != "ok":
                        failed_now.append(i)
                    if bar is not None:
                        bar.update(0 if attempt > 1 else 1)
                        bar.set_postfix(failed=sum(1 for r in records if r is not None and r["status"] != "ok"),
                                        refresh=False)
            finally:
                close = getattr(stream, "close", None)
                if close is not None:
                    close()  # cancels what the executor still has pending (generator executors)
            pending = sorted(failed_now)
        state = "complete" if all(r is not None and r["status"] == "ok" for r in records) else "incomplete"
    except KeyboardInterrupt as exc:
        state, reason = "interrupted", str(exc) or "KeyboardInterrupt"
        raise
    except BaseException as exc:
        # any other way out (an error, SystemExit) also leaves the sweep unfinished: interrupted, with the reason
        state, reason = "interrupted", f"{type(exc).__name__}: {exc}"[:300]
        raise
    finally:
        restore_term()
        if bar is not None:
            bar.close()
        try:
            write_manifest(state, reason)
        finally:
            if own_executor:
                ex.close()
    return SweepResult(name=name, out_dir=out, cell_ids=ids, records=records, computed=computed, skipped=skipped)


def _with_seed(cfg: dict, cid: str) -> dict:
    if SEED_KEY in cfg:
        return dict(cfg)
    return {**cfg, SEED_KEY: derive_seed(cid)}


def _finish_record(name: str, task: dict, res: Any, attempt: int, cells_dir: Path) -> dict:
    """Complete the worker's record (or build one from an infrastructure exception) and write it atomically."""
    cid = task["cell_id"]
    if isinstance(res, BaseException):
        tb = "".join(traceback.format_exception(type(res), res, res.__traceback__))
        res = {"cell_id": cid, "status": "error", "config": task["config"], "result": None,
               "error": {"type": type(res).__name__, "message": str(res), "traceback": tb, "where": "executor"},
               "timings": None, "versions": None, "host": None, "_table": None}
    elif not isinstance(res, dict) or res.get("cell_id") != cid:  # pragma: no cover - foreign executor
        res = {"cell_id": cid, "status": "error", "config": task["config"], "result": None,
               "error": {"type": "TypeError", "message": f"executor returned {type(res).__name__}",
                         "traceback": ""}, "timings": None, "versions": None, "host": None, "_table": None}
    table = res.pop("_table", None)
    rec = {"schema": CELL_SCHEMA, "sweep": name, **res, "seed_derived": bool(task["seed_derived"]),
           "attempt": attempt, "table": None}
    if rec["status"] == "ok" and table is not None:
        path = cells_dir / f"{cid}.parquet"
        try:
            write_atomic(path, lambda p: table.to_parquet(p, index=False))
            rec["table"] = {"file": path.name, "rows": int(len(table)), "sha256": sha256_file(path)}
        except Exception as exc:  # noqa: BLE001 - e.g. a column type Parquet cannot store
            rec["status"] = "error"
            rec["error"] = {"type": type(exc).__name__, "message": f"cannot write the cell's table: {exc}",
                            "traceback": traceback.format_exc()}
    write_json_atomic(cells_dir / f"{cid}.json", rec)
    return rec


def _progress_bar(progress: bool, name: str, total: int, initial: int):
    if not progress:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc=f"sweep {name}", unit="cell", dynamic_ncols=True)


def load_sweep(out_dir: str | os.PathLike) -> SweepResult:
    """Return the records of the sweep in ``out_dir`` (manifest and cell files), without running anything.

    Raises
    ------
    DataError
        ``out_dir/sweep.json`` is missing or malformed.
    """
    out = Path(out_dir)
    path = out / "sweep.json"
    if not path.is_file():
        raise DataError(f"no sweep manifest: {path} does not exist")
    try:
        man = json.loads(path.read_text(encoding="utf-8"))
        ids = [c["cell_id"] for c in man["cells"]]
        name = man["name"]
    except (ValueError, KeyError, TypeError) as exc:
        raise DataError(f"malformed sweep manifest {path}: {exc}") from None
    records = [_read_record(out / "cells" / f"{cid}.json") for cid in ids]
    res = SweepResult(name=name, out_dir=out, cell_ids=ids, records=records,
                      skipped=[cid for cid, r in zip(ids, records) if r is not None])
    res.state = manifest_state(man)
    return res


def manifest_state(man: Mapping[str, Any]) -> str:
    """Return the sweep's state.

    A manifest left at ``running`` by a process that no longer exists (SIGKILL, power loss) is
    ``interrupted``.
    """
    state = str(man.get("state", "unknown"))
    if state == "running" and man.get("host") == socket.gethostname() and isinstance(man.get("pid"), int) \
            and not _pid_alive(man["pid"]):
        return "interrupted"
    return state


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _sigterm_as_interrupt() -> Callable[[], None]:
    """Make SIGTERM raise KeyboardInterrupt in the main thread (so the manifest is marked and the pool closed).

    Returns the function that restores the previous handler.
    """
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def handler(signum, frame):
        raise KeyboardInterrupt("SIGTERM")

    try:
        old = signal.signal(signal.SIGTERM, handler)
    except (ValueError, OSError):  # pragma: no cover - no signals here
        return lambda: None

    def restore() -> None:
        signal.signal(signal.SIGTERM, old)

    return restore
