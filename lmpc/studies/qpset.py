"""QP test sets in the qpsolvers/qpbenchmark ``.npz`` format: one QP per file, reference solutions, a manifest.

* :func:`write_qp_npz` -- one QP as ``P, q, G, h, A, b, lb, ub`` (dense; infinite bounds dropped), loadable with
  ``qpsolvers.Problem.load`` (written by ``lmpc bench qp --export`` too);
* :func:`write_qp_set` -- recorded QPs (:class:`~lmpc.qp.wrappers.QPRecorder` records) with a reference
  solution each (``solutions/<name>.npz``: ``x``, ``x_loop``, ``objective``) and ``manifest.json``;
* :func:`load_qp_set` -- ``(name, qpsolvers.Problem, reference x)`` per problem of a written set.

The closed-loop export of the solver study is :func:`lmpc.studies.solvers.export_qp_set`.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["SCHEMA", "write_qp_npz", "write_qp_set", "load_qp_set"]

#: the manifest's schema tag
SCHEMA = "lmpc.qpset/1"


def write_qp_npz(qp, path: str | Path) -> Path:
    """Write one QP as a qpsolvers/qpbenchmark ``.npz`` (``P, q, G, h, A, b, lb, ub``; dense, infinities dropped).

    The file is written atomically; returns its path.
    """
    from ..io import write_atomic

    Pf, q, G, h, Aeq, b = qp.to_dense_inequalities()
    data = {"P": Pf.toarray(), "q": q, "G": G.toarray(), "h": h, "A": Aeq.toarray(), "b": b}

    def writer(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            np.savez(fh, **data, lb=np.array(None), ub=np.array(None))

    return write_atomic(Path(path), writer)


def write_qp_set(out_dir: str | Path, records: Mapping[str, Sequence[Mapping[str, Any]]], *,
                 name: str = "lmpc-qp-set", origin: Mapping[str, Any] | None = None,
                 reference_solver: str = "clarabel", reference_tol: str = "high",
                 versions: Mapping[str, str] | None = None) -> dict[str, Any]:
    """Write recorded QPs as a test set and return its manifest (also written as ``manifest.json``).

    Parameters
    ----------
    out_dir : path
        The set's folder (created).
    records : mapping
        ``group name -> records`` as :class:`~lmpc.qp.wrappers.QPRecorder` keeps them (``index``, ``qp``,
        ``status``, ``x``, ``iterations``); each becomes ``<group>_<index:05d>.npz``.
    name, origin, versions
        Recorded in the manifest.
    reference_solver, reference_tol
        The backend (cold) and tolerance preset of the reference solutions.
    """
    from ..io import sha256_file, write_atomic, write_json_atomic
    from ..qp.backends import make_solver

    out = Path(out_dir)
    (out / "solutions").mkdir(parents=True, exist_ok=True)
    problems = []
    for group, recs in records.items():
        for rec in recs:
            qp = rec["qp"]
            stem = f"{group}_{rec['index']:05d}"
            path = out / f"{stem}.npz"
            write_qp_npz(qp, path)
            ref = make_solver(reference_solver, tol=reference_tol, warm_start=False)
            ref.setup(qp)
            sol = ref.solve()
            x_ref = sol.x if sol.x is not None else np.full(qp.n, np.nan)
            data = {"x": x_ref, "x_loop": rec["x"] if rec["x"] is not None else np.full(qp.n, np.nan),
                    "objective": np.array(qp.objective(x_ref) if sol.x is not None else np.nan)}

            def writer(tmp: Path, data=data) -> None:
                with open(tmp, "wb") as fh:
                    np.savez(fh, **data)

            write_atomic(out / "solutions" / f"{stem}.npz", writer)
            _, _, G, _, Aeq, _ = qp.to_dense_inequalities()
            problems.append({"name": stem, "file": path.name, "solution": f"solutions/{stem}.npz",
                             "sha256": sha256_file(path), "cycle": group, "qp_index": rec["index"],
                             "n": qp.n, "m_ineq": int(G.shape[0]), "m_eq": int(Aeq.shape[0]),
                             "loop_status": rec["status"], "loop_iterations": rec["iterations"],
                             "reference_status": sol.status.value,
                             "reference_objective": float(data["objective"])})
    manifest = {
        "schema": SCHEMA, "name": name,
        "format": "qpsolvers.Problem .npz: min 1/2 x'Px + q'x s.t. Gx <= h, Ax = b (lb, ub None); dense",
        "origin": dict(origin or {}),
        "reference": {"solver": reference_solver, "tol": reference_tol, "warm_start": False},
        "load": "qpsolvers.Problem.load(path); solution: numpy.load(solutions/<name>.npz)['x']",
        "problems": problems, "versions": dict(versions or {}),
    }
    write_json_atomic(out / "manifest.json", manifest)
    return manifest


def load_qp_set(path: str | Path) -> list[tuple[str, Any, np.ndarray]]:
    """Return ``(name, qpsolvers.Problem, reference x)`` for every problem of a written set (via its manifest)."""
    from qpsolvers import Problem

    root = Path(path)
    man = json.loads((root / "manifest.json").read_text(encoding="utf-8"))
    out = []
    for p in man["problems"]:
        prob = Problem.load(str(root / p["file"]))
        x = np.load(root / p["solution"])["x"]
        out.append((p["name"], prob, x))
    return out
