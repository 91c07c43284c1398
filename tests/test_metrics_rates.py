"""Labels and classes, the sample masks and the per-sample detection rates of
metrics.md on the hand-made scenario of `hand_scenario`."""

import numpy as np
import pytest
from hand_scenario import ALARM, LABELS, NAN, G, N, W

import fdi

# ---------------------------------------------------------------- labels


def test_fault_classes_and_helpers():
    assert fdi.FAULT_CLASSES == (
        "no_fault",
        "speed_sensor",
        "pressure_sensor",
        "temperature_sensor",
        "afr_sensor",
        "air_leak",
        "injector",
    )
    assert fdi.N_CLASSES == 7
    assert [fdi.fault_index(n) for n in fdi.FAULT_CLASSES] == list(range(7))
    assert fdi.fault_name(6) == "injector"
    np.testing.assert_array_equal(
        fdi.labels_from_names(["no_fault", "air_leak", "afr_sensor"]), [0, 5, 4]
    )
    assert fdi.names_from_labels(np.array([0, 1])) == ["no_fault", "speed_sensor"]
    with pytest.raises(ValueError, match="allowed: no_fault, speed_sensor"):
        fdi.fault_index("leak")
    with pytest.raises(ValueError, match="fault index must be in"):
        fdi.fault_name(7)
    with pytest.raises(ValueError, match="fault index must be an integer"):
        fdi.fault_name(1.0)
    with pytest.raises(ValueError, match="unknown fault class 'x'"):
        fdi.labels_from_names(["no_fault", "x"])


# ---------------------------------------------------------------- masks and rates


def test_masks():
    np.testing.assert_array_equal(np.flatnonzero(fdi.grace_mask(LABELS, G)), [8, 9, 18, 19])
    scored = fdi.scored_mask(LABELS, warmup=W, grace=G)
    expect = np.ones(N, bool)
    expect[[0, 1, 8, 9, 18, 19]] = False
    np.testing.assert_array_equal(scored, expect)


def test_detection_rates_hand():
    # Scored fault-free: 2, 3, 10, 11, 12 (5 samples); alarmed: 11 -> FAR = 1/5.
    # Scored faulty: 4-7, 13-15, 16-17 (9 samples); alarmed: 5, 6, 7, 16 -> TDR = 4/9.
    tdr, far = fdi.detection_rates(ALARM, LABELS, warmup=W, grace=G)
    np.testing.assert_allclose([tdr, far], [4 / 9, 1 / 5])
    c = fdi.detection_counts(ALARM, LABELS, warmup=W, grace=G)
    assert (int(c.n_faulty), int(c.n_detected), int(c.n_fault_free), int(c.n_false_alarms)) == (
        9,
        4,
        5,
        1,
    )
    # Without warm-up and grace: fault-free 0-3, 8-12, 18, 19 (11), alarmed 1, 9, 11, 19.
    tdr0, far0 = fdi.detection_rates(ALARM, LABELS)
    np.testing.assert_allclose([tdr0, far0], [4 / 9, 4 / 11])
    # Per class: speed 3/4, air_leak 0/3, injector 1/2; no_fault and absent classes NaN.
    np.testing.assert_allclose(
        fdi.per_class_tdr(ALARM, LABELS, warmup=W, grace=G),
        [NAN, 0.75, NAN, NAN, NAN, 0.0, 0.5],
    )


def test_rates_undefined_are_nan():
    tdr, far = fdi.detection_rates(np.zeros(5, bool), np.zeros(5, np.int32))
    assert np.isnan(tdr) and float(far) == 0.0
    tdr, far = fdi.detection_rates(np.ones(5, bool), np.ones(5, np.int32))
    assert float(tdr) == 1.0 and np.isnan(far)
