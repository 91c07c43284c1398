"""Online adaptation (`fdi.diagnose_adaptive`), ramp faults and `mvem-fdi robustness`.

References are independent of the code under test: RLS with forgetting against a weighted,
regularised least-squares solve in NumPy; the ramp against its analytic formula; the
adaptive detector with its correction pinned at zero against `fdi.diagnose`.
"""

import json
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from synthetic_system import dataset

import fdi
import mvem_jax as mj

# ------------------------------------------------------------------ ramp faults


def test_ramp_active_matches_analytic_ramp_under_jit_and_vmap():
    on, ramp, mag = 10.0, 60.0, 0.1
    f = mj.make_faults({"air_leak": (mag, on, 200.0, ramp), "injector": (-0.15, 5.0, 50.0)})
    t = np.array([0.0, 9.99, 10.0, 25.0, 40.0, 69.9, 70.0, 150.0, 199.9, 200.0])
    expect_leak = np.where((t >= on) & (t < 200.0), mag * np.clip((t - on) / ramp, 0, 1), 0)
    expect_inj = np.where((t >= 5.0) & (t < 50.0), -0.15, 0.0)  # a step (ramp 0)
    got = np.asarray(jax.jit(jax.vmap(f.active))(jnp.asarray(t)))
    np.testing.assert_allclose(got[:, 4], expect_leak, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(got[:, 5], expect_inj)
    np.testing.assert_array_equal(got[:, :4], 0.0)
    # a batch of fault sets (vmap over the FaultSet, as the sweeps do)
    fs = fdi._scenarios.stack_faults([f, mj.make_faults({"air_leak": (mag, on, np.inf, 30.0)})])
    got2 = np.asarray(jax.vmap(lambda s: s.active(40.0))(fs))
    np.testing.assert_allclose(got2[:, 4], [mag * 0.5, mag * 1.0], rtol=1e-12)


def test_step_is_bit_for_bit_the_old_rule():
    f = fdi.table4_faults(0.1)
    assert np.all(np.asarray(f.ramp_s) == 0.0)
    for t in np.linspace(0.0, 207.0, 97):
        old = jnp.where((t >= f.onset_s) & (t < f.end_s), f.magnitude, 0.0)
        np.testing.assert_array_equal(np.asarray(f.active(t)), np.asarray(old))
    f32 = mj.make_faults({"air_leak": (0.1, 1.0, 9.0)}, dtype=jnp.float32)
    assert f32.active(jnp.float32(2.0)).dtype == jnp.float32


@pytest.mark.slow
def test_ramp_fault_in_the_closed_loop_grows_linearly():
    P = mj.EngineParams()
    ctrl = mj.default_controller(P)
    f = mj.make_faults({"speed_sensor": (0.1, 1.05, np.inf, 2.0)})
    tr = mj.simulate_closed_loop(P, ctrl, jnp.full(40, 30.0), dt=0.1, faults=f)
    t = np.asarray(tr.time_s)
    expect = np.where(t >= 1.05, 0.1 * np.clip((t - 1.05) / 2.0, 0, 1), 0.0)
    np.testing.assert_allclose(np.asarray(tr.active[:, 0]), expect, atol=1e-12)
    ratio = np.asarray(tr.y_meas[:, 0] / tr.y_true[:, 0])
    np.testing.assert_allclose(ratio, 1.0 + expect, rtol=1e-12)


@pytest.mark.parametrize("bad", [-1.0, np.nan, np.inf])
def test_ramp_errors(bad):
    with pytest.raises(ValueError, match="ramp_s"):
        mj.make_faults({"air_leak": (0.1, 1.0, 5.0, bad)})
    with pytest.raises(ValueError, match="ramp_s"):
        mj.FaultSet(jnp.zeros(6), jnp.zeros(6), jnp.full(6, jnp.inf), jnp.full(6, bad))
    with pytest.raises(ValueError, match="ramp_s"):
        mj.make_faults({"air_leak": (0.1, 1.0, 5.0, 1.0, 2.0)})


# ------------------------------------------------------------------ the RLS core


def _weighted_ridge(z, e, updated, lam, p0):
    """RLS with forgetting from theta = 0, P = p0 I, skipping the frozen samples, in
    closed form: argmin sum_i lam^(m - 1 - j_i) |e_i - theta^T z_i|^2 + lam^m / p0 |theta|^2
    over the m updated samples (j_i = rank of sample i among them)."""
    zi, ei = z[updated], e[updated]
    m = zi.shape[0]
    w = lam ** (m - 1 - np.arange(m))
    A = np.vstack([np.sqrt(w)[:, None] * zi, np.sqrt(lam**m / p0) * np.eye(z.shape[1])])
    b = np.vstack([np.sqrt(w)[:, None] * ei, np.zeros((z.shape[1], e.shape[1]))])
    return np.linalg.lstsq(A, b, rcond=None)[0]


def _planted(n=400, seed=0):
    rng = np.random.default_rng(seed)
    z = np.column_stack([rng.uniform(0, 1, (n, 3)), np.ones(n)])
    theta_true = np.array([[0.2, -0.1], [0.0, 0.3], [-0.15, 0.05], [0.4, -0.25]])
    e0 = z @ theta_true + 0.01 * rng.standard_normal((n, 2))
    return jnp.asarray(z), jnp.asarray(e0), theta_true


def test_rls_with_forgetting_equals_weighted_least_squares_and_removes_the_offset():
    z, e0, theta_true = _planted()
    n = z.shape[0]
    lam, p0 = 0.99, 5.0
    ad = fdi.Adaptation(lam, 0, n, p0, "output_layer")  # learn = n: never frozen
    big = jnp.full(2, 1e6)
    final, (r, *_rest) = fdi.adapt_scan(e0, z, jnp.ones(n, bool), -big, big, 0.9, 3, ad)
    ref = _weighted_ridge(np.asarray(z), np.asarray(e0), np.ones(n, bool), lam, p0)
    np.testing.assert_allclose(np.asarray(final.theta), ref, rtol=1e-8, atol=1e-10)
    # the planted offset is learnt: late a-priori residuals are at the noise level
    late = np.abs(np.asarray(r)[-100:]).mean()
    assert late < 0.02 < np.abs(np.asarray(e0)[-100:]).mean()
    np.testing.assert_allclose(np.asarray(final.theta), theta_true, atol=0.03)


def test_freeze_while_alarm_is_up_and_hold_off():
    z, e0, _ = _planted(n=300, seed=1)
    e0 = np.asarray(e0).copy()
    e0[150:170, 0] += 2.0  # a 20-sample "fault" far outside the bands
    e0 = jnp.asarray(e0)
    hold = 15
    ad = fdi.Adaptation(0.98, hold, 100, 5.0, "output_layer")
    band = jnp.full(2, 0.5)
    final, (r, ef, flags, alarm, frozen, theta) = fdi.adapt_scan(
        e0, z, jnp.ones(300, bool), -band, band, 0.5, 2, ad, record_theta=True)
    alarm, frozen, theta = np.asarray(alarm), np.asarray(frozen), np.asarray(theta)
    assert alarm[150:170].any() and not alarm[:100].any()
    up = np.flatnonzero(alarm)
    assert len(up) >= 10
    for k in up:  # exact equality: nothing learnt while the alarm is up
        np.testing.assert_array_equal(theta[k], theta[k - 1])
    last = up.max()
    for k in range(last + 1, last + 1 + hold):  # and for the hold-off after it clears
        assert frozen[k]
        np.testing.assert_array_equal(theta[k], theta[k - 1])
    assert not frozen[last + hold + 1]
    assert np.any(theta[last + hold + 1] != theta[last + hold])  # learning resumed
    assert np.all(frozen[alarm])
    # the final state equals the closed form over the updated samples only
    ref = _weighted_ridge(np.asarray(z), np.asarray(e0), ~frozen, 0.98, 5.0)
    np.testing.assert_allclose(np.asarray(final.theta), ref, rtol=1e-7, atol=1e-10)
    # the residual the bands see during the fault keeps the fault (it is not learnt away)
    assert np.asarray(r)[160:170, 0].mean() > 1.5


def test_learn_window_never_freezes_and_never_alarms():
    z, e0, _ = _planted(n=120)
    e0 = e0.at[:, 0].add(5.0)
    band = jnp.full(2, 0.1)
    ad = fdi.Adaptation(0.99, 10, 120, 1.0)
    _, (_, _, _, alarm, frozen, _) = fdi.adapt_scan(e0, z, jnp.ones(120, bool), -band, band,
                                                   0.9, 1, ad)
    assert not np.asarray(alarm).any() and not np.asarray(frozen).any()


@pytest.mark.parametrize("kw, match", [
    ({"forgetting": 0.0}, "forgetting"), ({"forgetting": 1.01}, "forgetting"),
    ({"hold_off": -1}, "hold_off"), ({"hold_off": 1.5}, "hold_off"),
    ({"learn": -3}, "learn"), ({"p0": 0.0}, "p0"), ({"p0": np.inf}, "p0"),
])
def test_adaptation_input_errors(kw, match):
    with pytest.raises(ValueError, match=match):
        fdi.Adaptation(**kw).checked()


def test_adaptation_bad_features_and_types():
    with pytest.raises(ValueError, match="features"):
        fdi.Adaptation(features="bands")
    det = _synthetic_detector()
    u, y = _synthetic_run(7)
    with pytest.raises(TypeError, match="Adaptation"):
        fdi.diagnose_adaptive(det, {"forgetting": 0.99}, u, y)
    with pytest.raises(ValueError, match="outputs"):
        fdi.diagnose_adaptive(det, fdi.Adaptation(), u, y[:, :1])
    with pytest.raises(ValueError, match="forgetting"):
        fdi.diagnose_adaptive(det, fdi.Adaptation(forgetting=2.0), u, y)


# ------------------------------------------------------------------ the whole detector


def _synthetic_run(seed, n=300):
    u, y = dataset(n, seed)
    return jnp.asarray(u), jnp.asarray(y)


_DET = {}


def _synthetic_detector():
    """An RLS model of the synthetic system and quantile bands from one of its runs (no
    classifier: the isolation path is covered by the slow robustness test)."""
    if "det" not in _DET:
        u, y = _synthetic_run(0, 600)
        model = fdi.fit_narx_rls(u, y, 6, "paper_text", key=jax.random.key(0), n_init=1,
                                 preset="pipeline")
        d = fdi.diagnose(fdi.Detector(model, fdi.Thresholds.symmetric(jnp.ones(2)), None,
                                      0.9, 0.1, 3), u, y)
        bands = fdi.thresholds_from_fault_free(d.filtered[20:], quantile=0.99, margin=0.1)
        _DET["det"] = fdi.Detector(model, bands, None, 0.9, 0.1, 3)
    return _DET["det"]


def test_pinned_correction_is_diagnose_and_vmap_matches_single_calls():
    det = _synthetic_detector()
    runs = [_synthetic_run(s) for s in (3, 4)]
    U = jnp.stack([r[0] for r in runs])
    Y = jnp.stack([r[1] for r in runs]).at[1, 150:, 0].multiply(1.3)  # a fault in run 1
    pinned = fdi.Adaptation(1.0, 0, 0, 1e-30)  # P ~ 0: the correction stays 0
    f = eqx.filter_jit(jax.vmap(lambda u, y: fdi.diagnose_adaptive(det, pinned, u, y)))
    got = f(U, Y)
    diag = eqx.filter_jit(fdi.diagnose)
    for j in range(2):
        ref = diag(det, U[j], Y[j])
        np.testing.assert_allclose(np.asarray(got.y_hat[j]), np.asarray(ref.y_hat),
                                   rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(np.asarray(got.raw[j]), np.asarray(ref.raw), atol=1e-12)
        np.testing.assert_allclose(np.asarray(got.filtered[j]), np.asarray(ref.filtered),
                                   atol=1e-12)
        np.testing.assert_array_equal(np.asarray(got.alarm[j]), np.asarray(ref.alarm))
    assert np.asarray(got.alarm[1]).any()
    # adapting for real, vmapped = one call per scenario
    ad = fdi.Adaptation(0.995, 10, 50, 10.0)
    g = eqx.filter_jit(jax.vmap(lambda u, y: fdi.diagnose_adaptive(det, ad, u, y)))(U, Y)
    one = eqx.filter_jit(fdi.diagnose_adaptive)(det, ad, U[1], Y[1])
    np.testing.assert_allclose(np.asarray(g.raw[1]), np.asarray(one.raw), rtol=1e-10,
                               atol=1e-13)
    np.testing.assert_array_equal(np.asarray(g.frozen[1]), np.asarray(one.frozen))
    # the corrected prediction and the residual agree: y - y_hat = r in scaled units
    sc = det.model.y_scaler
    np.testing.assert_allclose(np.asarray(sc.transform(Y[1]) - sc.transform(one.y_hat))[2:],
                               np.asarray(one.raw)[2:], atol=1e-10)


def test_adaptation_removes_a_planted_plant_offset():
    """The synthetic plant with a 5 % gain on output 0 (a 'fleet member'): the nominal
    detector alarms on fault-free data, the adapted one far less."""
    det = _synthetic_detector()
    u, y = _synthetic_run(5, 800)
    y = y.at[:, 0].multiply(1.05)
    nominal = eqx.filter_jit(fdi.diagnose)(det, u, y)
    adapted = eqx.filter_jit(fdi.diagnose_adaptive)(
        det, fdi.Adaptation(0.999, 20, 400, 10.0, "output_layer"), u, y)
    a_nom = np.asarray(nominal.alarm)[400:].mean()
    a_ad = np.asarray(adapted.alarm)[400:].mean()
    assert a_nom > 0.2 and a_ad < 0.02, (a_nom, a_ad)
    # the planted offset (the mean residual of the scaled channel) is removed
    off_nom = abs(np.asarray(nominal.raw)[400:, 0].mean())
    off_ad = abs(np.asarray(adapted.raw)[400:, 0].mean())
    assert off_ad < 0.3 * off_nom, (off_ad, off_nom)


# ------------------------------------------------------------------ the command


@pytest.mark.slow
def test_robustness_quick_writes_json_and_meets_done_when(tmp_path):
    from fdi.commands import robustness

    res = robustness.main(quick=True, seed=0, out_dir=tmp_path, verbose=False)
    data = json.loads((tmp_path / "robustness.json").read_text())
    assert (tmp_path / "robustness.png").stat().st_size > 1000
    assert set(data) >= {"levels", "mismatch", "ramp", "config", "version"}
    assert [lv["dispersion"] for lv in data["levels"]] == [0.0, 0.01, 0.02, 0.05, 0.1]
    keys = {"far_fault_free", "detection_probability", "fia", "mean_delay_s"}
    for block in [*data["levels"], *data["mismatch"].values()]:
        for det in ("nominal", "adapted"):
            assert keys <= set(block[det])
    assert set(data["mismatch"]) == {"adiabatic", "delay_none"}
    top = data["levels"][-1]
    assert top["adapted"]["far_fault_free"] < top["nominal"]["far_fault_free"]
    assert (top["adapted"]["detection_probability"]
            >= top["nominal"]["detection_probability"] - 0.05)
    assert data["ramp"]["largest_dispersion"]["adapted"]["detection_probability"] == 1.0
    assert data["done_when"]["all"] and res["done_when"] == data["done_when"]
    assert "data_roles" in data["config"]


def test_robustness_command_line_checks_its_arguments(tmp_path, capsys):
    from fdi.commands.cli import main

    with pytest.raises(SystemExit) as e:
        main(["robustness", "--seed", "-1", "--out", str(tmp_path)])
    assert e.value.code == 2 and "argument --seed:" in capsys.readouterr().err
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    assert main(["robustness", "--quick", "--out", str(blocker)]) == 2  # before any work
    assert "--out" in capsys.readouterr().err


def test_robustness_plant_flag_is_checked_and_recorded(tmp_path, capsys):
    from fdi.commands import robustness
    from fdi.commands.cli import build_parser, main

    p = build_parser()
    assert p.parse_args(["robustness", "--out", "x"]).plant == "nominal"
    assert p.parse_args(["robustness", "--out", "x", "--plant", "mismatched, adiabatic"]
                        ).plant == "mismatched,adiabatic"
    with pytest.raises(SystemExit) as e:
        main(["robustness", "--out", str(tmp_path), "--plant", "mismatch"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "argument --plant:" in err and "did you mean 'mismatched'" in err
    plant, info = robustness._plant("mismatched")
    assert plant.dispersion == () and float(plant.film_weight) == 1.0  # the fleets disperse
    assert float(plant.ego_lag_s) == 0.15 and info["presets"] == ["mismatched"]
    assert info["fields"]["film_weight"] == 1.0 and info["dispersion"].startswith("not drawn")
    assert robustness._plant("nominal") == (None, {"presets": ["nominal"], "fields":
                                                   mj.Plant().describe(), "dispersion": "none"})
    assert robustness._plant("dispersion")[0] is None  # nothing left but the dispersion
    with pytest.raises(ValueError, match="did you mean 'slow_ego'"):  # before any training
        robustness.main(plant="slow_eg", out_dir=tmp_path / "r", verbose=False)


@pytest.mark.slow
def test_robustness_runs_every_group_on_the_plant(tmp_path, monkeypatch):
    """A tiny study on the slow-EGO plant with the saved quick detector: every closed-loop
    batch gets that plant, and robustness.json records it."""
    from fdi.commands import robustness

    seen = []
    run = fdi.run_scenarios_batched

    def spy(*args, plant=None, **kw):
        seen.append(plant)
        return run(*args, plant=plant, **kw)

    monkeypatch.setattr(fdi, "run_scenarios_batched", spy)
    cfg = robustness.Config(n_engines=2, n_ramp_engines=1)
    res = robustness.main(seed=0, out_dir=tmp_path, config=cfg, plant="slow_ego",
                          detector_dir=Path(__file__).parent / "data" / "detector_quick",
                          verbose=False)
    data = json.loads((tmp_path / "robustness.json").read_text())
    groups = len(robustness.DISPERSION_LEVELS) + len(robustness.MISMATCHES) + 2
    assert len(seen) == groups
    assert all(float(p.ego_lag_s) == 0.15 and float(p.ego_delay_s) == 0.1 for p in seen)
    assert data["config"]["plant"]["presets"] == ["slow_ego"] == res["config"]["plant"][
        "presets"]
    assert data["config"]["plant"]["fields"]["ego_delay_s"] == 0.1
    for block in [*data["levels"], *data["mismatch"].values()]:
        assert {"far_fault_free", "detection_probability"} <= set(block["adapted"])
