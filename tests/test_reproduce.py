"""`mvem-fdi reproduce --quick` end to end: it asserts on its own metrics (slow: one
quick run, about a minute; `pytest -m slow tests/test_reproduce.py`)."""

import json
import os

import jax.numpy as jnp
import numpy as np
import pytest

import fdi
import mvem_jax as mj
from fdi.commands import reproduce

FAULTS = list(mj.FAULT_NAMES)


slow = pytest.mark.slow


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("repro")
    metrics = reproduce.main(quick=True, out_dir=out, verbose=False)
    return out, metrics


@slow
def test_quick_detects_and_isolates_every_fault(run):
    _, m = run
    for s in m["seeds"]:
        assert set(s["detection"]["per_fault"]) == set(FAULTS)
        for name in FAULTS:
            d = s["detection"]["per_fault"][name]
            assert d["detected"], (s["seed"], name)
            assert 0.0 <= d["delay_s"] <= 5.0
            assert s["isolation"]["per_fault"][name]["isolated"], (s["seed"], name)
        assert s["detection"]["false_alarm_rate"] <= 0.01
        assert s["far_fault_free"] <= 2e-3
    assert m["summary"]["all_detected"] and m["summary"]["all_isolated"]


@slow
def test_headline_metrics_from_fresh_data(run):
    _, m = run
    det = m["detection"]
    # fault-free FAR on fresh seeds; no-grace FAR beside the FAR at the configured grace
    assert 0.0 <= det["far_fault_free"] <= 1e-3
    assert det["far_no_grace"] >= det["false_alarm_rate"]
    for name in FAULTS:
        c = det["per_fault"][name]["clear_s"]
        assert c is None or 0.0 <= c <= m["protocol"]["grace_samples"] * m["protocol"]["dt_s"]
    iso = m["isolation"]
    assert iso["fia"] == iso["accuracy"] and iso["fia"] >= 0.8
    for name in FAULTS:
        assert {"isolated", "isolated_plurality"} <= set(iso["per_fault"][name])
    # the conformal bound: stated, at most the target, and the FAR of fresh runs of the
    # calibration length (never design data) does not exceed it here
    cal = m["thresholds"]["calibration"]
    assert cal["bound"] <= cal["target_far"] == 1e-3
    assert cal["n_calibration_runs"] >= 999
    assert cal["far_holdout"] <= cal["target_far"]
    # the older quantile rule is reported beside it
    assert "quantile (older rule)" in m["thresholds"]["comparison"]
    r = m["robustness"]
    assert r["n_realisations"] == len(m["seeds"])
    assert r["far_fault_free"]["worst"] <= 2e-3 and r["fia"]["mean"] >= 0.9
    assert set(r["per_fault"]) == set(FAULTS)
    # isolation on magnitudes and onsets no classifier saw, for the chosen one
    unseen = iso["unseen"]
    assert set(unseen) == {"half", "paper", "x1.5", "flipped", "large"}
    assert all(v["fia"] >= 0.8 for v in unseen.values())
    assert "paper (fixed magnitude, raw)" in iso["unseen_variants"]
    # Table 5: >= 3 test seeds no selection used, each the registry's Table 5 test role
    model = m["model"]
    assert isinstance(model["selection_seeds"], list) and len(model["test_seeds"]) >= 3
    assert not set(model["test_seeds"]) & {*model["selection_seeds"], model["training_seed"]}
    assert {fdi.seed_owner(s)[2] for s in model["test_seeds"]} == {"model_test"}
    for o in ("speed", "pressure", "temperature", "afr"):
        per = [d[o] for d in model["mae_scaled_per_seed"]]
        assert model["mae_scaled"][o] == pytest.approx(np.mean(per))
        assert model["mae_scaled_worst"][o] == pytest.approx(np.max(per))


@slow
def test_metrics_json_has_the_documented_keys(run):
    out, m = run
    on_disk = json.loads((out / "metrics.json").read_text())
    assert on_disk["summary"] == m["summary"]
    ff = on_disk["feedforward"]
    assert len(ff) == 9 and {"throttle_deg", "fuel_kg_s", "afr"} <= set(ff[0])
    assert {"afr_max_abs_error_settled", "first_step_overshoot_pct"} <= set(on_disk["closed_loop"])
    assert 37.0 <= on_disk["closed_loop"]["first_step_overshoot_pct"] <= 39.0
    model = on_disk["model"]
    assert model["training"] in ("gradient_free_run", "rls") and model["hidden"] == 15
    assert set(model["rls"]["mae_scaled"]) == {"speed", "pressure", "temperature", "afr"}
    assert set(model["mae_scaled"]) == {"speed", "pressure", "temperature", "afr"}
    # a stated MAE the RLS model reaches (noise-free held-out data, free run)
    assert all(v is not None and 0 < v < 0.02 for v in model["mae_scaled"].values())
    det = on_disk["detection"]
    assert 0.0 <= det["false_alarm_rate"] <= 0.01
    for name in FAULTS:
        assert {"detected", "delay_s", "tdr"} <= set(det["per_fault"][name])
    iso = on_disk["isolation"]
    assert iso["labels"] == ["no_fault", *FAULTS]
    conf = np.array(iso["confusion"], dtype=float)
    assert conf.shape == (7, 7)
    np.testing.assert_allclose(np.nansum(conf, axis=0), 1.0, atol=1e-9)
    assert 0.0 <= iso["accuracy"] <= 1.0
    for name in FAULTS:
        assert {"isolated", "delay_s"} <= set(iso["per_fault"][name])


@slow
def test_report_and_figures_written(run):
    out, m = run
    report = (out / "report.md").read_text()
    for name in m["figures"].values():
        assert (out / name).stat().st_size > 1000
        assert f"]({name})" in report
    for table in ("Table 2", "Table 5", "Tables 3 and 4", "Confusion matrix", "Robustness",
                  "unseen magnitudes", "Which data chose what"):
        assert table in report
    # Table 5 has its four rows, each with numbers (ours and the paper's)
    t5 = report.split("## Table 5")[1].split("\n## ")[0]
    rows = [ln for ln in t5.splitlines() if ln.startswith("| ") and ln.split("|")[1].strip()
            in ("speed", "pressure", "temperature", "afr")]
    assert [r.split("|")[1].strip() for r in rows] == ["speed", "pressure", "temperature", "afr"]
    for r, o in zip(rows, ("speed", "pressure", "temperature", "afr")):
        cells = [c.strip() for c in r.split("|")[2:-1]]
        assert float(cells[0]) == pytest.approx(m["model"]["mae_scaled"][o], abs=5e-5)
        assert float(cells[-1]) == fdi.PAPER_TABLE5[o]
    assert not [p for p in os.listdir(out) if p.endswith(".tmp")]


def test_detector_bad_inputs():
    u = jnp.zeros((50, 2))
    model = fdi.fit_narx_rls(jnp.asarray(np.random.default_rng(0).uniform(size=(80, 2))),
                             jnp.asarray(np.random.default_rng(1).uniform(size=(80, 4))),
                             5, key=__import__("jax").random.key(0))
    with pytest.raises(ValueError, match="thresholds have 3 channels but the model has 4"):
        fdi.Detector(model, fdi.Thresholds.symmetric(jnp.ones(3)), None, 0.9)
    det = fdi.Detector(model, fdi.Thresholds.symmetric(jnp.ones(4)), None, 0.9)
    with pytest.raises(ValueError, match="takes 2 inputs and 4 outputs"):
        fdi.diagnose(det, u, jnp.ones((50, 3)))
    with pytest.raises(ValueError, match="threshold"):
        fdi.isolate(jnp.zeros((5, 7)), jnp.zeros(5, bool), mu=0.9, threshold=1.5)


def test_unwritable_output_directory(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(ValueError, match="cannot create the output directory"):
        reproduce.main(quick=True, out_dir=blocker / "sub", verbose=False)
