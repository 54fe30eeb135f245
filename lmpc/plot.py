"""The paper-style figures as public functions (matplotlib imported on first use, Agg without a display).

Every function takes run tables -- the ``pandas.DataFrame`` of a closed-loop run with the signal names of
the vocabulary (:mod:`lmpc.signals`, ``docs/signals.md``): ``time_s``, ``nox_ppm``, ``soot_pct``,
``p_im_kpa``/``p_im_trg_kpa``/``p_im_ref_kpa`` (actual, map target, set-point = the EMPC's adjusted value),
``chi_egr``/``chi_trg``/``chi_ref``, ``w_inj_mg``/``w_inj_trg_mg``/``w_inj_ref_mg``,
``u_egr_cmd``/``u_egr_act``, ``u_vgt_cmd``/``u_vgt_act`` -- e.g. ``CaseRun.table``
(:func:`lmpc.studies.reproduce.run_table`), or a :class:`lmpc.result.SimulationResult` of the loop itself;
older spellings (``p_im_adj_kpa``, ...) are read as their vocabulary names.  The axis labels carry the
vocabulary's units.  Each returns the figure; ``path=`` also saves it (atomically, format by suffix) and
closes it.

* :func:`emissions`: NOx and soot per scenario, each against the baseline, with the soot limit (paper Fig. 4-6);
* :func:`setpoints`: the adjusted set-points and fuel of one EMPC run against the map targets and the actual
  values;
* :func:`actuators`: the EGR and VGT positions (and commands) of one run against the baseline's;
* :func:`airpath_tracking`: p_im / chi_egr tracking and the actuator commands of a loop result;
* :func:`closed_loop`: states and inputs of a :class:`lmpc.mpc.ClosedLoop` run of any model (one line per
  controller), for user OCPs such as the CSTR example.

``window=(t0, t1)`` cuts the tables to a time window (the zoomed figures of ``lmpc reproduce``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from .studies.plots import plot_airpath_tracking, pyplot, save_figure

__all__ = ["SCENARIO_COLORS", "actuators", "airpath_tracking", "closed_loop", "emissions", "pyplot", "save_figure",
           "setpoints"]

#: colours of the paper's scenarios (the baseline in grey)
SCENARIO_COLORS = {"baseline": "0.45", "A": "tab:blue", "B": "tab:orange", "C": "tab:green", "D": "tab:red"}


def _table(df: Any) -> Any:
    """Return a run table with the vocabulary's column names (a SimulationResult becomes its table)."""
    from .signals import canonical

    if hasattr(df, "signals") and hasattr(df, "to_pandas"):
        df = df.to_pandas().reset_index().rename(columns={"t": "time_s"})
    ren = {c: canonical(c) for c in df.columns if canonical(c) != c and canonical(c) not in df.columns}
    return df.rename(columns=ren) if ren else df


def _label(name: str, text: str) -> str:
    from .signals import lookup

    s = lookup(name)
    return f"{text} [{s.unit}]" if s is not None else text


def _cut(df: Any, window: Sequence[float] | None) -> Any:
    df = _table(df)
    if window is None:
        return df
    m = (df["time_s"] >= window[0]) & (df["time_s"] <= window[1])
    return df[m]


def _finish(fig: Any, path: str | Path | None) -> Any:
    fig.tight_layout()
    if path is not None:
        save_figure(fig, path, dpi=100)
    return fig


def emissions(runs: Mapping[str, Any], baseline: Any = None, *, soot_limit: float | None = None,
              window: Sequence[float] | None = None, title: str | None = None, path: str | Path | None = None):
    """Plot NOx and soot per scenario, each against the baseline.

    One row per scenario (``runs`` maps the scenario name to its table), the ``baseline`` table in grey, the
    soot limit ``soot_limit`` [%] as a dashed line.
    """
    plt = pyplot()
    names = list(runs)
    if not names:
        raise ValueError("emissions(): runs is empty; pass {scenario: table}")
    fig, ax = plt.subplots(len(names), 2, figsize=(12, 2.3 * len(names) + 0.6), sharex=True, squeeze=False)
    b = None if baseline is None else _cut(baseline, window)
    for i, s in enumerate(names):
        df = _cut(runs[s], window)
        for j, (col, lab) in enumerate((("nox_ppm", _label("nox_ppm", "NOx")),
                                        ("soot_pct", _label("soot_pct", "Soot")))):
            if b is not None:
                ax[i, j].plot(b["time_s"], b[col], color=SCENARIO_COLORS["baseline"], lw=0.7, label="w/o EMPC")
            ax[i, j].plot(df["time_s"], df[col], color=SCENARIO_COLORS.get(s, f"C{i}"), lw=0.7, label=f"EMPC-{s}")
            ax[i, j].set_ylabel(lab)
            if j == 1 and soot_limit is not None:
                ax[i, j].axhline(soot_limit, color="k", ls="--", lw=0.7, label="Soot$^{lim}$")
            ax[i, j].legend(fontsize=7, loc="upper right")
    ax[-1, 0].set_xlabel("time [s]")
    ax[-1, 1].set_xlabel("time [s]")
    fig.suptitle(title or "NOx and soot per scenario (grey: w/o EMPC)")
    return _finish(fig, path)


def setpoints(table: Any, *, window: Sequence[float] | None = None, title: str | None = None,
              path: str | Path | None = None):
    """p_im, chi_egr and fuel of one run: actual, map target and the set-point (the EMPC's adjusted value)."""
    plt = pyplot()
    df = _cut(table, window)
    cols = df.columns
    fig, ax = plt.subplots(3, 1, figsize=(11, 7), sharex=True)
    for i, (act, trg, adj, lab) in enumerate((
            ("p_im_kpa", "p_im_trg_kpa", "p_im_ref_kpa", _label("p_im_kpa", "p_im")),
            ("chi_egr", "chi_trg", "chi_ref", _label("chi_egr", "chi_egr")),
            ("w_inj_mg", "w_inj_trg_mg", "w_inj_ref_mg", _label("w_inj_mg", "w_inj")))):
        if act in cols:
            ax[i].plot(df["time_s"], df[act], "k", lw=0.8, label="actual" if i < 2 else "injected")
        if trg in cols:
            ax[i].plot(df["time_s"], df[trg], "b--", lw=0.8, label="target (map)" if i < 2 else "target (demand)")
        if adj in cols:
            ax[i].plot(df["time_s"], df[adj], "r", lw=0.8, label="adjusted (EMPC)")
        ax[i].set_ylabel(lab)
        if ax[i].get_lines():
            ax[i].legend(fontsize=7, loc="upper right")
    ax[0].set_title(title or "set-points and fuel")
    ax[-1].set_xlabel("time [s]")
    return _finish(fig, path)


def actuators(table: Any, baseline: Any = None, *, label: str = "EMPC", color: str = "tab:blue",
              window: Sequence[float] | None = None, title: str | None = None, path: str | Path | None = None):
    """EGR valve and VGT positions (solid) and commands (dotted) of one run, the baseline's positions in grey."""
    plt = pyplot()
    df = _cut(table, window)
    cols = df.columns
    b = None if baseline is None else _cut(baseline, window)
    fig, ax = plt.subplots(2, 1, figsize=(11, 5), sharex=True)
    for k, (cmd, pos, lab) in enumerate((("u_egr_cmd", "u_egr_act", _label("u_egr_act", "EGR valve (open)")),
                                         ("u_vgt_cmd", "u_vgt_act", _label("u_vgt_act", "VGT (open)")))):
        if b is not None and pos in b.columns:
            ax[k].plot(b["time_s"], b[pos], color=SCENARIO_COLORS["baseline"], lw=0.7, label="w/o EMPC")
        if pos in cols:
            ax[k].plot(df["time_s"], df[pos], color=color, lw=0.8, label=f"{label} position")
        if cmd in cols:
            ax[k].plot(df["time_s"], df[cmd], "k:", lw=0.6, label=f"{label} command")
        ax[k].set_ylabel(lab)
        if ax[k].get_lines():
            ax[k].legend(fontsize=7, loc="upper right")
    ax[0].set_title(title or "actuators (airpath MPC)")
    ax[-1].set_xlabel("time [s]")
    return _finish(fig, path)


def airpath_tracking(result: Any, path: str | Path | None = None, *, title: str | None = None):
    """p_im and chi_egr tracking, EGR/VGT commands and fuel of a loop result (:func:`lmpc.run_closed_loop`)."""
    return plot_airpath_tracking(result, path, title=title)


def closed_loop(runs: Mapping[str, Any], *, states: Sequence[int] | None = None, reference: Any = None,
                names: Sequence[str] | None = None, title: str | None = None, path: str | Path | None = None):
    """Plot states and inputs of :class:`lmpc.mpc.ClosedLoop` runs, one panel per signal.

    ``runs`` maps a label to a run; ``reference`` (``(n,)`` or ``(n+1,)``) is drawn dashed on the first
    state panel; ``names`` label the panels (states first, then inputs).
    """
    plt = pyplot()
    first = next(iter(runs.values()))
    nx, nu = first.x.shape[1], first.u.shape[1]
    states = list(range(nx)) if states is None else list(states)
    n_pan = len(states) + nu
    fig, ax = plt.subplots(n_pan, 1, figsize=(9, 2.2 * n_pan + 0.4), sharex=True, squeeze=False)
    ax = ax[:, 0]
    for i, (lab, r) in enumerate(runs.items()):
        for j, s in enumerate(states):
            ax[j].plot(r.t, r.x[:, s], color=f"C{i}", lw=1.0, label=lab)
        for j in range(nu):
            ax[len(states) + j].step(r.t[:-1], r.u[:, j], where="post", color=f"C{i}", lw=1.0, label=lab)
    if reference is not None:
        import numpy as np

        ref = np.asarray(reference, dtype=float).reshape(-1)
        ax[0].step(first.t[1:1 + ref.size] if ref.size < first.t.size else first.t, ref, "k--", where="post",
                   lw=0.8, label="reference")
    labels = list(names) if names is not None else [f"x[{s}]" for s in states] + [f"u[{j}]" for j in range(nu)]
    for a, lab in zip(ax, labels, strict=False):
        a.set_ylabel(lab)
        a.grid(True, alpha=0.3)
    ax[0].legend(fontsize=7, loc="best")
    ax[-1].set_xlabel("time")
    if title:
        ax[0].set_title(title)
    return _finish(fig, path)
