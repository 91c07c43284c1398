"""Confusion matrix and isolation accuracy (against scikit-learn), the one-call scenario
metrics under jit and vmap, their input checks, and the JSON summary, on the hand-made
scenario of `hand_scenario`."""

import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hand_scenario import ALARM, DECISION, DT, LABELS, NAN, G, N, W
from sklearn.metrics import confusion_matrix as sk_confusion

import fdi

# ---------------------------------------------------------------- confusion and accuracy


def test_confusion_hand_and_sklearn():
    c = fdi.confusion_matrix(DECISION, LABELS, warmup=W, grace=G)
    expect = np.full((7, 7), NAN)
    expect[:, [0, 1, 5, 6]] = 0.0
    # no_fault column: scored fault-free 2, 3, 10, 11, 12 decided 0, 0, 0, 4, 0.
    expect[0, 0], expect[4, 0] = 0.8, 0.2
    # speed column: 4-7 decided 0, 2, 1, 1.
    expect[0, 1], expect[2, 1], expect[1, 1] = 0.25, 0.25, 0.5
    # air_leak column: 13-15 all 0. injector column: 16, 17 decided 6, 0.
    expect[0, 5] = 1.0
    expect[6, 6], expect[0, 6] = 0.5, 0.5
    np.testing.assert_allclose(c, expect)
    # scikit-learn: cm[true, pred] over the scored samples, transposed, columns normalised.
    scored = np.asarray(fdi.scored_mask(LABELS, warmup=W, grace=G))
    cm = sk_confusion(LABELS[scored], DECISION[scored], labels=range(7)).T.astype(float)
    present = cm.sum(0) > 0
    np.testing.assert_allclose(c[:, present], cm[:, present] / cm[:, present].sum(0))
    assert np.all(np.isnan(np.asarray(c)[:, ~present]))
    np.testing.assert_array_equal(
        fdi.confusion_counts(DECISION, LABELS, warmup=W, grace=G), cm.astype(int)
    )


def test_confusion_random_against_sklearn():
    rng = np.random.default_rng(3)
    labels = rng.integers(0, 7, size=500).astype(np.int32)
    decision = np.where(rng.random(500) < 0.7, labels, rng.integers(0, 7, size=500))
    c = fdi.confusion_matrix(decision, labels)
    cm = sk_confusion(labels, decision, labels=range(7), normalize="true").T
    np.testing.assert_allclose(c, cm, rtol=1e-12)
    np.testing.assert_allclose(np.sum(c, axis=0), 1.0)


def test_isolation_accuracy_hand():
    # Detected faulty scored samples 5, 6, 7, 16 decided 2, 1, 1, 6 -> 3 of 4 right.
    acc = fdi.isolation_accuracy(DECISION, ALARM, LABELS, warmup=W, grace=G)
    np.testing.assert_allclose(acc, 0.75)
    assert np.isnan(fdi.isolation_accuracy(DECISION, np.zeros(N, bool), LABELS))


# ---------------------------------------------------------------- one call, jit and vmap


def _check_hand(m):
    np.testing.assert_allclose([m.tdr, m.far], [4 / 9, 1 / 5])
    np.testing.assert_allclose(m.events.detection_delay[:3], [0.5, NAN, 0.0])
    np.testing.assert_allclose(m.isolation_accuracy, 0.75)
    np.testing.assert_allclose(m.confusion[0, 0], 0.8)


def test_scenario_metrics_plain_jit_vmap():
    f = functools.partial(fdi.scenario_metrics, dt=DT, warmup=W, grace=G, max_events=4)
    _check_hand(f(ALARM, LABELS, decision=DECISION))
    # A batch of two scenarios: the hand one and one with every alarm on.
    alarms = np.stack([ALARM, np.ones(N, bool)])
    labels = np.stack([LABELS, LABELS])
    decisions = np.stack([DECISION, LABELS])
    out = jax.jit(jax.vmap(lambda a, lab, d: f(a, lab, decision=d)))(alarms, labels, decisions)
    _check_hand(jax.tree.map(lambda x: x[0], out))
    np.testing.assert_allclose([out.tdr[1], out.far[1]], [1.0, 1.0])
    np.testing.assert_array_equal(out.events.isolated[1], [1, 1, 1, 0])
    np.testing.assert_array_equal(out.events.isolated_plurality[1], [1, 1, 1, 0])
    np.testing.assert_allclose(out.events.isolation_delay[1], [0.0, 0.0, 0.0, NAN])
    np.testing.assert_allclose(out.isolation_accuracy[1], 1.0)
    # Pooling over the batch: sum the counts, then divide (9 faulty samples each).
    np.testing.assert_allclose(
        jnp.sum(out.counts.n_detected) / jnp.sum(out.counts.n_faulty), (4 + 9) / 18
    )
    # Warm-up, grace and dt traced (vmap over the protocol).
    g = jax.vmap(lambda w, gr: fdi.scenario_metrics(ALARM, LABELS, dt=DT, warmup=w, grace=gr).far)
    np.testing.assert_allclose(g(jnp.array([2, 0]), jnp.array([2, 0])), [1 / 5, 4 / 11])


def test_metric_bad_inputs():
    with pytest.raises(ValueError, match="labels must be a 1-D integer"):
        fdi.detection_rates(ALARM, LABELS.astype(float))
    with pytest.raises(ValueError, match="labels must be in 0..6"):
        fdi.confusion_matrix(DECISION, LABELS + 2)
    with pytest.raises(ValueError, match="alarm must have shape"):
        fdi.detection_rates(ALARM[:-1], LABELS)
    with pytest.raises(ValueError, match="dt must be in"):
        fdi.event_metrics(ALARM, LABELS, dt=0.0)
    with pytest.raises(ValueError, match="warmup must be a non-negative integer"):
        fdi.scenario_metrics(ALARM, LABELS, dt=DT, warmup=-1)
    with pytest.raises(ValueError, match="grace must be a non-negative integer"):
        fdi.detection_rates(ALARM, LABELS, grace=1.5)
    with pytest.raises(ValueError, match="at least one sample"):
        fdi.detection_rates(np.zeros(0, bool), np.zeros(0, np.int32))
    with pytest.raises(ValueError, match="decision must be in 0..6"):
        fdi.confusion_matrix(DECISION + 7, LABELS)
    with pytest.raises(ValueError, match="decision must have shape"):
        fdi.confusion_matrix(DECISION[:3], LABELS)


# ---------------------------------------------------------------- summary for JSON


def test_summarise_scenario():
    s = fdi.summarise_scenario(ALARM, LABELS, dt=DT, warmup=W, grace=G, decision=DECISION)
    json.dumps(s, allow_nan=False)  # JSON-ready: no NaN, plain types
    d = s["detection"]
    assert d["false_alarm_rate"] == pytest.approx(0.2)
    assert d["true_detection_rate"] == pytest.approx(4 / 9)
    assert set(d["per_fault"]) == {"speed_sensor", "air_leak", "injector"}
    assert d["per_fault"]["speed_sensor"] == {
        "detected": True,
        "delay_s": 0.5,
        "tdr": 0.75,
        "clear_s": None,  # still alarmed at the grace window's last sample
        "n_events": 1,
        "events": [{"start_sample": 4, "stop_sample": 8, "detected": True, "delay_s": 0.5,
                    "clear_s": None}],
    }
    assert d["per_fault"]["air_leak"]["detected"] is False
    assert d["per_fault"]["air_leak"]["delay_s"] is None
    i = s["isolation"]
    assert i["labels"] == list(fdi.FAULT_CLASSES)
    assert i["accuracy"] == pytest.approx(0.75)
    assert i["confusion"][0][0] == pytest.approx(0.8)
    assert i["confusion"][0][2] is None  # no pressure-sensor samples
    assert i["per_fault"]["speed_sensor"]["isolated"] is True
    assert i["per_fault"]["speed_sensor"]["delay_s"] == pytest.approx(1.0)
    assert i["per_fault"]["injector"]["isolated"] is False  # 1 of 2 from the first alarm
    assert i["per_fault"]["injector"]["isolated_plurality"] is True
    assert i["per_fault"]["injector"]["delay_s"] is None
    assert i["fia"] == pytest.approx(0.75)
    assert i["per_fault"]["air_leak"]["isolated"] is False
    assert s["protocol"]["warmup_samples"] == W and s["protocol"]["grace_samples"] == G
    # Without decisions there is no isolation block.
    assert "isolation" not in fdi.summarise_scenario(ALARM, LABELS, dt=DT)


def test_summarise_repeated_fault():
    labels = np.array([0, 1, 1, 0, 0, 1, 1, 0], np.int32)
    alarm = np.array([0, 0, 1, 0, 0, 1, 0, 0], bool)
    s = fdi.summarise_scenario(alarm, labels, dt=1.0)
    pf = s["detection"]["per_fault"]["speed_sensor"]
    # Delays 1 s and 0 s -> mean 0.5 s; both detected.
    assert pf["n_events"] == 2 and pf["detected"] is True
    assert pf["delay_s"] == pytest.approx(0.5)
