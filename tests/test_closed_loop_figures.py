"""Smoke test of experiments/closed_loop_figures.py in quick mode, asserting on its numbers."""

import json
import math

import numpy as np
import pytest

from experiments import closed_loop_figures

SETPOINT = 14.7


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("closed_loop")
    return out, closed_loop_figures.main(quick=True, out_dir=out)


def test_files_written(run):
    out, s = run
    names = ("fig11_staircase_throttle.png", "fig12_afr_closed_loop.png",
             "fig12_tuned_vs_paper.png", "afr_sensor_fault.png",
             "closed_loop_figures.npz", "closed_loop_figures.json")
    for name in names:
        path = out / name
        assert path.is_file() and path.stat().st_size > 0, path
        if name.endswith(".png"):
            assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(s["files"].values()) == sorted(str(out / n) for n in names)
    # the JSON holds the same numbers main returned
    assert json.loads((out / "closed_loop_figures.json").read_text()) == s
    with np.load(out / "closed_loop_figures.npz") as z:
        n = z["staircase_time_s"].shape[0]
        assert n == 180  # the paper's full staircase even in quick mode
        for key in ("paper_empty_film_afr_instant", "tuned_steady_afr_measured",
                    "tuned_empty_film_fuel_kg_s", "staircase_throttle_deg"):
            assert z[key].shape == (n,)
        # the step-end values in the JSON are the plotted arrays at the marked samples
        ends = z["step_end_index"]
        np.testing.assert_array_equal(z["paper_steady_afr_measured"][ends],
                                      s["step_end_afr"]["paper"])
        for key in ("fault_paper_afr_measured", "fault_tuned_afr_true", "fault_active"):
            assert z[key].shape == z["fault_time_s"].shape


def test_staircase_step_ends(run):
    _, s = run
    assert s["step_levels_deg"] == [20.0, 25.0, 30.0, 35.0, 40.0, 45.0, 50.0, 55.0, 60.0]
    for gains in ("paper", "tuned"):
        afr = np.asarray(s["step_end_afr"][gains])
        assert afr.shape == (9,)
        # near stoichiometric at every step end (docs/engine.md 9: 14.4-14.7 with the paper PID)
        assert np.all(np.abs(afr - SETPOINT) < 0.3), (gains, afr)


def test_empty_film_peak(run):
    _, s = run
    assert 37.0 <= s["empty_film_peak_pct"] <= 39.0
    # docs/engine.md 7: AFR(0+) = AFR_ss/(1 - X), at the first sample
    assert s["empty_film_peak_pct"] == pytest.approx(s["empty_film_peak_expected_pct"], abs=0.05)
    assert s["empty_film_peak_time_s"] == 0.0


def test_tuned_gains(run):
    _, s = run
    g = s["tuned_gains"]
    for name in ("kp_kg_s_per_afr", "ti_s"):
        assert math.isfinite(g[name]) and g[name] > 0, (name, g)
    assert math.isfinite(g["td_s"]) and g["td_s"] >= 0
    assert g["kp_kg_s_per_afr"] > s["paper_gains"]["kp_kg_s_per_afr"]
    info = s["tuning_info"]
    assert info["K_afr_per_kg_s"] < 0 and info["tau_s"] > 0 and info["theta_s"] >= 0


def test_afr_sensor_fault_is_masked_by_tuned_feedback(run):
    _, s = run
    f = s["afr_sensor_fault"]
    assert f["onset_s"] < f["end_of_window_time_s"] < f["end_s"]
    tuned, paper = f["tuned"], f["paper"]
    # tuned: the reading is pulled back to 14.7 while the engine runs rich by the fault
    assert abs(tuned["measured_afr_end_of_window"] - SETPOINT) < 0.1
    assert tuned["true_afr_end_of_window"] == pytest.approx(SETPOINT / 1.2, rel=0.01)
    # paper gains: practically inactive, the reading stays ~20 % lean
    assert paper["measured_afr_end_of_window"] > 17.0
    assert abs(paper["true_afr_end_of_window"] - SETPOINT) < 0.3
