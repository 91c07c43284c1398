"""experiments.peers at small sizes: the structural model against the MVEM's own Jacobians,
the isolability rules and signature angles on hand cases, the SysIdentPy wrapper on known
NARX systems (its joint free run, its tuning kept off the test data), and the
python-control loops against the MVEM, the library's PID and a numpy frequency response.
No test here asserts who is more accurate."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

import mvem_jax as mj
from experiments.peers import _fdt as pf
from experiments.peers import _structure


@pytest.fixture(scope="module")
def structure():
    return _structure.jacobian_structure()


def test_hand_equations_match_the_jacobian_structure(structure):
    """With the algebraic equations substituted, every flow, derivative and sensor of the
    Toolbox's model depends on what `jacfwd` of the JAX model finds; an equation with a
    variable dropped is caught."""
    assert _structure.hand_mismatches(pf.EQUATIONS, structure) == []
    # the leak without its fault: the leak, the pressure derivative and everything that
    # reads them no longer match
    broken = tuple((t, ("leak", "m_at")) if v[0] == "leak" else (t, v)
                   for t, v in pf.EQUATIONS)
    bad = {m["relation"] for m in _structure.hand_mismatches(broken, structure)}
    assert {"leak", "dp_i"} <= bad
    # the film state into the speed equation's fuel: m_f's dependence is read right
    d = structure.deps(structure.dx[structure.states.index("n")])
    assert {"m_ff", "u_f", "f_inj", "alpha"} <= d and "f_leak" not in d


def test_structural_isolability_and_rules(structure):
    pytest.importorskip("faultdiagnosistoolbox")
    import faultdiagnosistoolbox as fdt

    im, model = pf.structural_isolability(pf.model_definition(structure.states))
    assert im.shape == (6, 6) and set(np.unique(im)) <= {0, 1}
    # four sensors, one per output, on a model whose unknowns the inputs determine
    assert model.Redundancy() == 4
    im_red, red = pf.structural_isolability(_structure.model_definition(structure))
    assert red.Redundancy() == 4
    # substituting the flows can only merge fault sets: never finer than the full model
    assert np.all(im <= im_red)
    # with the AFR sensor alone (redundancy 1) one residual sees the AFR sensor, the
    # leak and the injector: none of the three is isolable from another
    d = pf.model_definition(structure.states)
    drop = {"y_n", "y_p", "y_T"}
    d["rels"] = [r for r in d["rels"] if not (set(r) & drop)]
    d["z"] = [z for z in d["z"] if z not in drop]
    d["f"] = [f for f in d["f"] if f not in ("f_n", "f_p", "f_T")]
    m2 = fdt.DiagnosisModel(d)
    assert m2.Redundancy() == 1
    assert np.all(np.asarray(m2.IsolabilityAnalysis()) == 1)


def test_signature_angles_on_hand_cases():
    th = np.radians(30.0)
    S = np.zeros((3, 6))
    S[:, 0] = [1.0, 0.0, 0.0]
    S[:, 1] = [np.cos(th), np.sin(th), 0.0]  # 30 deg from column 0
    S[:, 2] = [-2.0, 0.0, 0.0]  # anti-parallel to 0: a negative fault looks the same
    S[:, 3] = [0.0, 0.0, 5.0]  # orthogonal to all
    S[:, 4] = [0.0, 1.0, 1.0]  # 45 deg from 3, 90 from 0
    a = pf.angles_deg(S)  # column 5 zero
    np.testing.assert_allclose(a[0, 1], 30.0, atol=1e-9)
    np.testing.assert_allclose(a[1, 2], 30.0, atol=1e-9)
    np.testing.assert_allclose([a[0, 2], a[0, 3], a[3, 4], a[0, 4]], [0.0, 90.0, 45.0, 90.0],
                               atol=1e-6)
    assert np.allclose(a, a.T) and np.all(np.diag(a) == 0) and np.all(a[5] == 0)
    S[:, 5] = [0.0, 1.0, -1.0]
    S[:, 2] = [1.0, 0.2, 0.0]  # now 11.3 deg from 0
    m, pair = pf.min_angle(pf.angles_deg(S))
    np.testing.assert_allclose(m, np.degrees(np.arctan(0.2)), atol=1e-9)
    assert pair == [pf.FAULTS[0], pf.FAULTS[2]]
    with pytest.raises(ValueError, match="S must"):
        pf.angles_deg(np.ones((4, 5)))


def test_signature_and_confusion_rules():
    S = np.zeros((4, 6))
    S[:4, :4] = np.eye(4)
    S[:, 4] = [0.0, 2.0, 0.0, 0.0]  # parallel to the pressure sensor column
    im, cos = pf.signature_isolability(S)  # column 5 zero: injector undetectable
    assert im[4, 1] == im[1, 4] == 1 and np.all(im[5] == 1)
    assert im[0, 1] == 0 and np.isclose(cos[1, 4], 1.0)
    C = np.diag([10, 10, 10, 10, 10, 10]).astype(float)
    C[4, 5] = 3.0  # 3 of 13 leak samples decided as injector: 23 % >= 10 %
    C[0, 1] = 1.0  # 1 of 11: 9 % < 10 %
    im, share = pf.confusion_isolability(C)
    assert im[4, 5] == 1 and im[0, 1] == 0 and im[5, 4] == 0
    np.testing.assert_allclose(share[4, 5], 3 / 13)
    d = pf.disagreements(np.eye(6, dtype=int), im, "structural", "confusion")
    assert [(x["fault"], x["from"]) for x in d] == [("air_leak", "injector")]
    with pytest.raises(ValueError, match="share"):
        pf.confusion_isolability(C, share=1.5)


def _coupled_narx(n=300, seed=0):
    """Four outputs; output j reads its own past and output (j+1) mod 4's (a coupling a
    model of its own past alone cannot represent)."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(0, 1, (n, 2))
    y = np.zeros((n, 4))
    for k in range(2, n):
        for j in range(4):
            y[k, j] = (0.4 - 0.05 * j) * y[k - 1, j] - 0.15 * y[k - 2, j] \
                + 0.3 * u[k - 1, 0] + 0.2 * u[k - 1, 1] ** 2 + 0.25 * y[k - 1, (j + 1) % 4] \
                + 0.1 * u[k - 1, 0] * y[k - 1, j]
    return u, y


def _polynomial_free_run(models, y0, u):
    """A reference joint free run from SysIdentPy's regressor codes (1000 + lag: the
    model's own output, 1000·(i + 2) + lag: exogenous input i; 0: the constant), inputs
    (u, the three other outputs in order)."""
    n, ny = u.shape[0], len(models)
    y = np.zeros((n, ny))
    y[: y0.shape[0]] = y0
    for k in range(y0.shape[0], n):
        for j, m in enumerate(models):
            x = np.concatenate([u[k - 2:k], np.delete(y[k - 2:k], j, axis=1)], axis=1)
            total = 0.0
            for codes, th in zip(m.final_model, np.ravel(m.theta)):
                term = 1.0
                for c in codes:
                    if c == 0:
                        continue
                    src, lag = divmod(int(c), 1000)
                    term *= y[k - lag, j] if src == 1 else x[2 - lag, src - 2]
                total += th * term
            y[k, j] = total
    return y


def test_sysidentpy_joint_free_run():
    """The joint free run (each model fed the others' predictions) equals a free run
    written from SysIdentPy's regressor codes, and with no exogenous outputs it is
    SysIdentPy's own free run."""
    pytest.importorskip("sysidentpy")
    from experiments.peers import _sysid as psi

    u, y = _coupled_narx()
    y = y + 1e-3 * np.random.default_rng(3).standard_normal(y.shape)
    c = psi.Candidate("polynomial", 2, 2, 2, "outputs", "least_squares", 12)
    models = psi.fit(c, u, y)
    pred = psi.free_run(models, c, u, y[:2])
    np.testing.assert_allclose(pred, _polynomial_free_run(models, y[:2], u), rtol=1e-9,
                               atol=1e-12)
    own = psi.Candidate("polynomial", 2, 2, 1, "none", "least_squares", 8)
    ms = psi.fit(own, u, y)
    ref = np.concatenate([m.predict(X=u, y=y[:2, j:j + 1]) for j, m in enumerate(ms)], 1)
    np.testing.assert_allclose(psi.free_run(ms, own, u, y[:2]), ref, rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="basis"):
        psi.Candidate(basis="spline")
    with pytest.raises(ValueError, match="degree"):
        psi.Candidate(degree=5)


def test_sysidentpy_tuning_never_reads_the_test_data(monkeypatch):
    """SysIdentPy's candidate is picked on the validation data: the same choice and
    validation scores whatever the test data are, the seeds recorded."""
    pytest.importorskip("sysidentpy")
    from experiments.peers import _sysid as psi

    monkeypatch.setattr(psi, "grid", lambda quick=False: (
        psi.Candidate("polynomial", 1, 2, 1, n_info_values=6),
        psi.Candidate("polynomial", 2, 2, 1, n_info_values=10)))
    monkeypatch.setattr(psi, "DEFAULT", dataclasses.replace(psi.DEFAULT, n_info_values=6))
    monkeypatch.setattr(psi, "OWN_PAST", dataclasses.replace(psi.OWN_PAST, n_info_values=6))
    u, y = _coupled_narx(360, seed=1)
    y = y + 1e-3 * np.random.default_rng(4).standard_normal(y.shape)
    parts = {"train": (u[:160], y[:160]), "val": (u[160:260], y[160:260]),
             "test": (u[260:], y[260:])}
    lo, hi = y[:160].min(0), y[:160].max(0)
    seeds = {"train": 1, "val": 2, "test": 3}
    r1 = psi.rows(parts, lo, hi, 2, seeds=seeds)
    noisy = y[260:] + 0.1 * np.random.default_rng(2).standard_normal(y[260:].shape)
    r2 = psi.rows(parts | {"test": (u[260:], noisy)}, lo, hi, 2, seeds=seeds)
    assert r1["tuning"]["candidates"] == r2["tuning"]["candidates"]
    assert r1["tuning"]["chosen"] == r2["tuning"]["chosen"]
    assert r1["tuned"]["mae"] != r2["tuned"]["mae"]
    scores = [c["score"] for c in r1["tuning"]["candidates"]]
    assert r1["tuning"]["chosen"] == int(np.argmin(scores))
    assert r1["tuning"]["seed"] == 2 and r1["tuning"]["test_seed"] == 3
    for k in ("tuned", "default", "own_past_only"):
        assert set(r1[k]["mae"]) == set(psi.OUTPUTS)


def test_control_pid_matches_the_library_pid():
    """The impulse response of C(z) equals `mj.pid_update` fed a unit error pulse."""
    control = pytest.importorskip("control")
    from experiments.peers import _control as pc

    g, dt, n = mj.PIDGains(kp=2e-5, ti=3.0, td=0.2), 0.1, 8
    pulse = np.zeros(n)
    pulse[0] = 1.0
    resp = control.forced_response(pc.pid_tf(g, dt), T=np.arange(n) * dt, U=pulse)
    # a running PID (past its first sample, whose derivative the library sets to 0)
    ref, st = [], mj.pid_init(jnp.float64)._replace(started=jnp.array(True))
    for k in range(n):
        e = 1.0 if k == 0 else 0.0
        fuel, st, _ = mj.pid_update(g, st, g.setpoint + e, 1.0, dt)
        ref.append(float(fuel) - 1.0)
    np.testing.assert_allclose(np.ravel(resp.outputs), ref, rtol=1e-9, atol=1e-15)


def _loop_gain(lin, g, dt, w):
    """L(e^{jωdt}) = −C·P_fuel→AFR by numpy: ZOH by expm, P = C_afr (zI − Φ)⁻¹ Γ_fuel."""
    from experiments.peers import _control as pc

    Phi, Gam = pc.zoh(np.asarray(lin.A), np.asarray(lin.B), dt)
    z = np.exp(1j * w * dt)
    p = np.asarray(lin.C)[3] @ np.linalg.solve(z * np.eye(7) - Phi, Gam[:, 1])
    c = float(g.kp) + float(g.ki) * dt * z / (z - 1) + float(g.kd) / dt * (z - 1) / z
    return -c * p


def _check_loop(g, n, P, table):
    from experiments.peers import _control as pc

    r = pc.compare(g, n=n, step_at=5, params=P, table=table)
    assert max(r["rel_diff"]["control_vs_our_linear"].values()) < 1e-6
    assert r["max_rel_diff"] <= 0.02, r["rel_diff"]
    assert r["closed_loop_poles_abs_max"] < 1.0
    lin = mj.linearize(P, r["operating_point"]["throttle_deg"],
                       r["operating_point"]["fuel_kg_s"])
    L = _loop_gain(lin, g, r["dt_s"], r["crossover_rad_s"])
    np.testing.assert_allclose(abs(L), 1.0, rtol=1e-6)
    np.testing.assert_allclose(r["phase_margin_deg"], 180 + np.degrees(np.angle(L)),
                               atol=1e-4)
    Lpc = _loop_gain(lin, g, r["dt_s"], r["margins"]["phase_crossover_rad_s"])
    np.testing.assert_allclose(r["gain_margin_db"], -20 * np.log10(abs(Lpc)), atol=1e-6)
    return r


def test_control_loop_with_a_tight_pi():
    """A PI as tight as `mj.tune_pid`'s: python-control's step equals our linear loop and
    is within 2 % of the MVEM's; the margins satisfy |L(ω_c)| = 1, PM = 180° + ∠L(ω_c)
    and GM = 1/|L(ω_pc)| by an independent numpy frequency response."""
    pytest.importorskip("control")
    P = mj.EngineParams()
    r = _check_loop(mj.PIDGains(kp=2.7e-5, ti=0.1, td=0.0), 60, P,
                    mj.calibrate_feedforward(P))
    # the PI acts in the step: the integral removes the AFR deviation
    assert abs(r["afr_final_deviation"]) < 0.02 * r["afr_peak_deviation"]
    assert r["crossover_rad_s"] > 0.5


@pytest.mark.slow
def test_control_loops_for_the_paper_and_the_tuned_pid():
    """As above for the paper's eq. 11 PID and `mj.tune_pid`'s SIMC PI."""
    pytest.importorskip("control")
    P = mj.EngineParams()
    table = mj.calibrate_feedforward(P)
    tuned, _ = mj.tune_pid(P, table)
    paper = _check_loop(mj.paper_gains(), 60, P, table)
    r = _check_loop(tuned, 60, P, table)
    assert abs(r["afr_final_deviation"]) < 0.02 * r["afr_peak_deviation"]
    assert r["crossover_rad_s"] > 100 * paper["crossover_rad_s"]


@pytest.mark.slow
def test_peers_quick_run_writes_the_report(tmp_path):
    """The whole `--quick` run: peers.json holds the three parts with the keys the study
    promises; SysIdentPy was tuned on our validation seed, not the test seed."""
    import json

    for mod in ("sysidentpy", "faultdiagnosistoolbox", "control"):
        pytest.importorskip(mod)
    from experiments import peers

    peers.main(quick=True, out_dir=tmp_path, verbose=False)
    r = json.loads((tmp_path / "peers.json").read_text())
    s = r["sysidentpy"]
    assert s["status"] == "ok", s
    for k in ("tuned", "default", "own_past_only"):
        assert set(s[k]["mae"]) == {"speed", "pressure", "temperature", "afr"}
    assert s["tuning"]["seed"] == s["ours_selection"]["seeds"][0]
    assert s["tuning"]["seed"] != s["tuning"]["test_seed"] == s["ours_selection"]["test_seed"]
    assert s["tuning"]["n_candidates"] >= 4 and len(s["tuning"]["candidates"]) >= 4
    assert {"basis", "degree", "ylag", "xlag"} <= set(s["tuning"]["tuned"])
    assert {c["candidate"]["basis"] for c in s["tuning"]["candidates"]} == {"polynomial",
                                                                         "fourier"}
    f = r["fdt"]
    assert f["status"] == "ok", f
    a = np.asarray(f["angles_deg"])
    assert a.shape == (6, 6) and np.allclose(a, a.T)
    assert f["min_angle_deg"] == pytest.approx(a[np.triu_indices(6, 1)].min())
    assert f["structure_check"]["hand_matches_jacobian"] is True
    im = np.asarray(f["isolability"])
    assert im.shape == (6, 6) and set(np.unique(im)) <= {0, 1}
    for k in ("paper", "tuned"):
        c = r["control"][k]
        for key in ("phase_margin_deg", "gain_margin_db", "crossover_rad_s", "max_rel_diff"):
            assert key in c
        assert c["max_rel_diff"] <= 0.02
    assert r["control"]["tuned"]["crossover_rad_s"] > 100 * r["control"]["paper"][
        "crossover_rad_s"]
    for f in r["figures"].values():
        assert (tmp_path / f).is_file()
