r"""``lmpc bench airpath-steps``: set-point steps of the airpath MPC against open-loop actuator steps.

The cases, metrics and goals are those of :mod:`lmpc.studies.airpath_steps` (a grid of operating points over
the engine's range, six steps to steady states of the plant each, 90 % settling, overshoot, steady errors,
step times, and ``step_phase_ms_p50``: the median per phase of the step -- steady-state target, prepare,
linearize, QP update, QP solve, ``other`` (the rest of the step), ``model`` (the compiled model evaluations
within the phases) and ``compiled`` (model + solve)).  Controllers on the same cases: the closed loops' default, :func:`lmpc.control.airpath.make_airpath`
= :meth:`AirpathMPC.fast_tracking` (top-level keys), the paper's composition ``AirpathMPC()`` (``paper``, same
keys) and the 1-s composition :meth:`AirpathMPC.long_horizon` (``long_horizon``), plus ``reachable_set_check``,
``dropped_steps`` and the per-case rows (``cases``: ``mpc``, ``mpc_paper``, ``mpc_long_horizon``), and the
physical limit of p_im settling (:func:`lmpc.studies.airpath_steps.settling_bound` on every case with a p_im
step: the fastest settling found over bang-bang actuator sequences on the plant's own equations; keys
``settle_ratio_pim_bound_median``, ``settle_ratio_pim_bound_max``, ``settle_pim_bound_s_median``,
``settle_ratio_pim_mpc_over_bound_median``, ``bound`` per case); ``--options JSON`` adds a controller
(keywords of :func:`lmpc.studies.airpath_steps.controller_factory`, preset ``"default"`` = ``AirpathMPC()``
unless given, e.g. ``'{"preset": "fast", "chi_band": 0.0}'``) under ``options`` (same keys) and
``mpc_options`` per case; ``--no-paper`` / ``--no-long`` / ``--no-bound`` skip the paper's controller, the
1-s composition and the settling bound; ``--study`` adds the weight study (the table in docs/airpath.md),
``--study-only`` runs only that.  The process is pinned to one core (``--cpu``, default 0; -1: none).
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

__all__ = ["main", "run"]


def run(*, quick: bool = False, T: float | None = None, study: bool = False, study_only: bool = False,
        cpu: int = 0, options: dict[str, Any] | None = None, long: bool = True,
        bound: bool = True, paper: bool = True) -> dict[str, Any]:
    """Return the benchmark's JSON object (the options of :func:`main`).

    Raises
    ------
    ConfigurationError
        If ``T`` is not above 1 s, or ``options`` is not a dict of valid controller keywords.
    """
    from ..control.airpath import make_airpath
    from ..errors import ConfigurationError
    from ..io import pinned_to_core, stdout_to_stderr
    from ..studies import airpath_steps as S

    T = T if T is not None else (3.0 if quick else 6.0)
    if not (T > 1.0):
        raise ConfigurationError(f"--T must be > 1 s, got {T}")
    make_opt = None
    if options is not None:
        if not isinstance(options, dict):
            raise ConfigurationError(f"--options must be a JSON object of AirpathMPC keywords, got {options!r}")
        opt_kw = {"preset": "default", **options}
        make_opt = S.controller_factory(opt_kw)
        try:
            opt_config = make_opt().config()
        except TypeError as e:
            raise ConfigurationError(f"--options: {e}") from None
    t0 = time.perf_counter()
    with stdout_to_stderr(), pinned_to_core(cpu):
        out: dict[str, Any] = {}
        if not study_only:
            pts = S.grid_points(quick)
            dropped: list = []
            cases = S.step_cases(pts, dropped=dropped)
            ol = [S.run_case(c, None, T=T) for c in cases]
            rows = S.run_steps(cases, make_airpath, T, ol)
            out = S.summarize(rows)
            # the settling bound of every case with a p_im step (a smoke run: of the first two)
            with_p = [i for i, c in enumerate(cases) if c["kind"] in ("p_im", "joint")][:2 if quick else None]
            bounds = [S.settling_bound(c, T=T) if i in with_p and bound else None for i, c in enumerate(cases)]
            out.update(S.bound_summary(cases, bounds, ol, rows))
            others = {}
            for key, on, preset in (("paper", paper, "default"), ("long_horizon", long, "long")):
                if on:
                    make = S.controller_factory({"preset": preset})
                    others[key] = S.run_steps(cases, make, T, ol)
                    out[key] = S.summarize(others[key]) | S.bound_summary(cases, bounds, ol, others[key])
                    out[key]["config"] = make().config()
            opt_rows = S.run_steps(cases, make_opt, T, ol) if make_opt is not None else None
            if opt_rows is not None:
                out["options"] = S.summarize(opt_rows) | S.bound_summary(cases, bounds, ol, opt_rows)
                out["options"]["config"] = opt_config
                out["options"]["options"] = options
            out["config"] = make_airpath().config()
            out["operating_points"] = pts
            out["dropped_steps"] = dropped
            out["reachable_set_check"] = S.reachable_set_check(pts[::2] if not quick else pts[:1],
                                                               n=40 if not quick else 10)
            out["T_s"] = T
            out["cases"] = []
            for i, (r, b) in enumerate(zip(rows, bounds)):
                row = {k: v for k, v in r.items() if k not in ("mpc", "open_loop")} | {
                    "mpc": _public(r["mpc"]), "open_loop": r["open_loop"],
                    "bound": None if b is None else {k: v for k, v in b.items() if k != "plant"}}
                for key, other in others.items():
                    row[f"mpc_{key}"] = _public(other[i]["mpc"])
                if opt_rows is not None:
                    row["mpc_options"] = _public(opt_rows[i]["mpc"])
                out["cases"].append(row)
        if study or study_only:
            sc = S.step_cases(S.operating_points(**S.STUDY_POINTS))
            out["weight_study"] = S.weight_study(sc, T)
            out["weight_study_choice"] = S.study_choice(out["weight_study"])
            out["weight_study_table"] = S.study_table(out["weight_study"])
    out["wall_s"] = time.perf_counter() - t0
    out["cpu"] = cpu
    return out


def _public(m: dict[str, Any]) -> dict[str, Any]:
    """Return the metrics of one run without the raw per-step timings (keys starting with ``_``)."""
    return {k: v for k, v in m.items() if not k.startswith("_")}


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv``, run :func:`run` and print its JSON (``--cases-out``: the per-case rows to a file too)."""
    ap = argparse.ArgumentParser(prog="lmpc bench airpath-steps", description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="2 operating points, 3 s (a smoke run)")
    ap.add_argument("--T", type=float, default=None, help="simulated seconds per case (default 6, quick 3)")
    ap.add_argument("--study", action="store_true", help="also run the weight study (docs/airpath.md table)")
    ap.add_argument("--study-only", action="store_true", help="run the weight study only")
    ap.add_argument("--cpu", type=int, default=0, help="pin the process to this core (-1: no pinning)")
    ap.add_argument("--cases-out", default=None, help="write the per-case rows to this JSON file")
    ap.add_argument("--options", default=None,
                    help="JSON object of AirpathMPC keywords: a third controller, reported under 'options'")
    ap.add_argument("--no-long", action="store_true", help="skip the 1-s composition (long_horizon)")
    ap.add_argument("--no-paper", action="store_true", help="skip the paper's composition AirpathMPC() (paper)")
    ap.add_argument("--no-bound", action="store_true", help="skip the settling bound (time-optimal sequences)")
    a = ap.parse_args(argv)
    options = None
    if a.options is not None:
        from ..errors import ConfigurationError

        try:
            options = json.loads(a.options)
        except json.JSONDecodeError as e:
            raise ConfigurationError(f"--options must be a JSON object, got {a.options!r}: {e}") from None
    out = run(quick=a.quick, T=a.T, study=a.study, study_only=a.study_only, cpu=a.cpu, options=options,
              long=not a.no_long, bound=not a.no_bound, paper=not a.no_paper)
    if a.cases_out and "cases" in out:
        from ..io import write_json_atomic

        write_json_atomic(a.cases_out, out["cases"])
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
