"""Smoke test of experiments/rbf_model.py in quick mode, asserting on its numbers."""

import json

import numpy as np
import pytest

from experiments import rbf_model

OUTPUTS = rbf_model.OUTPUTS
# ~1 min (the experiment in quick mode): kept out of the default run's 10-minute budget;
# `.ci/run` runs it with the other slow tests. The library pieces it uses have their own
# fast tests (test_rbf, test_narx, test_rls, test_train_grad).
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("rbf_model")
    return out, rbf_model.main(quick=True, out_dir=out, verbose=False)


def _row(s, name):
    (row,) = [r for r in s["table5"] if r["name"] == name]
    return row


def _mean_mae(row):
    return float(np.mean([row["mae_free_run"][o] for o in OUTPUTS]))


def test_files(run):
    out, s = run
    for name in ("fig9_dependent_fault", "fig10_independent_fault", "fig14_speed",
                 "fig15_pressure", "fig16_temperature", "fig17_afr", "mae_vs_hidden"):
        assert (out / f"{name}.png").stat().st_size > 10_000
    assert json.loads((out / "rbf_model.json").read_text())["table5"] == json.loads(
        json.dumps(s["table5"]))
    with np.load(out / "rbf_model.npz") as z:
        assert z["y_test"].shape == (2070, 4)
        assert np.all(np.isfinite(z["free_run__paper_text__grad_linear"]))


def test_table5_rows_and_both_lag_readings(run):
    _, s = run
    names = {r["name"] for r in s["table5"]}
    for spec in ("paper_text", "paper_16"):
        for v in ("rls_paper", "rls_mu1", "rls_tuned", "rls_tuned_linear"):
            assert f"{spec}/{v}" in names
    for r in s["table5"]:
        assert r["hidden"] == 15
        assert set(r["mae_free_run"]) == set(OUTPUTS)


def test_gradient_training_improves_on_rls(run):
    """Gradient training through the free run (the `grad*` rows: the library's
    Levenberg–Marquardt free-run fit, `fdi.fit_free_run`) beats its RLS start on the
    held-out seed (mean scaled MAE over the four outputs, and speed and AFR each)."""
    _, s = run
    for grad, rls in (("paper_text/grad", "paper_text/rls_tuned"),
                      ("paper_text/grad_linear", "paper_text/rls_tuned_linear")):
        g, r = _row(s, grad), _row(s, rls)
        assert g["start"] == rls
        assert _mean_mae(g) <= 0.95 * _mean_mae(r), (grad, _mean_mae(g), _mean_mae(r))
        for o in ("speed", "afr"):
            assert g["mae_free_run"][o] < r["mae_free_run"][o], (grad, o)
        assert g["improvement_vs_start"]["mean_mae"] > 0.05
    assert s["gradient_vs_rls"]["improvement"]["mean_mae"] > 0.05
    assert s["gradient_vs_rls"]["all"]["paper_text/grad_linear"]["start"] == \
        "paper_text/rls_tuned_linear"


def test_stated_model_quality(run):
    """What quick mode reaches on the held-out seed with 15 units (paper's Table 5 beside):
    speed < 0.006 (paper 0.0038), pressure < 0.0942 (paper), temperature < 0.01 (paper
    0.0027: not reached), AFR < 0.029 (paper)."""
    _, s = run
    mae = _row(s, "paper_text/grad_linear")["mae_free_run"]
    assert mae["speed"] < 0.006
    assert mae["pressure"] < s["paper_table5"]["pressure"]
    assert mae["temperature"] < 0.01
    assert mae["afr"] < s["paper_table5"]["afr"]
    # the published RLS setting (mu = 0.98, width rule as is) free-runs far worse
    assert _mean_mae(_row(s, "paper_text/rls_paper")) > 5 * _mean_mae(
        _row(s, "paper_text/rls_tuned"))


def test_dependent_follows_fault_independent_does_not(run):
    """Figs. 9/10: under a +10 % speed-sensor fault the dependent model's prediction moves
    with the faulty measurement (so its residual shows little of the fault), the
    independent model's does not move at all (its residual shows all of it)."""
    _, s = run
    assert s["fault"]["models"]
    for resp in s["fault"]["models"].values():
        dep, ind = resp["dependent"], resp["independent"]
        assert dep["follow_fraction"] > 0.7
        assert dep["residual_fraction"] < 0.3
        assert ind["follow_fraction"] < 1e-6
        assert ind["residual_fraction"] == pytest.approx(1.0, abs=1e-6)
        assert ind["mean_abs_residual_window_scaled"] > 4 * dep["mean_abs_residual_window_scaled"]
        # the fault is 10 % of the speed, ~0.18 of the scaled range
        assert resp["fault_mean_abs_scaled"] == pytest.approx(
            ind["mean_abs_residual_window_scaled"], rel=0.2)


def test_hidden_sweep_and_timings(run):
    _, s = run
    sw = s["hidden_sweep"]
    assert sw["hidden"] == [5, 15, 30]
    for label in ("rls_tuned", "rls_tuned_linear"):
        assert len(sw[label]) == 3
        assert all(r[o] is not None and r[o] < 0.1 for r in sw[label] for o in OUTPUTS)
    # more units help the pure RBF network's speed and AFR free run (5 -> 30)
    assert sw["rls_tuned"][2]["speed"] < sw["rls_tuned"][0]["speed"]
    t = s["timings"]
    assert t["rls"]["hidden"] == 250 and t["rls"]["samples"] == 2068
    # timings are recorded (positive, finite); their size depends on the machine, so the
    # test does not bound them (the README's performance section reports them)
    assert 0 < t["rls"]["symmetric"]["median_s"] < float("inf")
    assert 0 < t["grad_step"]["truncated"]["step_s"] < float("inf")


def test_metric_row_trains_and_improves_on_its_rls_start(run):
    """The most accurate Adam-trained 15-unit row of the full run (u(k-2) lags, trainable
    metric, linear tail, long gradient training). In quick mode (300 steps) its gradient
    steps must lower the training loss and stay finite, and the early-stopped model must
    still beat its RLS start on the test seed."""
    out, s = run
    g, r = _row(s, "i12_o12/grad_metric_linear"), _row(s, "i12_o12/rls_tuned_linear")
    assert g["start"] == "i12_o12/rls_tuned_linear" and not g["diverged"]
    hist = np.load(out / "rbf_model.npz")["loss_history__i12_o12__grad_metric_linear"]
    assert len(hist) == s["config"]["metric_steps"] and np.isfinite(hist).all()
    assert hist[-20:].mean() < 0.9 * hist[0]
    assert _mean_mae(g) < _mean_mae(r)
