r"""Executors of a sweep: run a function over items serially, on a process pool or on a Dask cluster.

An executor is anything with ``map_unordered(fn, items)`` yielding ``(item, result_or_exception)`` pairs in
completion order (the :class:`Executor` protocol).  Provided: :class:`SerialExecutor`,
:class:`ProcessPoolExecutor` (the default of :func:`lmpc.studies.sweep.run_sweep`; spawned workers that die
with their parent: ``PR_SET_PDEATHSIG`` on Linux and a watchdog thread) and :class:`DaskExecutor`;
:func:`make_executor` builds one from a string (``"serial"``, ``"process[:N]"``, ``"dask"``,
``"dask:local[:N]"``, ``"tcp://HOST:PORT"``) and :func:`add_executor_arguments` / :func:`executor_from_args`
give a CLI the options.
Dask is imported only by :class:`DaskExecutor`.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import functools
import multiprocessing
import os
import pickle
import re
from collections.abc import Callable, Iterable, Iterator
from typing import Any, Protocol, TypeVar, runtime_checkable

from ..errors import ConfigurationError

__all__ = [
    "DaskExecutor",
    "Executor",
    "ProcessPoolExecutor",
    "SerialExecutor",
    "add_executor_arguments",
    "executor_from_args",
    "fn_label",
    "make_executor",
]

T = TypeVar("T")
R = TypeVar("R")


def fn_label(fn: Any) -> str:
    """Return ``"module:qualname"`` of a function (a string as it is), for records and messages."""
    if isinstance(fn, str):
        return fn
    mod = getattr(fn, "__module__", None) or "?"
    return f"{mod}:{getattr(fn, '__qualname__', type(fn).__name__)}"


@runtime_checkable
class Executor(Protocol):
    """Runs ``fn`` over ``items`` and yields ``(item, fn(item))`` -- or ``(item, exception)`` -- in completion order.

    ``fn`` and the items are picklable (``fn`` is a :func:`functools.partial` of a module-level function).
    An exception raised by ``fn`` (or by the machinery: a lost worker) is yielded, not raised; a
    ``KeyboardInterrupt`` in the caller stops the iteration and cancels what is still pending.
    """

    def map_unordered(self, fn: Callable[[T], R], items: Iterable[T]) -> Iterator[tuple[T, R | BaseException]]:
        """Yield ``(item, fn(item))`` or ``(item, exception)`` for every item, in completion order."""
        ...

    def close(self) -> None:
        """Release the resources the executor created (worker processes, a cluster client)."""
        ...


class _Closing:
    def close(self) -> None:  # pragma: no cover - trivial
        """Release the resources this executor created (nothing by default)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class SerialExecutor(_Closing):
    """Runs the cells one after the other in this process (debugging; cell functions may be lambdas)."""

    def map_unordered(self, fn: Callable[[T], R], items: Iterable[T]) -> Iterator[tuple[T, R | BaseException]]:
        """Yield ``(item, fn(item))`` or ``(item, exception)`` for every item, one after the other in this process."""
        for item in items:
            try:
                res: R | BaseException = fn(item)
            except Exception as exc:  # noqa: BLE001
                res = exc
            yield item, res

    def __repr__(self) -> str:
        return "SerialExecutor()"


class ProcessPoolExecutor(_Closing):
    """A local pool of ``max_workers`` processes (spawned, not forked), the default executor.

    Parameters
    ----------
    max_workers : int, optional
        Number of worker processes; default :func:`os.cpu_count`.
    max_in_flight : int, optional
        Tasks submitted ahead of completion (default ``2 * max_workers``), so that an interrupt cancels little
        and a long sweep does not queue every cell at once.

    Notes
    -----
    Workers are started with the ``spawn`` method on every platform: the cell function and its arguments are
    pickled, so the cell function must be importable (module-level).  The pool is created on first use and kept
    until :meth:`close` (also a context manager).
    """

    def __init__(self, max_workers: int | None = None, max_in_flight: int | None = None):
        if max_workers is None:
            max_workers = os.cpu_count() or 1
        if isinstance(max_workers, bool) or not isinstance(max_workers, int) or max_workers < 1:
            raise ConfigurationError(f"max_workers must be a positive integer, got {max_workers!r}")
        if max_in_flight is not None and (not isinstance(max_in_flight, int) or max_in_flight < 1):
            raise ConfigurationError(f"max_in_flight must be a positive integer, got {max_in_flight!r}")
        self.max_workers = max_workers
        self.max_in_flight = max_in_flight or 2 * max_workers
        self._pool: cf.ProcessPoolExecutor | None = None

    def _ensure(self) -> cf.ProcessPoolExecutor:
        if self._pool is None:
            self._pool = cf.ProcessPoolExecutor(self.max_workers, mp_context=multiprocessing.get_context("spawn"),
                                                 initializer=_worker_init, initargs=(os.getpid(),))
        return self._pool

    def map_unordered(self, fn: Callable[[T], R], items: Iterable[T]) -> Iterator[tuple[T, R | BaseException]]:
        """Yield ``(item, fn(item))`` or ``(item, exception)`` in completion order from the worker processes."""
        _check_picklable(fn)
        pool = self._ensure()
        it = iter(items)
        pending: dict[cf.Future, T] = {}
        interrupted = False

        def top_up() -> None:
            while len(pending) < self.max_in_flight:
                try:
                    item = next(it)
                except StopIteration:
                    return
                pending[pool.submit(fn, item)] = item

        try:
            top_up()
            while pending:
                done, _ = cf.wait(pending, return_when=cf.FIRST_COMPLETED)
                for fut in done:
                    item = pending.pop(fut)
                    try:
                        res: R | BaseException = fut.result()
                    except BaseException as exc:  # noqa: BLE001 - BrokenProcessPool, a KeyboardInterrupt in a worker
                        res = exc
                        if isinstance(exc, cf.process.BrokenProcessPool) and self._pool is pool:
                            self._pool = None  # a worker died: the next map_unordered starts a new pool
                    yield item, res
                top_up()
        except BaseException:
            interrupted = True
            raise
        finally:
            for fut in pending:
                fut.cancel()
            if interrupted or pending:
                # interrupted (or the consumer stopped early): do not wait for running cells
                self._pool = None
                pool.shutdown(wait=False, cancel_futures=True)

    def close(self) -> None:
        """Shut the pool down (waits for running tasks)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def __repr__(self) -> str:
        return f"ProcessPoolExecutor(max_workers={self.max_workers})"


def _check_picklable(fn: Callable) -> None:
    try:
        pickle.dumps(fn)
    except Exception as exc:  # noqa: BLE001 - pickle raises several types
        target = fn.args[0] if isinstance(fn, functools.partial) and fn.args else fn
        raise ConfigurationError(
            f"cell_fn {fn_label(target)!r} cannot be sent to worker processes ({type(exc).__name__}: {exc}); "
            "it must be a module-level function, given as the object or as a 'module:function' string "
            "(lambdas and nested functions only work with executor='serial')") from None


_ADDRESS_RE = re.compile(r"^(tcp|tls)://(\[[0-9a-fA-F:.]+\]|[A-Za-z0-9_.\-]+):(\d{1,5})$")


def _check_address(address: str, argument: str = "scheduler") -> str:
    m = _ADDRESS_RE.match(address)
    if not m or not 0 < int(m.group(3)) < 65536:
        raise ConfigurationError(
            f"{argument}: expected a Dask scheduler address 'tcp://HOST:PORT' (or 'tls://HOST:PORT'), got {address!r}")
    return address


def _import_distributed():
    try:
        import distributed
    except ImportError as exc:
        raise ConfigurationError(
            "executor: the Dask executor needs dask.distributed, which is not installed; "
            "pip install 'diesel-lmpc[dist]'") from exc
    return distributed


class DaskExecutor(_Closing):
    """Runs the cells on a Dask distributed cluster.

    Parameters
    ----------
    scheduler : None, 'local' or 'tcp://HOST:PORT'
        ``'tcp://HOST:PORT'``: connect to that running scheduler (workers must be able to import ``cell_fn``;
        results come back to this process, which writes the files, so ``out_dir`` need not be shared).
        ``'local'``: start a :class:`distributed.LocalCluster` of ``n_workers`` processes with one thread each,
        no dashboard.  ``None``: the current default Dask client if there is one, else the address in the Dask
        configuration (``scheduler-address``, ``DASK_SCHEDULER_ADDRESS``), else as ``'local'``.
    n_workers : int, optional
        Workers of a local cluster (default :func:`os.cpu_count`); ignored when connecting.
    connect_timeout : float
        Seconds to wait for a remote scheduler.
    **cluster_kwargs
        Passed to :class:`distributed.LocalCluster`.

    Notes
    -----
    The client (and cluster) is created on first use; :meth:`close` closes only what this executor created.
    Tasks are submitted with ``pure=False`` (every run computes) and cancelled on interrupt.
    """

    def __init__(self, scheduler: str | None = None, n_workers: int | None = None, connect_timeout: float = 10.0,
                 **cluster_kwargs: Any):
        if scheduler is not None:
            if not isinstance(scheduler, str):
                raise ConfigurationError(
                    f"scheduler must be None, 'local' or 'tcp://HOST:PORT', got {type(scheduler).__name__}")
            if scheduler != "local":
                _check_address(scheduler)
        if n_workers is not None and (isinstance(n_workers, bool) or not isinstance(n_workers, int)
                                      or n_workers < 1):
            raise ConfigurationError(f"n_workers must be a positive integer, got {n_workers!r}")
        if not connect_timeout > 0:
            raise ConfigurationError(f"connect_timeout must be > 0 s, got {connect_timeout!r}")
        self.scheduler = scheduler
        self.n_workers = n_workers
        self.connect_timeout = float(connect_timeout)
        self.cluster_kwargs = cluster_kwargs
        self._client = None
        self._cluster = None
        self._own_client = False

    @property
    def client(self):
        """The :class:`distributed.Client` (connecting or starting the cluster on first access)."""
        if self._client is None:
            self._start()
        return self._client

    @property
    def address(self) -> str:
        """Address of the scheduler in use."""
        return self.client.scheduler.address

    def _start(self) -> None:
        distributed = _import_distributed()
        target = self.scheduler
        if target is None:
            try:
                self._client = distributed.Client.current(allow_global=True)
                self._own_client = False
                return
            except ValueError:
                import dask

                target = dask.config.get("scheduler-address", None) or dask.config.get("scheduler_address", None)
                target = target or "local"
        if target == "local":
            kwargs = {"n_workers": self.n_workers or os.cpu_count() or 1, "threads_per_worker": 1,
                      "processes": True, "dashboard_address": None, **self.cluster_kwargs}
            if kwargs["dashboard_address"] is None and "scheduler_kwargs" not in kwargs:
                # no dashboard; the scheduler's HTTP endpoints on a free local port instead of 8787
                kwargs["scheduler_kwargs"] = {"dashboard_address": "127.0.0.1:0"}
            self._cluster = distributed.LocalCluster(**kwargs)
            self._client = distributed.Client(self._cluster, set_as_default=False)
        else:
            try:
                self._client = distributed.Client(target, timeout=self.connect_timeout, set_as_default=False)
            except (OSError, TimeoutError) as exc:
                raise ConfigurationError(
                    f"scheduler: cannot connect to the Dask scheduler at {target!r} within "
                    f"{self.connect_timeout:g} s ({type(exc).__name__}: {exc})") from None
        self._own_client = True

    def map_unordered(self, fn: Callable[[T], R], items: Iterable[T]) -> Iterator[tuple[T, R | BaseException]]:
        """Yield ``(item, fn(item))`` or ``(item, exception)`` in completion order from the Dask cluster."""
        distributed = _import_distributed()
        client = self.client
        futures = {}
        for item in items:
            fut = client.submit(fn, item, pure=False)
            futures[fut.key] = (fut, item)
        if not futures:
            return
        try:
            for fut in distributed.as_completed([f for f, _ in futures.values()], loop=client.loop):
                _, item = futures.pop(fut.key)
                try:
                    res: R | BaseException = fut.result()
                except BaseException as exc:  # noqa: BLE001 - cell errors are caught in the task; this is infra
                    res = exc
                fut.release()
                yield item, res
        finally:
            if futures:
                try:
                    client.cancel([f for f, _ in futures.values()], force=True)
                except Exception:  # noqa: BLE001 - best effort while interrupting
                    pass

    def close(self) -> None:
        """Close the client and the local cluster if this executor created them."""
        client, cluster = self._client, self._cluster
        self._client = self._cluster = None
        if client is not None and self._own_client:
            client.close()
        if cluster is not None:
            cluster.close()

    def __repr__(self) -> str:
        return f"DaskExecutor(scheduler={self.scheduler!r}, n_workers={self.n_workers!r})"


def make_executor(spec: str | Executor | None = None) -> Executor:
    """Return an executor from a specification.

    Parameters
    ----------
    spec : str, Executor or None
        ``None`` or ``"process"``: :class:`ProcessPoolExecutor` with one worker per core; ``"process:N"``: N
        workers; ``"serial"``; ``"dask"``: :class:`DaskExecutor` with ``scheduler=None`` (current client or
        configured address, else a local cluster); ``"dask:local"`` / ``"dask:local:N"``: a new local Dask
        cluster (N workers); ``"tcp://HOST:PORT"`` (or ``"dask:tcp://HOST:PORT"``, ``tls://``): an existing Dask
        scheduler.  An executor object is returned as it is.

    Raises
    ------
    ConfigurationError
        The specification is not one of these forms (the message names ``executor``).
    """
    if spec is None:
        return ProcessPoolExecutor()
    if not isinstance(spec, str):
        if callable(getattr(spec, "map_unordered", None)):
            return spec
        raise ConfigurationError(
            f"executor must be a string or an object with map_unordered(fn, items), got {type(spec).__name__}")
    s = spec.strip()
    forms = "'serial', 'process', 'process:N', 'dask', 'dask:local', 'dask:local:N' or 'tcp://HOST:PORT'"
    low = s.lower()
    if low == "serial":
        return SerialExecutor()
    if low == "process" or low.startswith("process:"):
        n = _count(s.partition(":")[2], spec, forms) if ":" in s else None
        return ProcessPoolExecutor(n)
    if low.startswith("dask:tcp://") or low.startswith("dask:tls://"):
        s, low = s[5:], low[5:]
    if low.startswith(("tcp://", "tls://")):
        _check_address(s, "executor")
        return DaskExecutor(scheduler=s)
    if low == "dask":
        return DaskExecutor()
    if low == "dask:local" or low.startswith("dask:local:"):
        rest = s[len("dask:local"):]
        n = _count(rest[1:], spec, forms) if rest else None
        return DaskExecutor(scheduler="local", n_workers=n)
    raise ConfigurationError(f"executor: expected {forms}, got {spec!r}")


def _count(text: str, spec: str, forms: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1 or str(n) != text.strip():
        raise ConfigurationError(f"executor: the number of workers in {spec!r} must be a positive integer; "
                                 f"expected {forms}")
    return n


def add_executor_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--executor SPEC`` and ``--scheduler ADDRESS`` to a CLI (sub)parser (see :func:`executor_from_args`)."""
    parser.add_argument("--executor", default=None, metavar="SPEC",
                        help="serial | process[:N] (default, N = cores) | dask | dask:local[:N] | tcp://HOST:PORT")
    parser.add_argument("--scheduler", default=None, metavar="ADDRESS",
                        help="run the sweep on the Dask scheduler at tcp://HOST:PORT ('local': a local Dask "
                             "cluster); overrides --executor")


def executor_from_args(args: argparse.Namespace) -> Executor:
    """Return the executor chosen by :func:`add_executor_arguments`'s options."""
    scheduler = getattr(args, "scheduler", None)
    if scheduler:
        return make_executor("dask:local" if scheduler == "local" else scheduler)
    return make_executor(getattr(args, "executor", None))


def _worker_init(parent_pid: int) -> None:
    """Start a pool worker so that it dies with the parent.

    Linux: PR_SET_PDEATHSIG; everywhere: a watchdog thread that exits when the parent is gone (a SIGKILLed
    sweep leaves no worker -- and so no resource tracker -- behind).
    """
    import threading
    import time

    try:
        import ctypes
        import signal

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)        # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError, ValueError):         # pragma: no cover - not Linux
        pass
    if os.getppid() != parent_pid:
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(0.5)
            if os.getppid() != parent_pid:
                os._exit(1)

    threading.Thread(target=watch, name="lmpc-sweep-parent-watch", daemon=True).start()
