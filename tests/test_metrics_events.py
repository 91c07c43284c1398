"""Fault events of metrics.md on the hand-made scenario of `hand_scenario`: events,
detection windows and delays, strict isolation, clear time and FIA."""

import functools

import equinox as eqx
import numpy as np
import pytest
from hand_scenario import ALARM, DECISION, DT, LABELS, NAN, G, W

import fdi

# ---------------------------------------------------------------- events


def test_find_events():
    labels = np.array([1, 1, 0, 2, 3, 3, 0, 0, 4], np.int32)
    ev = fdi.find_events(labels, max_events=6)
    assert int(ev.count) == 4
    np.testing.assert_array_equal(ev.label, [1, 2, 3, 4, 0, 0])
    np.testing.assert_array_equal(ev.start, [0, 3, 4, 8, 9, 9])
    np.testing.assert_array_equal(ev.stop, [2, 4, 6, 9, 9, 9])
    np.testing.assert_array_equal(ev.valid, [1, 1, 1, 1, 0, 0])
    ev0 = fdi.find_events(np.zeros(4, np.int32), max_events=2)
    assert int(ev0.count) == 0 and not np.any(ev0.valid)
    with pytest.raises(eqx.EquinoxRuntimeError, match="max_events=3"):
        eqx.filter_jit(functools.partial(fdi.find_events, max_events=3))(labels)
    with pytest.raises(ValueError, match="max_events"):
        fdi.find_events(labels, max_events=0)


def test_event_metrics_hand():
    m = fdi.event_metrics(ALARM, LABELS, dt=DT, warmup=W, grace=G, decision=DECISION, max_events=4)
    np.testing.assert_array_equal(m.events.label, [1, 5, 6, 0])
    np.testing.assert_array_equal(m.events.start, [4, 13, 16, 20])
    np.testing.assert_array_equal(m.window_stop, [10, 16, 20, 20])
    # A: first alarm 5 -> (5 - 4) * 0.5 = 0.5 s. B: no alarm in [13, 16) (the alarm at 16
    # belongs to C). C: alarm at its onset -> 0 s.
    np.testing.assert_array_equal(m.detected, [1, 0, 1, 0])
    np.testing.assert_allclose(m.detection_delay, [0.5, NAN, 0.0, NAN])
    # Plurality rule (over the alarmed samples of the fault window [k_on, k_off)): A's
    # alarmed samples 5, 6, 7 decide 2, 1, 1 -> speed (1) most frequent. C's alarmed
    # sample 16 decides 6 -> isolated (the alarm at 19 is in the grace window). B: none.
    np.testing.assert_array_equal(m.isolated_plurality, [1, 0, 1, 0])
    # Strict rule (metrics.md): A from its first alarm 5 to 7: 2 of 3 right (> 1.5) ->
    # isolated; C from 16 to 17: decisions 6, 0 -> 1 of 2, not more than half -> not.
    np.testing.assert_array_equal(m.isolated, [1, 0, 0, 0])
    # Clear time: A's grace window [8, 10) has an alarm at its last sample 9 -> not
    # cleared (NaN); B's is empty (C starts at 16); C's [18, 20) alarms at 19 -> NaN.
    assert np.all(np.isnan(m.clear_time))
    # Isolation delay: A's decisions on [4, 8) are 0, 2, 1, 1 -> true from k* = 6 on ->
    # (6 - 4) * 0.5 = 1.0 s. B ends wrongly decided (0 at 15), C too (0 at 17) -> NaN.
    np.testing.assert_allclose(m.isolation_delay, [1.0, NAN, NAN, NAN])
    # Without decisions, isolation is empty.
    m2 = fdi.event_metrics(ALARM, LABELS, dt=DT, warmup=W, grace=G, max_events=4)
    assert not np.any(m2.isolated) and np.all(np.isnan(m2.isolation_delay))
    np.testing.assert_array_equal(m2.detected, m.detected)


def test_event_edges_warmup_and_end():
    # Event [0, 3) starts in the warm-up (W = 2): the alarm at 1 is ignored, the one at 2
    # counts -> delay (2 - 0) * 0.1 = 0.2 s. Event [6, 8) runs to the end (N = 8): its
    # window is clipped at N; alarm at 7 -> delay 0.1 s; decisions 5, 5 on [6, 8) but
    # decision at 6 is wrong (0) -> k* = 7 -> isolation delay 0.1 s.
    labels = np.array([2, 2, 2, 0, 0, 0, 5, 5], np.int32)
    alarm = np.array([0, 1, 1, 0, 0, 0, 0, 1], bool)
    decision = np.array([0, 2, 2, 0, 0, 0, 0, 5], np.int32)
    m = fdi.event_metrics(alarm, labels, dt=0.1, warmup=2, grace=5, decision=decision)
    np.testing.assert_array_equal(m.window_stop[:2], [6, 8])
    np.testing.assert_allclose(m.detection_delay[:2], [0.2, 0.1])
    # Event 0's decisions on [0, 3): the one at 1 is in the warm-up (-> no_fault), 2 is
    # right -> k* = 2 -> 0.2 s.
    np.testing.assert_allclose(m.isolation_delay[:2], [0.2, 0.1])
    np.testing.assert_array_equal(m.isolated[:2], [1, 1])


@pytest.mark.parametrize(
    "decided, isolated, delay",
    [
        # Event [1, 5) alarmed throughout; true class 3.
        ([3, 3, 0, 0], False, NAN),  # tie 2:2 with no_fault; ends wrong
        ([3, 3, 0, 3], True, 3.0),  # 3 most frequent; true from k = 4 -> (4 - 1) * 1 s
        ([0, 0, 0, 3], False, 3.0),  # no_fault most frequent, yet ends right
        ([3, 3, 3, 3], True, 0.0),
    ],
)
def test_isolated_ties_and_no_fault(decided, isolated, delay):
    labels = np.array([0, 3, 3, 3, 3, 0], np.int32)
    alarm = np.array([0, 1, 1, 1, 1, 0], bool)
    decision = np.r_[0, decided, 0].astype(np.int32)
    m = fdi.event_metrics(alarm, labels, dt=1.0, decision=decision, max_events=1)
    assert bool(m.isolated[0]) is isolated
    np.testing.assert_allclose(m.isolation_delay[0], delay)


def test_clear_time_and_strict_isolation_hand():
    # N = 12, dt = 0.2 s, grace 4. Event [2, 5) (class 4); alarms 3..6 -> grace window
    # [5, 9): last alarm 6 -> clears at 7 -> (7 - 5) * 0.2 = 0.4 s. Decisions on [2, 5):
    # 0, 4, 0 -> from the first alarm (3): samples 3, 4 -> 1 of 2 right -> not isolated;
    # plurality over alarmed 3, 4: {4: 1, 0: 1} tie -> not isolated either.
    labels = np.array([0, 0, 4, 4, 4, 0, 0, 0, 0, 0, 0, 0], np.int32)
    alarm = np.zeros(12, bool)
    alarm[3:7] = True
    decision = np.zeros(12, np.int32)
    decision[3] = 4
    m = fdi.event_metrics(alarm, labels, dt=0.2, grace=4, decision=decision, max_events=1)
    np.testing.assert_allclose(m.clear_time, [0.4])
    assert not bool(m.isolated[0]) and not bool(m.isolated_plurality[0])
    # Decided right at 3 and 4: 2 of 2 -> isolated; an alarm that clears at once -> 0 s.
    decision[4] = 4
    alarm[5:7] = False
    m = fdi.event_metrics(alarm, labels, dt=0.2, grace=4, decision=decision, max_events=1)
    assert bool(m.isolated[0]) and bool(m.isolated_plurality[0])
    np.testing.assert_allclose(m.clear_time, [0.0])
    # Grace 0: no grace window -> clear time undefined.
    m = fdi.event_metrics(alarm, labels, dt=0.2, grace=0, decision=decision, max_events=1)
    assert np.isnan(m.clear_time[0])
    s = fdi.summarise_scenario(alarm, labels, dt=0.2, grace=4, decision=decision)
    assert s["detection"]["per_fault"]["afr_sensor"]["clear_s"] == 0.0
    assert s["isolation"]["per_fault"]["afr_sensor"]["isolated_plurality"] is True


def test_fia_hand():
    # FIA (LiU-ICE, hard decisions): detected = alarmed scored faulty samples. Here faulty
    # samples 1..6 (classes 1, 1, 1, 2, 2, 2), alarms at 2, 3, 4, 6; decisions there 1, 2,
    # 2, 2 -> right: 2 (1), 4 (2), 6 (2) -> 3 of 4 = 0.75. The wrong decision at the
    # unalarmed sample 5 and the alarm at the fault-free sample 7 do not count.
    labels = np.array([0, 1, 1, 1, 2, 2, 2, 0], np.int32)
    alarm = np.array([0, 0, 1, 1, 1, 0, 1, 1], bool)
    decision = np.array([0, 0, 1, 2, 2, 5, 2, 3], np.int32)
    s = fdi.summarise_scenario(alarm, labels, dt=1.0, decision=decision)
    assert s["isolation"]["fia"] == pytest.approx(0.75)
    assert s["isolation"]["fia"] == s["isolation"]["accuracy"]
