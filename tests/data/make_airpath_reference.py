"""Regenerate ``tests/data/airpath_reference.npz``: what the airpath MPC saw and did on a few short runs.

Each case runs :class:`lmpc.control.airpath.AirpathMPC` in a closed loop (a case-study window through
:func:`lmpc.sim.run_closed_loop`, or set-point steps on the engine plant) and records, per 20-ms step, the
controller's inputs (the measured engine state, the four references) and outputs (the applied command,
its feed-forward and feedback parts, the status).  ``tests/test_airpath_reference.py`` replays the recorded
inputs into the current controller and compares the outputs.

The committed file was written by the airpath MPC *before* it became a composition of two
:class:`lmpc.LinearizedMPC` (commit ef0a010)::

    git worktree add /tmp/wt-old ef0a010
    PYTHONPATH=/tmp/wt-old python tests/data/make_airpath_reference.py tests/data/airpath_reference.npz

Only public API is used (``AirpathMPC(**kw)``, ``reset``, ``step``), so the script runs on both versions.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

N_E, W, U0 = 1200.0, 100.0, (72.3, 28.9)
REF_KEYS = ("p_im_ref", "chi_ref", "n_e", "w_inj")

#: name -> (constructor keywords, run): run "cycle:<start>:<duration>" (case study) or "steps:<n>" (plant)
CASES = {
    "default": ({}, "cycle:4.0:6.0"),
    "long_horizon": ({"long": True}, "cycle:4.0:6.0"),
    "daqp_condensed": ({"solver": "qpsolvers:daqp", "condensed": True}, "cycle:14.0:3.0"),
    "own_setpoint": ({"fb_linearization": "own", "fb_reference": "setpoint"}, "cycle:4.0:3.0"),
    "unreachable": ({}, "steps:250"),
    "ipopt": ({"variant": "ipopt"}, "cycle:4.5:1.0"),
}


class Recorder:
    """Wraps a controller and records every ``reset`` and ``step`` call (inputs and outputs), in order."""

    def __init__(self, ctrl) -> None:
        self.ctrl = ctrl
        self.rows: list[dict] = []

    def __getattr__(self, name):
        return getattr(self.ctrl, name)

    def reset(self, measurement, references=None, **kw):
        u0 = kw.get("u0")
        mu = [measurement.get("u_egr", np.nan), measurement.get("u_vgt", np.nan)]
        self.rows.append({"kind": 1, "x": np.asarray(measurement["x"], dtype=float).copy(),
                          "u0": np.full(2, np.nan) if u0 is None else np.asarray(u0, dtype=float).reshape(2),
                          "meas_u": np.asarray(mu, dtype=float)})
        return self.ctrl.reset(measurement, references, **kw)

    def step(self, measurement, references):
        x = np.asarray(measurement["x"], dtype=float).copy()
        r = [float(np.asarray(references[k]).reshape(-1)[0]) for k in REF_KEYS]
        st = self.ctrl.step({"x": x}, dict(zip(REF_KEYS, r)))
        self.rows.append({"kind": 0, "x": x, "refs": np.array(r), "u": np.array(st.u, dtype=float),
                          "u_ff": np.array(st.info["u_ff"], dtype=float),
                          "u_fb": np.array(st.info["u_fb"], dtype=float), "status": str(st.status),
                          "fallback": st.fallback or ""})
        return st


def make(kw):
    from lmpc.control.airpath import AirpathMPC

    kw = dict(kw)
    return AirpathMPC.long_horizon(**{k: v for k, v in kw.items() if k != "long"}) if kw.get("long") \
        else AirpathMPC(**kw)


def run_case(kw, run):
    """Run one case; returns the :class:`Recorder` (reset state and rows)."""
    rec = Recorder(make(kw))
    kind, *args = run.split(":")
    if kind == "cycle":
        from lmpc.cycles import load_cycle
        from lmpc.sim import run_closed_loop

        run_closed_loop(load_cycle("case-study"), rec, t_start=float(args[0]), duration=float(args[1]),
                        progress=False)
        return rec
    from lmpc.engine.plant import EnginePlant
    from lmpc.engine.steady import steady_state

    pl = EnginePlant()
    pl.reset(u0=(W, U0[0], U0[1], N_E), steady=True)
    n = int(args[0])
    ss = steady_state(N_E, W, 60.0, 27.0)
    far = {"p_im_ref": 320.0, "chi_ref": 0.45, "n_e": N_E, "w_inj": W}          # unreachable
    back = {"p_im_ref": ss.outputs["p_im"] * 1e-3, "chi_ref": ss.outputs["x_egr"], "n_e": N_E, "w_inj": W}
    rec.reset({"x": pl.x}, far, u0=U0)
    for k in range(n):
        st = rec.step({"x": pl.x}, far if k < 120 else back)
        pl.step(W, st.u[0], st.u[1], N_E, n_steps=4)
    return rec


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    out = Path(argv[0] if argv else Path(__file__).with_name("airpath_reference.npz"))
    data: dict[str, np.ndarray] = {}
    for name, (kw, run) in CASES.items():
        rows = run_case(kw, run).rows
        data[f"{name}/kind"] = np.array([r["kind"] for r in rows], dtype=int)
        data[f"{name}/x"] = np.array([r["x"] for r in rows], dtype=float)
        for key, n in (("refs", 4), ("u0", 2), ("meas_u", 2), ("u", 2), ("u_ff", 2), ("u_fb", 2)):
            data[f"{name}/{key}"] = np.array([r.get(key, np.full(n, np.nan)) for r in rows], dtype=float)
        data[f"{name}/status"] = np.array([r.get("status", "") for r in rows])
        data[f"{name}/fallback"] = np.array([r.get("fallback", "") for r in rows])
        print(name, len(rows), "calls", file=sys.stderr)
    np.savez_compressed(out, **data)
    print(out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
