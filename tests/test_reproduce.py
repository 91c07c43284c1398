"""`mvem-fdi reproduce --quick` end to end: it asserts on its own metrics."""

import json
import os

import jax.numpy as jnp
import numpy as np
import pytest

import fdi
import mvem_jax as mj
from experiments import reproduce

FAULTS = list(mj.FAULT_NAMES)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("repro")
    metrics = reproduce.main(quick=True, out_dir=out, verbose=False)
    return out, metrics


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
    assert m["summary"]["all_detected"] and m["summary"]["all_isolated"]


def test_metrics_json_has_the_documented_keys(run):
    out, m = run
    on_disk = json.loads((out / "metrics.json").read_text())
    assert on_disk["summary"] == m["summary"]
    ff = on_disk["feedforward"]
    assert len(ff) == 9 and {"throttle_deg", "fuel_kg_s", "afr"} <= set(ff[0])
    assert {"afr_max_abs_error_settled", "first_step_overshoot_pct"} <= set(on_disk["closed_loop"])
    assert 37.0 <= on_disk["closed_loop"]["first_step_overshoot_pct"] <= 39.0
    model = on_disk["model"]
    assert model["method"] == "rls" and model["hidden"] == 15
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


def test_report_and_figures_written(run):
    out, m = run
    report = (out / "report.md").read_text()
    for name in m["figures"].values():
        assert (out / name).stat().st_size > 1000
        assert f"]({name})" in report
    for table in ("Table 2", "Table 5", "Tables 3 and 4", "Confusion matrix"):
        assert table in report
    assert not [p for p in os.listdir(out) if p.endswith(".tmp")]


def test_detector_bad_inputs(run):
    _, m = run
    u = jnp.zeros((50, 2))
    y = jnp.ones((50, 4))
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
