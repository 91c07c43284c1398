"""Parameter fitting: recovery of planted parameters, the Jacobian against
finite differences, named errors, and the `mvem-fdi fit` command.

Compile time dominates: every test below shares one 120-sample record and one model
set-up (10 RK4 steps per sample, accurate to 1e-4 below 40°), so each of the two losses
compiles once.
"""

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import mvem_jax as mj
from fdi.commands.fit import add_parser
from mvem_jax._fit._api import (
    _residuals,
    fit_parameters,
    make_fit_problem,
    parse_names,
    residual_jacobian,
)

N = 120
INTEGRATOR = mj.Integrator(steps_per_second=100)
NAMES = ["I_ac", "tau_f", "x_film[1]", "k_b"]
NOMINAL = mj.EngineParams()
TRUTH = {"I_ac": 0.48 * 1.05, "tau_f": 0.263 * 0.95, "x_film[1]": 0.00889 * 1.04,
         "k_b": 0.470 * 1.03}
START = {"I_ac": TRUTH["I_ac"] * 1.2, "tau_f": TRUTH["tau_f"] * 0.8,
         "x_film[1]": TRUTH["x_film[1]"] * 1.2, "k_b": TRUTH["k_b"] * 0.8}


def truth_params():
    return mj.replace_params(NOMINAL, I_ac=TRUTH["I_ac"], tau_f=TRUTH["tau_f"],
                             k_b=TRUTH["k_b"], x_film=[0.1, TRUTH["x_film[1]"]])


@pytest.fixture(scope="module")
def record():
    """Open loop: RAS throttle 20–40°, the paper's feed-forward fuel plus a fuel PRBS."""
    thr = mj.random_amplitude_sequence(jax.random.key(0), N, low_deg=20.0, high_deg=40.0,
                                       hold_min_samples=10, hold_max_samples=25)
    fuel = mj.paper_table()(thr) + mj.prbs(jax.random.key(1), N, 3e-5, clock_samples=2)
    traj = mj.simulate(truth_params(), thr, fuel, integrator=INTEGRATOR)
    assert bool(traj.ok)
    return traj


def test_parse_names():
    labels = [s.label for s in parse_names("V_i, x_film ,eta_p[2]")]
    assert labels == ["V_i", "x_film[0]", "x_film[1]", "eta_p[2]"]


@pytest.mark.slow  # a Gauss-Newton fit through the closed loop (~20 s)
def test_full_loss_recovers_planted_parameters(record):
    res = fit_parameters(record, NAMES, start=START, truth=TRUTH, loss="full",
                         integrator=INTEGRATOR)
    assert res.success, res.message
    assert np.max(np.abs(res.rel_error)) < 1e-3, res.table()
    # noise-free: the residual is rounding, and the Hessian is well conditioned here
    assert res.rms < 1e-8
    assert np.isfinite(res.condition_number) and 1.0 < res.condition_number < 1e5
    assert res.hessian.shape == (4, 4) and np.all(res.eigenvalues > 0)
    np.testing.assert_allclose(np.diag(res.correlation), 1.0, atol=1e-12)
    assert float(res.params.x_film[1]) == pytest.approx(TRUTH["x_film[1]"], rel=1e-3)
    assert float(res.params.x_film[0]) == 0.1  # the other element is untouched


# slow: the CLI round trip (the library fit it wraps is tested by default above)
@pytest.mark.slow
def test_fit_command_round_trip(record, tmp_path):
    """`mvem-fdi fit` on a CSV written by `write_dataset`, multiple shooting."""
    data = mj.write_dataset(tmp_path / "record.csv", record)
    out = tmp_path / "fit.json"
    parser = argparse.ArgumentParser(prog="mvem-fdi")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args([
        "fit", "--data", str(data), "--params", ",".join(NAMES), "--out", str(out),
        "--loss", "multiple_shooting", "--window", "20", "--steps-per-second", "100",
        *[f"--start={k}={v!r}" for k, v in START.items()]])
    assert args.func(args) == 0
    got = json.loads(out.read_text())
    assert got["names"] == NAMES and got["loss"] == "multiple_shooting"
    assert got["success"] and got["window"] == 20
    for name in NAMES:
        p = got["parameters"][name]
        assert p["estimate"] == pytest.approx(TRUTH[name], rel=1e-3), name
        assert p["std_error"] is not None and p["std_error"] >= 0.0
    assert got["condition_number"] > 1.0
    assert not list(tmp_path.glob("*.tmp"))  # written atomically


def _fd_jacobian(f, u, h):
    cols = [(f(u.at[i].add(h)) - f(u.at[i].add(-h))) / (2 * h) for i in range(u.size)]
    return np.stack([np.asarray(c) for c in cols], axis=1)


@pytest.mark.slow  # central differences of every parameter through the closed loop
def test_jacobian_matches_finite_differences(record):
    """Full loss: ∇(½‖r‖²) = J^T r by forward mode (through the rollout and the steady
    start by the implicit function theorem) against central differences, float64; at the
    truth the residual vanishes, i.e. the fit's rollout is `simulate`. Multiple shooting:
    the block-assembled J, every column, against central differences. (Same shapes as
    the fits above, so `residual_jacobian` is compiled already.)"""
    problem = make_fit_problem(record, NAMES, start=START, loss="full",
                               params=NOMINAL, integrator=INTEGRATOR)
    theta = jnp.array([-0.12, 0.2, -0.1, 0.17])  # near the truth, not at it
    r, jac = residual_jacobian(problem, theta, jnp.zeros(0))
    grad = np.asarray(jac.T @ r)
    loss = lambda th: 0.5 * float(jnp.sum(_residuals(problem, th) ** 2))
    h = 1e-5
    fd = np.array([(loss(theta.at[i].add(h)) - loss(theta.at[i].add(-h))) / (2 * h)
                   for i in range(theta.size)])
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-12 * np.max(np.abs(fd)))
    at_truth = jnp.log(jnp.array([TRUTH[n] / START[n] for n in NAMES]))
    assert float(jnp.max(jnp.abs(_residuals(problem, at_truth)))) < 1e-9

    problem = make_fit_problem(record, NAMES, start=START, loss="multiple_shooting",
                               window=20, integrator=INTEGRATOR)
    n_s = problem.n_windows * 7
    u = jnp.concatenate([theta, 0.01 * jnp.sin(jnp.arange(n_s, dtype=theta.dtype))])
    r, jac = residual_jacobian(problem, u[:4], u[4:])
    fd = _fd_jacobian(lambda v: _residuals(problem, v), u, 1e-6)
    np.testing.assert_allclose(np.asarray(r), np.asarray(_residuals(problem, u)), atol=1e-13)
    np.testing.assert_allclose(np.asarray(jac), fd, rtol=0, atol=1e-6 * np.max(np.abs(fd)))


@pytest.mark.slow  # a bounded Gauss-Newton fit through the closed loop
def test_bounds_are_respected(record):
    """A bound below the truth: the estimate stays inside it and is flagged."""
    res = fit_parameters(record, NAMES, start=START, truth=TRUTH, loss="full",
                         bounds={"k_b": (0.3, 0.47)}, integrator=INTEGRATOR)
    k_b = res.estimate[NAMES.index("k_b")]
    assert 0.3 < k_b < 0.47 and k_b == pytest.approx(0.47, rel=1e-2)
    assert res.at_bound[NAMES.index("k_b")] and not res.at_bound[0]


# --------------------------------------------------------------------------- bad input


def test_unknown_parameter_lists_allowed_names(record):
    with pytest.raises(ValueError, match=r"unknown parameter 'V_x'.*allowed names:.*V_i"):
        fit_parameters(record, ["V_x"])
    with pytest.raises(ValueError, match="scalar and takes no index"):
        fit_parameters(record, ["V_i[0]"])
    with pytest.raises(ValueError, match="index out of range"):
        fit_parameters(record, ["x_film[2]"])
    with pytest.raises(ValueError, match="named twice"):
        fit_parameters(record, ["x_film", "x_film[1]"])
    with pytest.raises(ValueError, match="at least one parameter"):
        fit_parameters(record, [])


def test_bounds_that_exclude_the_start(record):
    with pytest.raises(ValueError, match=r"exclude the start I_ac"):
        fit_parameters(record, ["I_ac"], bounds={"I_ac": (0.6, 0.9)})
    with pytest.raises(ValueError, match="low < high"):
        fit_parameters(record, ["I_ac"], bounds={"I_ac": (0.9, 0.6)})
    with pytest.raises(ValueError, match="not among the fitted"):
        fit_parameters(record, ["I_ac"], bounds={"k_b": (0.1, 0.9)})


def test_dataset_too_short_for_window(record):
    with pytest.raises(ValueError, match=r"too short for window=200: 120 samples"):
        fit_parameters(record, ["I_ac"], loss="multiple_shooting", window=200)
    with pytest.raises(ValueError, match="window must be an int >= 2"):
        fit_parameters(record, ["I_ac"], window=1)


def test_missing_columns(record, tmp_path):
    cols = {"time_s": np.arange(5) * 0.1, "throttle_deg": np.full(5, 20.0),
            "fuel_kg_s": np.full(5, 6e-4), "speed_rpm": np.full(5, 2200.0)}
    with pytest.raises(ValueError, match=r"missing column\(s\) \['pressure_bar', "
                                         r"'temperature_k', 'afr'\]"):
        fit_parameters(cols, ["I_ac"], loss="full")
    path = tmp_path / "short.csv"
    path.write_text("time_s,throttle_deg,fuel_kg_s\n0,20,0.0006\n0.1,20,0.0006\n")
    with pytest.raises(ValueError, match=r"missing column\(s\) \['speed_rpm'"):
        fit_parameters(path, ["I_ac"])
    with pytest.raises(ValueError, match="does not exist"):
        fit_parameters(tmp_path / "nope.csv", ["I_ac"])


def test_other_bad_input(record):
    with pytest.raises(ValueError, match="non-zero"):
        fit_parameters(record, ["m_at0"])  # default 0: log(p/p_start) undefined
    with pytest.raises(ValueError, match="loss must be one of"):
        fit_parameters(record, ["I_ac"], loss="single")
    with pytest.raises(ValueError, match="optimizer must be one of"):
        fit_parameters(record, ["I_ac"], optimizer="adam")
    with pytest.raises(ValueError, match="not among the fitted"):
        fit_parameters(record, ["I_ac"], start={"k_b": 0.5})
    with pytest.raises(ValueError, match="weights"):
        fit_parameters(record, ["I_ac"], weights=[1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="max_steps"):
        fit_parameters(record, ["I_ac"], max_steps=0)
    cols = mj._io.trajectory_columns(record)
    cols["fault"] = cols["fault"].copy()
    cols["fault"][5] = "air_leak"
    with pytest.raises(ValueError, match="fault label"):
        fit_parameters(cols, ["I_ac"])
    cols = mj._io.trajectory_columns(record)
    cols["time_s"] = cols["time_s"] ** 1.1
    with pytest.raises(ValueError, match="equally spaced"):
        fit_parameters(cols, ["I_ac"])


def test_fit_command_bad_output_directory(record, tmp_path):
    data = mj.write_dataset(tmp_path / "record.csv", record)
    parser = argparse.ArgumentParser(prog="mvem-fdi")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["fit", "--data", str(data), "--params", "I_ac",
                              "--out", str(tmp_path / "missing" / "fit.json")])
    with pytest.raises(ValueError, match="does not exist"):
        args.func(args)
    args = parser.parse_args(["fit", "--data", str(data), "--params", "I_ac",
                              "--out", str(tmp_path / "fit.json"), "--start", "I_ac"])
    with pytest.raises(ValueError, match="NAME=VALUE"):
        args.func(args)


# --------------------------------------------------------------------------- slow


@pytest.mark.slow
def test_optax_and_accurate_paths(record):
    """An Optax optimiser, and the adaptive Tsit5 path (reverse-mode Jacobians)."""
    start = {"tau_f": TRUTH["tau_f"] * 1.1}
    base = truth_params()
    res = fit_parameters(record, ["tau_f"], start=start, truth=TRUTH, loss="full",
                         params=base, integrator=INTEGRATOR, optimizer=optax.adam(0.02),
                         max_steps=400, rtol=1e-10, atol=1e-12)
    assert abs(res.rel_error[0]) < 1e-2, res.table()
    res = fit_parameters(record, ["tau_f"], start=start, truth=TRUTH, loss="full",
                         params=base, integrator=mj.Integrator(method="accurate"))
    assert abs(res.rel_error[0]) < 1e-3, res.table()  # data: RK4 at 10 steps/sample


@pytest.mark.slow
def test_experiment_quick(tmp_path):
    """`experiments/fit_params.py` in quick mode: its numbers, its files."""
    from experiments.fit_params import main

    out = main(quick=True, out_dir=tmp_path)
    assert out["summary"]["noise_free_within_2pct"] == {"multiple_shooting": True}
    clean = out["summary"]["multiple_shooting@0.0"]
    assert clean["success"] and clean["max_abs_rel_error"] < 1e-6
    noisy = out["summary"]["multiple_shooting@0.005"]
    assert noisy["success"] and noisy["max_abs_rel_error"] < 0.05  # ≈ 2–3 σ at worst
    assert (tmp_path / "fit_params.json").exists() and (tmp_path / "fit_params.png").exists()


@pytest.mark.slow
def test_diffeqsolve_stepper_gives_the_same_jacobian(record):
    """The default direct solver steps and one `diffeqsolve` per sample (DirectAdjoint,
    forward mode through Diffrax) are the same computation."""
    theta = jnp.array([-0.12, 0.2, -0.1, 0.17])
    for loss in ("full", "multiple_shooting"):
        got = []
        for stepper in ("steps", "diffeqsolve"):
            problem = make_fit_problem(record, NAMES, start=START, loss=loss,
                                       integrator=INTEGRATOR, stepper=stepper)
            s = jnp.zeros(problem.n_windows * 7 if loss == "multiple_shooting" else 0)
            got.append(residual_jacobian(problem, theta, s))
        (r0, j0), (r1, j1) = got
        np.testing.assert_allclose(r1, r0, rtol=0, atol=1e-12)
        np.testing.assert_allclose(j1, j0, rtol=0, atol=1e-11 * float(jnp.max(jnp.abs(j0))))
