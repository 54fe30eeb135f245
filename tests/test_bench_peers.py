"""``lmpc bench peers``: the problem export, its decoding by the peer drivers' shared code, the drivers'
parameter layouts, the first-move metric, and the harness with lmpc alone (peers absent -> skipped)."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from lmpc.bench import peers as bp

PEERS = Path(__file__).resolve().parents[1] / "bench" / "peers"


def _load(name: str):
    if str(PEERS) not in sys.path:
        sys.path.insert(0, str(PEERS))
    spec = importlib.util.spec_from_file_location(f"peers_{name}", PEERS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def empc_problem(tmp_path_factory):
    """A seeded random RNN in the EMPC of scenario C, 6 steps of a synthetic operating sequence."""
    from lmpc.control.empc import EconomicMPC
    from lmpc.sim.scenarios import load_scenario
    rng = np.random.default_rng(0)
    from lmpc.nn import RNN

    W = [rng.normal(0, 0.4, (15, 6)), rng.normal(0, 0.4, (5, 15)), rng.normal(0, 0.4, (2, 5))]
    b = [rng.normal(0, 0.1, 15), rng.normal(0, 0.1, 5), np.zeros(2)]
    model = RNN(W, b, [600.0, 2.0], [700.0, 2.5], [170.0, 0.2, 1400.0, 120.0], [90.0, 0.2, 700.0, 120.0])
    emp = EconomicMPC(model, None, load_scenario("C").empc_config(airpath_lag_s=None))   # the peers' (paper's) OCP
    samples = []
    for k in range(6):
        meas = {"nox_ppm": 300.0 + 20 * k, "soot_pct": 1.0 + 0.1 * k, "N_e": 1200.0 + 50 * k, "w_inj_trg": 60.0 + 5 * k}
        emp.step(meas, {})
        samples.append(bp._copy_params(emp.ocp_params))
    path = tmp_path_factory.mktemp("peers") / "problem_empc.npz"
    spec = bp.export_problem(emp.ocp, samples, path, name="empc")
    return emp, samples, path, spec


def test_function_graph_round_trip(empc_problem):
    """The instruction list rebuilds the RNN step exactly (values and Jacobians)."""
    import casadi as ca

    emp, _, _, spec = empc_problem
    common = _load("common")
    f_ref, _ = emp.model.to_casadi()
    f = common.decode_function(spec["f"], "f")
    rng = np.random.default_rng(1)
    for _ in range(5):
        x, u, d = rng.normal([300, 1], [50, 0.2]), rng.normal([180, 0.2, 60], [20, 0.05, 10]), [1300.0]
        np.testing.assert_allclose(np.asarray(f(x, u, d)), np.asarray(f_ref(x, u, d)), rtol=0, atol=1e-12)
    xs, us, ds = ca.SX.sym("x", 2), ca.SX.sym("u", 3), ca.SX.sym("d", 1)
    J = ca.Function("J", [xs, us, ds], [ca.jacobian(f(xs, us, ds), ca.vertcat(xs, us))])
    Jr = ca.Function("Jr", [xs, us, ds], [ca.jacobian(f_ref(xs, us, ds), ca.vertcat(xs, us))])
    args = ([310.0, 1.1], [175.0, 0.21, 55.0], [1250.0])
    np.testing.assert_allclose(np.asarray(J(*args)), np.asarray(Jr(*args)), atol=1e-12)


def test_encode_rejects_unknown_structure():
    """A matrix-valued input is refused with a clear message."""
    import casadi as ca

    from lmpc.errors import ConfigurationError

    X = ca.SX.sym("X", 2, 2)
    with pytest.raises(ConfigurationError, match="dense column vector"):
        bp.encode_function(ca.Function("g", [X], [ca.trace(X)]))


def test_exported_values_match_the_ocp(empc_problem):
    """The file holds the OCP's resolved values per sample and the model check values match."""
    emp, samples, path, _ = empc_problem
    common = _load("common")
    prob = common.load_problem(str(path))
    d, spec = prob["data"], prob["spec"]
    assert prob["S"] == 6 and spec["N"] == 10 and (spec["nx"], spec["nu"], spec["nd"]) == (2, 3, 1)
    assert {t["name"] for t in spec["terms"]} == {"p_im_tracking", "chi_tracking", "fuel", "nox", "soot"}
    for s, p in enumerate(samples):
        val = emp.ocp.resolve(p)
        np.testing.assert_array_equal(d["u_lower"][s], val["u_lower"])
        np.testing.assert_array_equal(d["fuel.const"][s], val["terms"]["fuel"]["const"])
        np.testing.assert_array_equal(d["soot.upper"][s], val["terms"]["soot"]["upper"])
        np.testing.assert_array_equal(d["x0"][s], p["x0"])
    f = common.decode_function(spec["f"], "f")
    h = common.decode_function(spec["h"], "h")
    assert common.check_functions(prob, f, h) < 1e-12


def test_driver_parameter_layouts(empc_problem):
    """do-mpc: state terms at stage k carry the data of step k+1, input terms that of step k; acados: the data
    of step k at stage k; inactive stages of a bound get no bound."""
    _, _, path, _ = empc_problem
    common = _load("common")
    prob = common.load_problem(str(path))
    spec, d = prob["spec"], prob["data"]
    N = spec["N"]
    dm = _load("dompc_driver")
    off, n_p = {}, spec["nd"] + 1
    for t in spec["terms"]:
        off[t["name"]] = n_p
        n_p += 1 + t["m"] * (3 if t["kind"] in ("bound", "soft") else 1)
    P = dm.stage_params(spec, d, 2, off, n_p)
    o = off["soot"]                                   # soft bound on x at steps 1..N -> stages 0..N-1
    np.testing.assert_array_equal(P[:N, o], 1.0)
    np.testing.assert_allclose(P[:N, o + 3], d["soot.upper"][2][:, 0])
    o = off["fuel"]                                   # l1 on u at steps 0..N-1 -> stages 0..N-1
    np.testing.assert_allclose(P[:N, o + 1], d["fuel.const"][2][:, 0])
    np.testing.assert_array_equal(P[:N, 0], d["D"][2][:, 0])
    ac = _load("acados_driver")
    lay = ac.Layout(spec, d)
    Q = lay.params(2)
    o = lay.poff["soot"]
    assert Q[0, o + 2] == common.BIG                  # step 0 is not a soot step: no bound there
    np.testing.assert_allclose(Q[1:, o + 2], d["soot.upper"][2][:, 0])
    np.testing.assert_allclose(Q[:N, lay.poff["fuel"]], d["fuel.const"][2][:, 0])


def test_move_errors_known_answer():
    moves = np.array([[1.0, 0.1], [2.0, 0.2], [3.0, 0.3]])
    ref = np.array([[1.0, 0.1], [2.5, 0.2], [3.0, 0.5]])
    e = bp.move_errors(moves, ref, np.array([10.0, 1.0]))
    assert e["move_err_vs_ipopt"] == pytest.approx(0.2)
    assert e["move_err_vs_ipopt_p50"] == pytest.approx(0.05)
    bad = bp.move_errors(np.array([[np.nan, 0.0]]), np.array([[0.0, 0.0]]), np.ones(2))
    assert bad["move_err_vs_ipopt"] == np.inf


def test_absent_peer_is_skipped_with_reason(tmp_path, monkeypatch):
    monkeypatch.setenv("LMPC_PEERS_DIR", str(tmp_path / "none"))
    assert bp.peer_python("acados") is None
    r = bp.run_peer("acados", tmp_path / "p.npz", cpu=-1, work=tmp_path)
    assert "environment absent" in r["skipped"] and str(tmp_path / "none" / "acados") in r["skipped"]


def test_harness_lmpc_alone(tmp_path, monkeypatch, capsys):
    """The whole bench on a 1-s WHTC excerpt with lmpc alone (about 7 s CPU): rows, reference agreement, the
    peers skipped with the reason, the JSON written."""
    monkeypatch.setenv("LMPC_PEERS_DIR", str(tmp_path / "none"))
    assert bp.main(["--excerpt", "1200", "1201", "--airpath-steps", "4", "--cpu", "-1",
                    "--out", str(tmp_path / "out")]) == 0
    out = json.loads(capsys.readouterr().out)
    rows = {(r["problem"], r["tool"], r["variant"]): r for r in out["rows"]}
    assert set(rows) == {("empc", "lmpc", "rti"), ("empc", "lmpc", "sqp"), ("empc", "lmpc", "ipopt"),
                         ("airpath", "lmpc", "rti"), ("airpath", "lmpc", "rti-tol-high"), ("airpath", "lmpc", "ipopt")}
    assert rows[("empc", "lmpc", "ipopt")]["move_err_vs_ipopt"] == 0.0
    assert rows[("empc", "lmpc", "rti")]["ratio_to_acados_rti"] is None
    assert all("environment absent" in v for v in out["skipped"].values()) and len(out["skipped"]) == 4
    assert rows[("airpath", "lmpc", "rti")]["samples"] == 4 and out["empc_samples"] == 11
    assert json.loads((tmp_path / "out" / "peers.json").read_text())["rows"] == out["rows"]


def test_expand_grid_holds_the_input_inside_a_stage():
    """A 2-stage grid (1, 3) becomes 4 model steps: terms at the boundary indices 0, 1, 4, data held per
    stage, rate bounds 0 inside a stage and the stage's rate bounds at its start."""
    common = _load("common")
    S, nu = 2, 1
    spec = {"N": 2, "nu": nu, "nd": 1, "stage_steps": [1, 3], "rate_bounds": True,
            "terms": [{"name": "t", "kind": "quadratic", "steps": [1, 2], "m": 1}]}
    data = {"D": np.arange(S * 2, dtype=float).reshape(S, 2, 1), "u_lower": np.zeros((S, 2, nu)),
            "u_upper": np.ones((S, 2, nu)), "du_lower": -np.full((S, 2, nu), 5.0), "du_upper": np.full((S, 2, nu), 5.0)}
    out = common.expand_grid({"spec": spec, "data": data, "S": S})
    assert out["spec"]["N"] == 4 and out["spec"]["stage_steps"] == [1, 1, 1, 1]
    assert out["spec"]["terms"][0]["steps"] == [1, 4]
    np.testing.assert_array_equal(out["data"]["D"][1, :, 0], [2, 3, 3, 3])
    np.testing.assert_array_equal(out["data"]["du_upper"][0, :, 0], [5, 5, 0, 0])
    np.testing.assert_array_equal(out["data"]["du_lower"][0, :, 0], [-5, -5, 0, 0])
    same = common.expand_grid({"spec": dict(spec, stage_steps=[1, 1]), "data": data, "S": S})
    assert same["spec"]["N"] == 2


def test_reachable_support_scalar_path_matches_numpy_reference():
    """The EMPC hot path's scalar ``ReachableSet.support`` equals the np.clip/np.searchsorted bilinear form,
    at random points, on the grid nodes and outside the grid."""
    from lmpc.engine.reachable import load_reachable_set

    rs = load_reachable_set()

    def ref(n_e, w_inj):
        n = float(np.clip(n_e, rs.n_grid[0], rs.n_grid[-1]))
        w = float(np.clip(w_inj, rs.w_grid[0], rs.w_grid[-1]))
        i = int(np.clip(np.searchsorted(rs.n_grid, n) - 1, 0, rs.n_grid.size - 2))
        j = int(np.clip(np.searchsorted(rs.w_grid, w) - 1, 0, rs.w_grid.size - 2))
        a = (n - rs.n_grid[i]) / (rs.n_grid[i + 1] - rs.n_grid[i])
        b = (w - rs.w_grid[j]) / (rs.w_grid[j + 1] - rs.w_grid[j])
        H = rs.h
        return ((1 - a) * (1 - b) * H[i, j] + a * (1 - b) * H[i + 1, j] + (1 - a) * b * H[i, j + 1]
                + a * b * H[i + 1, j + 1]) - rs.margin

    rng = np.random.default_rng(3)
    pts = [(rng.uniform(rs.n_grid[0] - 200, rs.n_grid[-1] + 200), rng.uniform(rs.w_grid[0] - 20, rs.w_grid[-1] + 20))
           for _ in range(300)]
    pts += [(n, w) for n in rs.n_grid for w in rs.w_grid[::3]]
    for n, w in pts:
        np.testing.assert_array_equal(rs.support(n, w), ref(n, w))


class _FakeAcados:
    """A stand-in for a generated acados solver (no acados needed): it keeps the values set per stage as the
    solver's ``nlp_in`` does between solves and "solves" by returning a move computed from all of them, so two
    ways of setting the values give the same moves only if every solve sees the same QP data.  It offers both
    acados_template's setters and the C functions (by address) that the driver's ``CIO`` calls."""

    def __init__(self, nxa: int, nu: int, n_p: int):
        import ctypes

        self.ct, self.nxa, self.nu, self.n_p = ctypes, nxa, nu, n_p
        self.values: dict[tuple[str, int], np.ndarray] = {}
        self.calls: list[str] = []
        self.u = np.zeros(nu)
        self.shared_lib, self.model_name = self, "m"
        self.capsule, self.nlp_config, self.nlp_dims, self.nlp_in, self.nlp_out = 11, 12, 13, 14, 15

    def _read(self, ptr: int, n: int) -> np.ndarray:
        return np.array((self.ct.c_double * n).from_address(ptr)[:], dtype=float)

    def _solve(self) -> int:
        keys = sorted(self.values)
        self.u = np.array([sum(float(np.sum(self.values[k] * (1 + j + i))) for j, k in enumerate(keys))
                           for i in range(self.nu)])
        return 0

    # acados_template's API
    def set(self, k, field, v):
        self.calls.append(field)
        self.values[(field, k)] = np.array(v, dtype=float)

    def constraints_set(self, k, field, v):
        self.calls.append(field)
        self.values[(field, k)] = np.array(v, dtype=float)

    def solve(self):
        return self._solve()

    def get(self, k, field):
        assert (k, field) == (0, "u")
        return self.u.copy()

    # the C functions, by name (CDLL[name])
    def __getitem__(self, name):
        fake = self

        class Fn:
            argtypes = restype = None

            def __call__(self, *a):
                fake.calls.append(a[4].decode() if name == "ocp_nlp_constraints_model_set" else name)
                if name == "m_acados_update_params":
                    cap, k, ptr, n = a
                    assert cap == fake.capsule and n == fake.n_p
                    fake.values[("p", k)] = fake._read(ptr, n)
                elif name == "ocp_nlp_constraints_model_set":
                    assert a[:3] == (fake.nlp_config, fake.nlp_dims, fake.nlp_in)
                    field = a[4].decode()
                    fake.values[(field, a[3])] = fake._read(a[5], fake.nxa if field in ("lbx", "ubx") else fake.nu)
                elif name == "m_acados_solve":
                    return fake._solve()
                elif name == "ocp_nlp_out_get":
                    assert a[3:5] == (0, b"u") and a[2] == fake.nlp_out
                    (fake.ct.c_double * fake.nu).from_address(a[5])[:] = fake.u.tolist()
                else:
                    raise AssertionError(f"unexpected C function {name}")
                return 0

        return Fn()


def test_acados_driver_c_io_sets_the_same_values_as_acados_template(empc_problem):
    """The driver's fast step (the generated solver's C functions bound once, the input bounds set only where
    they changed) gives every solve the same values as acados_template's setters: the same moves, bit for bit,
    on the exported EMPC problem with the bounds of some stages held between samples."""
    _, _, path, _ = empc_problem
    common, ac = _load("common"), _load("acados_driver")
    prob = common.load_problem(str(path))
    d, spec = prob["data"], prob["spec"]
    d["u_lower"][2, 3:] = d["u_lower"][1, 3:]       # stages 3.. of sample 2 keep sample 1's bounds
    d["u_upper"][2, 3:] = d["u_upper"][1, 3:]
    d["u_lower"][4] = d["u_lower"][3]               # sample 4: no stage changes
    d["u_upper"][4] = d["u_upper"][3]
    lay = ac.Layout(spec, d)
    sx = np.asarray(spec["x_nominal"], dtype=float)
    sd = ac.StepData(prob, lay, sx)
    N, nu = spec["N"], spec["nu"]
    assert sd.vary and sd.bound_stages[0] == list(range(N))
    assert sd.bound_stages[2] == [0, 1, 2] and sd.bound_stages[4] == []
    np.testing.assert_array_equal(sd.P[3], lay.params(3))
    np.testing.assert_array_equal(sd.xa0[5], np.concatenate([d["x0"][5] / sx, d["u_prev"][5]]))
    moves = {}
    for io in ("template", "ctypes"):
        fake = _FakeAcados(spec["nx"] + nu, nu, lay.np)
        stepper = ac.IO[io](fake, sd)
        moves[io] = []
        for s in range(prob["S"]):
            fake.calls.clear()
            st, u = stepper.step(s)
            assert st == 0
            moves[io].append(u)
            n_bounds = sum(c in ("lbu", "ubu") for c in fake.calls)
            assert n_bounds == 2 * (N if io == "template" else len(sd.bound_stages[s]))
            assert fake.calls.count("lbx") == fake.calls.count("ubx") == 1
        assert fake.values[("p", N)].tolist() == sd.P[-1, N].tolist()
    np.testing.assert_array_equal(np.array(moves["ctypes"]), np.array(moves["template"]))
    assert np.ptp(np.array(moves["template"])[:, 0]) > 0       # the moves do see the changing values


def test_acados_driver_option_parsing():
    ac = _load("acados_driver")
    assert ac._parse_option("hpipm_mode=SPEED_ABS") == ("hpipm_mode", "SPEED_ABS")
    assert ac._parse_option("qp_solver_cond_N=2") == ("qp_solver_cond_N", 2)
    assert ac._parse_option("qp_solver_tol_stat=1e-6") == ("qp_solver_tol_stat", 1e-6)
    with pytest.raises(SystemExit, match="NAME=VALUE"):
        ac._parse_option("hpipm_mode")
