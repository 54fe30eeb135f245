"""Issue 15: sweeps verify cell hashes on resume, mark the manifest interrupted on any exit, leave no orphans."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from test_sweep import noisy_cell

from lmpc.studies.executors import SerialExecutor
from lmpc.studies.sweep import cell_id, grid, load_sweep, manifest_state, run_sweep


def test_garbage_cell_table_on_resume_is_recomputed(tmp_path):
    """Before: a garbage cell Parquet counted as done (its recorded hash was not checked)."""
    cells = grid(a=[0.5, 0.8], setpoint=[1.0])
    out = tmp_path / "sw"
    first = run_sweep("h", noisy_cell, cells, out, executor="serial", progress=False)
    ids = [cell_id("h", c) for c in cells]
    rec = json.loads((out / "cells" / f"{ids[0]}.json").read_text())
    (out / "cells" / rec["table"]["file"]).write_bytes(b"not a parquet file")
    with pytest.warns(UserWarning, match="does not match its recorded sha256"):
        again = run_sweep("h", noisy_cell, cells, out, executor="serial", progress=False)
    assert again.computed == [ids[0]] and again.skipped == [ids[1]]
    assert again.table(ids[0]).equals(first.table(ids[0]))        # same seed, same table


class _Exploding(SerialExecutor):
    def map_unordered(self, fn, items):
        raise RuntimeError("scheduler lost")
        yield  # pragma: no cover


def test_any_exit_marks_the_manifest_interrupted_with_the_reason(tmp_path):
    out = tmp_path / "sw"
    with pytest.raises(RuntimeError):
        run_sweep("x", noisy_cell, grid(a=[0.5], setpoint=[1.0]), out, executor=_Exploding(), progress=False)
    man = json.loads((out / "sweep.json").read_text())
    assert man["state"] == "interrupted" and "scheduler lost" in man["reason"]


def test_a_manifest_left_running_by_a_dead_process_reads_interrupted(tmp_path):
    out = tmp_path / "sw"
    run_sweep("d", noisy_cell, grid(a=[0.5], setpoint=[1.0]), out, executor="serial", progress=False)
    man = json.loads((out / "sweep.json").read_text())
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()                                          # a pid that no longer exists
    man.update(state="running", pid=p.pid)
    (out / "sweep.json").write_text(json.dumps(man))
    assert manifest_state(man) == "interrupted" and load_sweep(out).state == "interrupted"
    man["pid"] = os.getpid()                          # alive: still running
    assert manifest_state(man) == "running"


def _children(pid: int) -> set[int]:
    kids = set()
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                kids.add(int(d.name))
    return kids


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc (Linux)")
def test_sigkill_of_the_parent_leaves_no_worker_or_resource_tracker(tmp_path):
    """Before: a SIGKILLed sweep left its pool worker and resource tracker running."""
    script = tmp_path / "run.py"
    script.write_text(textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from lmpc.studies.executors import ProcessPoolExecutor
        from lmpc.studies.sweep import grid, run_sweep
        from test_sweep_faults import slow_cell
        if __name__ == "__main__":
            run_sweep("k", slow_cell, grid(i=list(range(8))), {str(tmp_path / 'sw')!r},
                      executor=ProcessPoolExecutor(2), progress=False)
    """))
    (tmp_path / "sw").mkdir()
    parent = subprocess.Popen([sys.executable, str(script)], env={**os.environ, "LMPC_TEST_SWEEP_DIR": str(tmp_path / "sw")})
    try:
        deadline = time.time() + 60
        kids: set[int] = set()
        while time.time() < deadline:
            kids = _children(parent.pid)
            if len(kids) >= 3 and (tmp_path / "sw" / "started").exists():    # 2 workers + the resource tracker
                break
            time.sleep(0.2)
        assert len(kids) >= 2, kids
        parent.send_signal(signal.SIGKILL)
        parent.wait()
        deadline = time.time() + 15
        while time.time() < deadline and any(_alive(k) for k in kids):
            time.sleep(0.2)
        assert not any(_alive(k) for k in kids), [k for k in kids if _alive(k)]
        assert load_sweep(tmp_path / "sw").state == "interrupted"
    finally:
        if parent.poll() is None:
            parent.kill()


def slow_cell(config: dict) -> dict:
    import os as _os
    from pathlib import Path as _P

    out = _P(_os.environ.get("LMPC_TEST_SWEEP_DIR", "."))
    (out / "started").touch() if out.is_dir() else None
    time.sleep(30)
    return {"i": config["i"]}
