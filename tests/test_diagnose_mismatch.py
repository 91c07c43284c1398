"""`fdi.diagnose_log` with 60 s of commissioning on
logs of engines that are not the model, made by the project's plant variants
(`mvem_jax.mismatched_engine_log`: an engine drawn a few percent off the model,
Hendricks' load- and speed-dependent fuel-film map, a slower EGO sensor with a transport
delay, AR(1) coloured sensor noise; every other engine also with the adiabatic manifold),
run by the nominal ECU and written as CSV logs and read back as a user's would be.

Each fault starts 30 s after the commissioning and stays to the end of the log; alarms
are searched over the whole record after the commissioning, so an alarm before the onset
is a false alarm. The saved quick detector (tests/data/detector_quick) was trained on the
model alone."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import fdi
import mvem_jax as mj

DETECTOR = Path(__file__).parent / "data" / "detector_quick"
COMMISSION_S, N_ENGINES = 60.0, 4


def _plant(i: int) -> str:
    return "mismatched,adiabatic" if i % 2 else "mismatched"


def _score(diag: fdi.LogDiagnosis, fault: str | None, onset_s: float | None) -> dict:
    """False alarm (any alarm after the commissioning and before the onset; the whole log
    when fault-free), the delay of the first alarm at or after the onset, and whether the
    event holding that alarm names the fault."""
    t, k_c = diag.time_s, diag.commission_samples
    k_on = t.shape[0] if fault is None else int(np.searchsorted(t, onset_s - 1e-9))
    false_alarm = bool(np.any(diag.alarm[k_c:k_on]))
    delay = named = None
    hits = np.flatnonzero(diag.alarm[k_on:])
    if fault is not None and hits.size:
        k = k_on + int(hits[0])
        delay = float(t[k] - t[k_on])
        ev = [e for e in diag.events if e.start <= k < e.stop]
        named = bool(ev and ev[0].fault == fault)
    return {"false_alarm": false_alarm, "delay_s": delay, "named": named}


@pytest.fixture(scope="module")
def rows(tmp_path_factory):
    det, _ = fdi.load_detector(DETECTOR)
    base = tmp_path_factory.mktemp("logs")
    out = []
    for i in range(N_ENGINES):
        for fault, mag in [(None, None)] + [
                (f, m) for m in ("paper", "half") for f in mj.FAULT_NAMES]:
            path = base / f"engine{i}_{fault}_{mag}.csv"
            _, meta = mj.mismatched_engine_log(fault, magnitude=mag or "paper", seed=100 + i,
                                               plant=_plant(i), commission_s=COMMISSION_S,
                                               out=path)
            diag = fdi.diagnose_log(det, mj.read_log(path), dt=0.1, commission_s=COMMISSION_S)
            out.append(dict(_score(diag, fault, meta["onset_s"]), engine=i, fault=fault,
                            magnitude=mag))
    return out


@pytest.mark.slow
def test_no_false_alarm_in_the_fault_free_part_of_any_log(rows):
    bad = [(r["engine"], r["fault"], r["magnitude"]) for r in rows if r["false_alarm"]]
    assert bad == []


@pytest.mark.slow
def test_paper_magnitude_detected_within_2_s_and_named(rows):
    paper = [r for r in rows if r["magnitude"] == "paper"]
    late = [(r["engine"], r["fault"], r["delay_s"]) for r in paper
            if r["delay_s"] is None or r["delay_s"] > 2.0]
    assert late == []
    assert all(r["named"] for r in paper), [(r["engine"], r["fault"]) for r in paper
                                            if not r["named"]]


@pytest.mark.slow
def test_half_magnitude_detected_within_5_s_and_five_named(rows):
    for i in range(N_ENGINES):
        half = [r for r in rows if r["magnitude"] == "half" and r["engine"] == i]
        late = [(r["fault"], r["delay_s"]) for r in half
                if r["delay_s"] is None or r["delay_s"] > 5.0]
        assert late == [], i
        assert sum(bool(r["named"]) for r in half) >= 5, (i, half)
