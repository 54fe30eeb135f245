"""Sweeps (lmpc.studies.sweep): grid and ids, per-cell atomic records, resume after errors and interrupts,
identical results on the serial, process-pool and Dask executors (a real local Dask cluster)."""

from __future__ import annotations

import json
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from lmpc.errors import ConfigurationError, DataError
from lmpc.studies.executors import (
    DaskExecutor,
    Executor,
    ProcessPoolExecutor,
    SerialExecutor,
    executor_from_args,
    make_executor,
)
from lmpc.studies.sweep import (
    SEED_KEY,
    cell_id,
    derive_seed,
    grid,
    load_sweep,
    resolve_cell_fn,
    run_sweep,
)


# ------------------------------------------------------------------------------------------------ cell functions
# Module-level so that spawned workers and Dask workers can import them.
def noisy_cell(config: dict) -> tuple[dict, pd.DataFrame]:
    """A small closed-loop-like cell with randomness: a noisy first-order system driven towards a set-point."""
    rng = np.random.default_rng(config[SEED_KEY])
    n, a, sp = 50, float(config["a"]), float(config["setpoint"])
    x = np.zeros(n)
    for k in range(1, n):
        x[k] = a * x[k - 1] + (1 - a) * sp + 0.1 * rng.standard_normal()
    cost = float(np.sum((x - sp) ** 2))
    table = pd.DataFrame({"k": np.arange(n), "x": x})
    return {"cost": cost, "final": x[-1], "stats": {"max": x.max(), "argmax": int(x.argmax())},
            "trace_head": x[:3]}, table


def logged_cell(config: dict) -> dict:
    """Writes one marker file per call in ``config['log']``; raises on request (``fail``/``interrupt`` files)."""
    log = Path(config["log"])
    x = config["x"]
    (log / f"{x}.{uuid.uuid4().hex}").touch()
    if x == config.get("interrupt_at") and (log / "interrupt").exists():
        raise KeyboardInterrupt
    if x == config.get("fail_at") and (log / "fail").exists():
        raise RuntimeError(f"cell x={x} failed on purpose")
    if x == config.get("flaky_at") and not (log / "flaked").exists():
        (log / "flaked").touch()
        raise RuntimeError("transient failure")
    return {"y": x * x, "seed_seen": config[SEED_KEY]}


def bad_result_cell(config: dict) -> dict:
    return {"obj": object()}


def calls(log: Path) -> dict[int, int]:
    out: dict[int, int] = {}
    for p in log.iterdir():
        if p.name.split(".")[0].isdigit():
            out[int(p.name.split(".")[0])] = out.get(int(p.name.split(".")[0]), 0) + 1
    return out


@pytest.fixture
def log(tmp_path) -> Path:
    p = tmp_path / "calls"
    p.mkdir()
    return p


@pytest.fixture(scope="module")
def dask_cluster():
    distributed = pytest.importorskip("distributed")
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                       scheduler_kwargs={"dashboard_address": "127.0.0.1:0"})  # not port 8787
    try:
        yield cluster
    finally:
        cluster.close()


# ---------------------------------------------------------------------------------------------------- grid & ids
def test_grid_is_a_stable_cartesian_product_with_exclusions():
    g = grid(variant=["lti", "sqp"], horizon=[5, 10], warm=[True, False],
             exclude=lambda c: c["variant"] == "lti" and not c["warm"])
    assert [tuple(c.values()) for c in g] == [
        ("lti", 5, True), ("lti", 10, True),
        ("sqp", 5, True), ("sqp", 5, False), ("sqp", 10, True), ("sqp", 10, False)]
    assert g.n_excluded == 2 and g.axes == {"variant": ["lti", "sqp"], "horizon": [5, 10], "warm": [True, False]}
    assert g == grid(variant=["lti", "sqp"], horizon=[5, 10], warm=[True, False],
                     exclude=lambda c: c["variant"] == "lti" and not c["warm"])
    # positional mapping (an axis may be called "exclude"), numpy values made plain, fixed value as 1-list
    g2 = grid({"exclude": [0, 1]}, k=np.arange(2), cycle=["whtc"])
    assert g2 == [{"exclude": 0, "k": 0, "cycle": "whtc"}, {"exclude": 0, "k": 1, "cycle": "whtc"},
                  {"exclude": 1, "k": 0, "cycle": "whtc"}, {"exclude": 1, "k": 1, "cycle": "whtc"}]
    assert type(g2[0]["k"]) is int


@pytest.mark.parametrize("kwargs, match", [
    ({"backend": "osqp"}, "axis 'backend' must be a list"),
    ({"horizon": []}, "axis 'horizon' has no values"),
    ({"horizon": 10}, "axis 'horizon' must be a list"),
    ({"f": [object()]}, "axis 'f'.*not JSON-serialisable"),
    ({"exclude": 3, "h": [1]}, "exclude must be a callable"),
])
def test_grid_rejects_bad_axes(kwargs, match):
    with pytest.raises(ConfigurationError, match=match):
        grid(**kwargs)
    with pytest.raises(ConfigurationError, match="given twice"):
        grid({"h": [1]}, h=[2])


def test_cell_ids_are_stable_and_depend_only_on_name_and_config():
    cid = cell_id("tradeoff", {"variant": "rti", "horizon": 10})
    assert cid == "ac49dc700e17f41e"  # pinned: ids must not change between lmpc versions (resume)
    assert cid == cell_id("tradeoff", {"horizon": 10, "variant": "rti"})  # key order irrelevant
    assert cid == cell_id("tradeoff", {"horizon": np.int64(10), "variant": "rti"})
    assert cid != cell_id("other", {"variant": "rti", "horizon": 10})
    assert cid != cell_id("tradeoff", {"variant": "rti", "horizon": 10.0})
    assert derive_seed(cid) == derive_seed(cid) and 0 <= derive_seed(cid) < 2**31
    assert derive_seed(cid) != derive_seed(cell_id("tradeoff", {"variant": "rti", "horizon": 20}))
    with pytest.raises(ConfigurationError, match="keys must be strings"):
        cell_id("s", {1: 2})


# ------------------------------------------------------------------------------------------- records and errors
def test_a_failing_cell_writes_an_error_record_and_the_others_complete(tmp_path, log):
    (log / "fail").touch()
    cells = grid(x=[0, 1, 2, 3], log=[str(log)], fail_at=[2])
    out = tmp_path / "sw"
    res = run_sweep("err", logged_cell, cells, out, executor="serial", progress=False)
    assert [r["status"] for r in res.records] == ["ok", "ok", "error", "ok"]
    assert len(res.failed) == 1 and not res.ok
    err = json.loads((out / "cells" / f"{res.cell_ids[2]}.json").read_text())
    assert err["status"] == "error" and err["result"] is None
    assert err["error"]["type"] == "RuntimeError" and "x=2 failed on purpose" in err["error"]["message"]
    assert "Traceback" in err["error"]["traceback"] and "logged_cell" in err["error"]["traceback"]
    ok = json.loads((out / "cells" / f"{res.cell_ids[3]}.json").read_text())
    assert ok["result"]["y"] == 9 and ok["config"]["x"] == 3 and ok["sweep"] == "err"
    assert {"started", "finished", "elapsed_s"} <= set(ok["timings"]) and ok["host"]["pid"] > 0
    assert "numpy" in ok["versions"] and ok["seed_derived"] is True
    assert not [p for p in (out / "cells").iterdir() if p.name.startswith(".")]  # no temporary files left
    man = json.loads((out / "sweep.json").read_text())
    assert man["state"] == "incomplete" and man["counts"] == {"ok": 3, "error": 1, "pending": 0}
    assert man["axes"]["x"] == [0, 1, 2, 3] and len(man["cells"]) == 4 and "numpy" in man["versions"]
    df = res.to_pandas()
    assert list(df["status"]) == ["ok", "ok", "error", "ok"] and df["error"].iloc[2].startswith("RuntimeError")

    # retry_errors=False keeps the error without calling anything
    before = calls(log)
    res2 = run_sweep("err", logged_cell, cells, out, executor="serial", progress=False, retry_errors=False)
    assert calls(log) == before and len(res2.failed) == 1 and res2.computed == []
    # by default the error cell (only) is run again; now it succeeds
    (log / "fail").unlink()
    res3 = run_sweep("err", logged_cell, cells, out, executor="serial", progress=False)
    assert res3.ok and res3.computed == [res.cell_ids[2]]
    assert calls(log) == {0: 1, 1: 1, 2: 2, 3: 1}
    assert json.loads((out / "sweep.json").read_text())["state"] == "complete"
    assert load_sweep(out).to_pandas().equals(res3.to_pandas())


def test_bad_results_are_recorded_and_retries_rerun_within_the_run(tmp_path, log):
    res = run_sweep("bad", bad_result_cell, [{"a": 1}], tmp_path / "bad", executor="serial", progress=False)
    assert res.records[0]["status"] == "error" and "not JSON-serialisable" in res.records[0]["error"]["message"]

    cells = grid(x=[0, 1], log=[str(log)], flaky_at=[1])
    res = run_sweep("flaky", logged_cell, cells, tmp_path / "flaky", executor="serial", progress=False, retries=1)
    assert res.ok and [r["attempt"] for r in res.records] == [1, 2]
    assert calls(log) == {0: 1, 1: 2}


def test_resume_skips_cells_finished_ok(tmp_path, log):
    cells = grid(x=[0, 1, 2], log=[str(log)])
    out = tmp_path / "sw"
    first = run_sweep("res", logged_cell, cells, out, executor="serial", progress=False)
    assert first.ok and calls(log) == {0: 1, 1: 1, 2: 1}
    (out / "cells" / f"{first.cell_ids[1]}.json").unlink()  # as if cell 1 had never finished
    again = run_sweep("res", logged_cell, cells, out, executor="serial", progress=False)
    assert calls(log) == {0: 1, 1: 2, 2: 1}
    assert again.computed == [first.cell_ids[1]] and set(again.skipped) == {first.cell_ids[0], first.cell_ids[2]}
    assert again.records[0]["timings"] == first.records[0]["timings"]  # read back, not recomputed
    # a grown grid only runs the new cells
    bigger = grid(x=[0, 1, 2, 3], log=[str(log)])
    run_sweep("res", logged_cell, bigger, out, executor="serial", progress=False)
    assert calls(log) == {0: 1, 1: 2, 2: 1, 3: 1}


def test_interrupted_sweep_resumes_without_redoing_finished_cells(tmp_path, log):
    k = 3
    (log / "interrupt").touch()
    cells = grid(x=list(range(6)), log=[str(log)], interrupt_at=[k])
    out = tmp_path / "sw"
    with pytest.raises(KeyboardInterrupt):
        run_sweep("intr", logged_cell, cells, out, executor="serial", progress=False)
    ids = [cell_id("intr", c) for c in cells]
    done = {p.stem for p in (out / "cells").glob("*.json")}
    assert done == set(ids[:k])
    assert all(json.loads((out / "cells" / f"{i}.json").read_text())["status"] == "ok" for i in ids[:k])
    man = json.loads((out / "sweep.json").read_text())
    assert man["state"] == "interrupted" and man["counts"] == {"ok": k, "error": 0, "pending": 6 - k}

    (log / "interrupt").unlink()
    res = run_sweep("intr", logged_cell, cells, out, executor="serial", progress=False)
    assert res.ok and res.computed == ids[k:] and res.skipped == ids[:k]
    assert calls(log) == {0: 1, 1: 1, 2: 1, 3: 2, 4: 1, 5: 1}  # cell k was started once, interrupted, redone


# -------------------------------------------------------------------------------------- determinism on executors
def test_identical_results_on_serial_process_pool_and_dask(tmp_path, dask_cluster):
    cells = grid(a=[0.5, 0.9], setpoint=[1.0, 2.0], exclude=lambda c: c["a"] == 0.9 and c["setpoint"] == 2.0)
    cells.append({"a": 0.7, "setpoint": 1.5, "seed": 7})  # explicit seed is kept
    runs = {
        "serial": run_sweep("det", noisy_cell, cells, tmp_path / "serial", executor="serial", progress=False),
        "process": run_sweep("det", f"{__name__}:noisy_cell", cells, tmp_path / "process",
                             executor=ProcessPoolExecutor(2), progress=False),
        "dask": run_sweep("det", noisy_cell, cells, tmp_path / "dask",
                          executor=dask_cluster.scheduler_address, progress=False),
    }
    ref = runs["serial"].to_pandas()
    assert list(ref.columns[:5]) == ["cell_id", "status", "a", "setpoint", "seed"]
    assert {"cost", "final", "stats.max", "stats.argmax"} <= set(ref.columns) and "trace_head" not in ref.columns
    assert (ref["status"] == "ok").all() and ref["seed"].iloc[-1] == 7
    assert ref["seed"].iloc[0] == derive_seed(cell_id("det", cells[0]))
    assert ref["cost"].nunique() == len(cells)  # the cells really differ
    for name, res in runs.items():
        assert res.ok, (name, res.failed)
        pd.testing.assert_frame_equal(res.to_pandas(), ref, check_exact=True, obj=name)
        pd.testing.assert_frame_equal(res.tables(), runs["serial"].tables(), check_exact=True, obj=name)
        assert [r["result"] for r in res.records] == [r["result"] for r in runs["serial"].records]
    hosts = {r["host"]["pid"] for r in runs["dask"].records}
    assert all(pid != runs["serial"].records[0]["host"]["pid"] for pid in hosts)  # ran on the workers
    assert runs["serial"].records[0]["table"]["rows"] == 50
    assert runs["process"].table(runs["process"].cell_ids[0])["x"].iloc[0] == 0.0


def test_dask_executor_local_cluster_and_tcp_connection(tmp_path, dask_cluster, log):
    address = dask_cluster.scheduler_address
    ex = make_executor(address)
    assert isinstance(ex, DaskExecutor) and ex.scheduler == address
    cells = grid(x=[0, 1, 2], log=[str(log)], fail_at=[1])
    (log / "fail").touch()
    with ex:
        assert ex.address == address
        res = run_sweep("tcp", logged_cell, cells, tmp_path / "tcp", executor=ex, progress=False)
        assert [r["status"] for r in res.records] == ["ok", "error", "ok"]
        assert "failed on purpose" in res.failed[0]["error"]["traceback"]
        # the executor we passed in is not closed by run_sweep: it can run another sweep
        (log / "fail").unlink()
        res = run_sweep("tcp", logged_cell, cells, tmp_path / "tcp", executor=ex, progress=False)
        assert res.ok and res.computed == [res.cell_ids[1]]
    assert ex._client is None
    # the cluster we connected to is still up (the executor closed only its client)
    assert dask_cluster.scheduler_address == address and len(dask_cluster.workers) == 2

    with DaskExecutor("local", n_workers=1) as local:
        res = run_sweep("loc", noisy_cell, [{"a": 0.5, "setpoint": 1.0}], tmp_path / "loc", executor=local,
                        progress=False)
        cluster = local._cluster
        assert res.ok and cluster is not None
    assert local._cluster is None and cluster.status.name == "closed"


def test_unreachable_scheduler_is_a_configuration_error():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(ConfigurationError, match="cannot connect to the Dask scheduler"):
        _ = DaskExecutor(f"tcp://127.0.0.1:{port}", connect_timeout=0.5).client


# ------------------------------------------------------------------------------------------ executors, arguments
def test_make_executor_parses_specs():
    assert isinstance(make_executor("serial"), SerialExecutor)
    assert isinstance(make_executor(None), ProcessPoolExecutor)
    assert make_executor("process").max_workers >= 1
    assert make_executor("process:3").max_workers == 3
    d = make_executor("dask")
    assert isinstance(d, DaskExecutor) and d.scheduler is None and d._client is None  # lazy: nothing started
    d = make_executor("dask:local")
    assert d.scheduler == "local" and d.n_workers is None
    assert make_executor("dask:local:2").n_workers == 2
    assert make_executor("tcp://10.0.0.5:8786").scheduler == "tcp://10.0.0.5:8786"
    assert make_executor("dask:tcp://sched.example:8786").scheduler == "tcp://sched.example:8786"
    ser = SerialExecutor()
    assert make_executor(ser) is ser and isinstance(ser, Executor)
    import argparse

    from lmpc.studies.executors import add_executor_arguments

    p = argparse.ArgumentParser()
    add_executor_arguments(p)
    assert executor_from_args(p.parse_args(["--scheduler", "tcp://h:1"])).scheduler == "tcp://h:1"
    assert isinstance(executor_from_args(p.parse_args(["--executor", "serial"])), SerialExecutor)


@pytest.mark.parametrize("spec", ["proc", "process:0", "process:x", "process:-2", "dask:local:0", "dask:remote",
                                  "tcp://host", "tcp://host:99999", "http://host:8786", "", 42])
def test_make_executor_rejects_bad_specs(spec):
    with pytest.raises(ConfigurationError, match="executor"):
        make_executor(spec)


def test_argument_errors_name_the_argument(tmp_path):
    with pytest.raises(ConfigurationError, match="cell_fn .*module-level"):
        run_sweep("l", lambda c: {}, [{"a": 1}], tmp_path / "l", executor=ProcessPoolExecutor(1), progress=False)
    for ref, match in [("no_such_module_xyz:f", "cannot import module"), ("lmpc.studies.sweep:nope", "no attribute"),
                       ("justaname", "'module:function'"), ("lmpc.studies.sweep:SEED_KEY", "not a function")]:
        with pytest.raises(ConfigurationError, match=match):
            resolve_cell_fn(ref)
    assert resolve_cell_fn("lmpc.studies.sweep:demo_cell").__name__ == "demo_cell"
    with pytest.raises(ConfigurationError, match=r"cells\[1\] duplicates cells\[0\]"):
        run_sweep("d", logged_cell, [{"a": 1}, {"a": 1}], tmp_path / "d", executor="serial", progress=False)
    with pytest.raises(ConfigurationError, match=r"cells\[0\] must be a dict"):
        run_sweep("d", logged_cell, [3], tmp_path / "d", executor="serial", progress=False)
    with pytest.raises(ConfigurationError, match="retries"):
        run_sweep("d", logged_cell, [], tmp_path / "d", executor="serial", retries=-1)
    run_sweep("one", "lmpc.studies.sweep:demo_cell", [{"n": 4}], tmp_path / "o", executor="serial", progress=False)
    with pytest.raises(ConfigurationError, match="out_dir .* holds sweep 'one'"):
        run_sweep("two", "lmpc.studies.sweep:demo_cell", [{"n": 4}], tmp_path / "o", executor="serial")
    with pytest.raises(DataError, match="no sweep manifest"):
        load_sweep(tmp_path / "nothing")


def test_progress_bar_and_empty_sweep(tmp_path, capsys):
    res = run_sweep("p", "lmpc.studies.sweep:demo_cell", grid(n=[4, 8]), tmp_path / "p", executor="serial",
                    progress=True)
    assert res.ok and "2/2" in capsys.readouterr().err
    empty = run_sweep("e", "lmpc.studies.sweep:demo_cell", [], tmp_path / "e", executor="serial", progress=False)
    assert empty.ok and empty.to_pandas().empty


def test_import_is_light():
    code = ("import sys, lmpc, lmpc.studies.sweep; "
            "bad = [m for m in ('dask', 'distributed', 'pandas', 'tqdm') if m in sys.modules]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)
