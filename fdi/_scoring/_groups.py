"""Scores of a detector on a group of engines: Table 4 sequences beside fault-free runs,
and ramp faults growing from an onset. NumPy, not for jit."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ._robustness import fault_free_far
from ._summary import summarise_scenario


def score_group(alarm, decision, labels, n_sequences: int, *, dt: float, warmup: int,
                grace: int) -> dict[str, Any]:
    """A detector's figures on one group of runs: the first `n_sequences` are Table 4
    sequences, the rest fault-free runs.

    **Arguments:** `alarm`, `decision`, `labels`: per-sample arrays `(runs, N)`; `dt` the
    sample period [s]; `warmup` the samples not scored at the start (commissioning);
    `grace` the fault-free samples after each fault not scored as false alarms.

    **Returns:** `far_fault_free` (pooled per-sample FAR of the fault-free runs) and its
    worst run, `detection_probability` (fraction of the sequences' faults detected),
    `fia`, `mean_delay_s`, `far_sequences` and `detected_per_fault`.
    """
    alarm, decision, labels = np.asarray(alarm), np.asarray(decision), np.asarray(labels)
    if not 0 < n_sequences < alarm.shape[0]:
        raise ValueError(f"n_sequences must be in (0, {alarm.shape[0]}): the group needs "
                         f"sequences and fault-free runs, got {n_sequences}")
    seqs = [summarise_scenario(alarm[j], labels[j], dt=dt, warmup=warmup, grace=grace,
                               decision=decision[j]) for j in range(n_sequences)]
    pf = [v for s in seqs for v in s["detection"]["per_fault"].values()]
    delays = [v["delay_s"] for v in pf if v["detected"] and v["delay_s"] is not None]
    fia = [s["isolation"]["fia"] for s in seqs if s["isolation"]["fia"] is not None]
    per_fault = {n: float(np.mean([s["detection"]["per_fault"][n]["detected"] for s in seqs]))
                 for n in seqs[0]["detection"]["per_fault"]}
    ff = fault_free_far(alarm[n_sequences:], warmup=warmup)
    return {"far_fault_free": ff["far"], "far_fault_free_worst_run": ff["worst"],
            "detection_probability": float(np.mean([v["detected"] for v in pf])),
            "fia": float(np.mean(fia)) if fia else None,
            "mean_delay_s": float(np.mean(delays)) if delays else None,
            "far_sequences": float(np.mean([s["detection"]["false_alarm_rate"] for s in seqs])),
            "detected_per_fault": per_fault}


def score_ramps(alarm, names: Sequence[str], *, onset: int, warmup: int, dt: float,
                ramp_s: float, magnitudes: Mapping[str, float]) -> dict[str, Any]:
    """A detector's figures on ramp faults: `alarm` `(len(names) * m, N)` holds `m` runs
    per fault kind in `names` order, each fault growing linearly from 0 at sample `onset`
    to `magnitudes[name]` over `ramp_s` seconds.

    **Returns:** `detection_probability` (mean over kinds of the fraction of runs with an
    alarm after the onset), `mean_delay_s`, and `per_fault[name]` with `detected`,
    `mean_delay_s`, `magnitude_at_detection` and `far_before_onset` (per-sample alarm rate
    between the warm-up and the onset).
    """
    a = np.asarray(alarm, dtype=bool)
    if a.shape[0] % len(names):
        raise ValueError(f"alarm has {a.shape[0]} runs, not a multiple of {len(names)} kinds")
    if not 0 <= warmup <= onset < a.shape[1]:
        raise ValueError(f"need 0 <= warmup <= onset < {a.shape[1]}, got warmup {warmup}, "
                         f"onset {onset}")
    m = a.shape[0] // len(names)
    per = {}
    for i, nm in enumerate(names):
        aa = a[i * m:(i + 1) * m, onset:]
        hit = aa.any(axis=1)
        first = np.where(hit, aa.argmax(axis=1), -1)
        pre = a[i * m:(i + 1) * m, warmup:onset].mean()
        per[nm] = {"detected": float(hit.mean()),
                   "mean_delay_s": float(first[hit].mean() * dt) if hit.any() else None,
                   "magnitude_at_detection": (float(np.mean(np.minimum(
                       first[hit] * dt / ramp_s, 1.0)) * magnitudes[nm]) if hit.any()
                       else None),
                   "far_before_onset": float(pre)}
    det_all = [v["detected"] for v in per.values()]
    delays = [v["mean_delay_s"] for v in per.values() if v["mean_delay_s"] is not None]
    return {"detection_probability": float(np.mean(det_all)),
            "mean_delay_s": float(np.mean(delays)) if delays else None,
            "per_fault": per}
