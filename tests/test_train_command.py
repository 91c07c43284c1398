"""`mvem-fdi train`: its record (`train.json`) and the saved detector. The default tests read
the quick detector kept in tests/data (written by `mvem-fdi train --quick --seed 0`); the
slow one trains it again and checks that the two agree."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

import fdi
from fdi.commands import cli

SAVED = Path(__file__).parent / "data" / "detector_quick"


def _check_record(rec: dict) -> None:
    assert {"version", "seed", "dt", "config", "data_roles", "band_calibration",
            "model_selection", "classifier_selection"} <= set(rec)
    cal = rec["band_calibration"]
    cfg = rec["config"]
    # the statement covers the calibration runs' length, at the calibration maximum
    assert cal["design_count"] == 0
    assert cal["run_length_samples"] == cfg["calibration_samples"]
    assert cal["run_length_s"] == pytest.approx(cfg["calibration_samples"] * rec["dt"])
    assert cal["run_bound"] == pytest.approx(1 / (cal["n_calibration_runs"] + 1))
    assert cal["bound"] <= cal["target_far"]
    assert cal["statement"]["covered_run_samples"] == [cfg["warmup"] + 1,
                                                       cfg["calibration_samples"]]
    assert "calibration and hold-out run length" in rec["data_roles"]
    assert rec["model_selection"]["spec"] and rec["classifier_selection"]["chosen"]


def test_saved_record_and_detector_meta():
    rec = json.loads((SAVED / "train.json").read_text())
    _check_record(rec)
    det, meta = fdi.load_detector(SAVED)
    assert meta["dt"] == rec["dt"] and meta["band_calibration"] == rec["band_calibration"]
    np.testing.assert_allclose(np.asarray(det.thresholds.lower),
                               rec["band_calibration"]["thresholds_lower"], rtol=1e-15)


def test_config_from_its_record():
    """`TrainConfig.from_dict` inverts `dataclasses.asdict` through JSON (the saved
    quick config is the library's quick one; nested tuples come back as tuples)."""
    for cfg in (fdi.TrainConfig(), fdi.TrainConfig.quick(),
                fdi.TrainConfig(free_run_horizons=(50, None), free_run_output_weights=(1.0,) * 4)):
        back = fdi.TrainConfig.from_dict(json.loads(json.dumps(dataclasses.asdict(cfg))))
        assert back == cfg and isinstance(back.model_candidates[0], tuple)
    rec = json.loads((SAVED / "train.json").read_text())
    assert fdi.TrainConfig.from_dict(rec["config"]) == fdi.TrainConfig.quick()
    with pytest.raises(ValueError, match="unknown TrainConfig field 'hiden'; did you mean "
                                         "'hidden'.*allowed: .*hidden"):
        fdi.TrainConfig.from_dict({"hiden": 5})
    with pytest.raises(ValueError, match="band_rule must be"):
        fdi.TrainConfig.from_dict({"band_rule": "max"})


def test_bad_arguments(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["train", "--out", str(tmp_path), "--seed", "-1"])
    assert e.value.code == 2 and "--seed" in capsys.readouterr().err


@pytest.mark.slow
def test_train_quick_writes_the_record(tmp_path, capsys):
    out = tmp_path / "det"
    assert cli.main(["train", "--quick", "--out", str(out)]) == 0
    rec = json.loads((out / "train.json").read_text())
    _check_record(rec)
    det, _ = fdi.load_detector(out)
    ref, _ = fdi.load_detector(SAVED)
    saved = json.loads((SAVED / "train.json").read_text())
    # the same choices from the same seeds...
    assert rec["config"] == saved["config"] and rec["data_roles"] == saved["data_roles"]
    for key in ("spec", "width_scale", "training", "test_seeds", "selection_seeds"):
        assert rec["model_selection"][key] == saved["model_selection"][key], key
    assert rec["classifier_selection"]["chosen"] == saved["classifier_selection"]["chosen"]
    # ...and the same numbers to what XLA's code for another CPU makes of them: the LM fit
    # through the free run carries the last bits of the CPU's vector code into the model,
    # and the bands follow (2.3 % apart at most between two x86-64 machines, each
    # bit-for-bit repeatable on its own)
    np.testing.assert_allclose(np.asarray(det.thresholds.upper),
                               np.asarray(ref.thresholds.upper), rtol=0.05)
    for name, v in rec["model_selection"]["mae_scaled"].items():
        assert v == pytest.approx(saved["model_selection"]["mae_scaled"][name], rel=0.1), name
