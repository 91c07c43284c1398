"""Headline FDI figures over many realisations (docs/scoring.md, "Robustness"): fault-free FAR,
and mean / worst of the per-sequence figures of `summarise_scenario`. NumPy, not for jit.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from jaxtyping import ArrayLike

from .._labels import FAULT_CLASSES


def fault_free_far(alarms: ArrayLike, *, warmup: int = 0) -> dict[str, Any]:
    """Per-sample FAR of whole fault-free runs after the warm-up (no grace is needed).

    **Arguments:**

    - `alarms`: shape `(runs, N)`, the detector's alarm on fault-free runs of seeds no design
      choice used.
    - `warmup`: W, 0 <= W < N.

    **Returns:** `{"far": pooled FAR, "per_run": [FAR of each run], "worst": max, "n_runs",
    "n_scored"}` (plain floats).
    """
    a = np.asarray(alarms, dtype=bool)
    if a.ndim != 2:
        raise ValueError(f"alarms must have shape (runs, samples), got {a.shape}")
    if not isinstance(warmup, int | np.integer) or not 0 <= warmup < a.shape[1]:
        raise ValueError(f"warmup must be an integer in [0, {a.shape[1]}), got {warmup!r}")
    per_run = a[:, int(warmup):].mean(axis=1)
    return {"far": float(a[:, int(warmup):].mean()), "per_run": [float(v) for v in per_run],
            "worst": float(per_run.max()), "n_runs": int(a.shape[0]),
            "n_scored": int(a.shape[0] * (a.shape[1] - int(warmup)))}


def _stats(xs) -> dict[str, float | None]:
    v = np.array([np.nan if x is None else x for x in xs], dtype=float)
    if not np.isfinite(v).any():
        return {"mean": None, "worst": None}
    return {"mean": float(np.nanmean(v)), "worst": float(np.nanmax(v))}


def robustness_block(sequences: list[dict], no_grace: list[dict],
                     fault_free: list[float]) -> dict[str, Any]:
    """Mean and worst over realisations of the Table 4 sequence.

    **Arguments:**

    - `sequences`: `summarise_scenario` results (with isolation) at the configured grace,
      one per realisation (its own noise and throttle).
    - `no_grace`: the same sequences scored with grace 0.
    - `fault_free`: the fault-free FAR of each realisation's own fault-free run.

    **Returns:** a JSON-ready dict: FARs (mean / worst, both kinds and fault-free), FIA
    (mean / worst: worst = the lowest), and per fault the fraction of realisations where
    it was detected, isolated (the docs/scoring.md rule) and isolated by the plurality rule.
    """
    if not (len(sequences) == len(no_grace) == len(fault_free)) or not sequences:
        raise ValueError("sequences, no_grace and fault_free must be non-empty and of one "
                         f"length, got {len(sequences)}, {len(no_grace)}, {len(fault_free)}")
    fia = [s["isolation"]["fia"] for s in sequences]
    fv = np.array([np.nan if x is None else x for x in fia], dtype=float)
    faults = [n for n in FAULT_CLASSES[1:] if n in sequences[0]["detection"]["per_fault"]]
    per_fault = {}
    for n in faults:
        det = [s["detection"]["per_fault"][n]["detected"] for s in sequences]
        iso = [s["isolation"]["per_fault"][n]["isolated"] for s in sequences]
        plu = [s["isolation"]["per_fault"][n]["isolated_plurality"] for s in sequences]
        per_fault[n] = {"detected": float(np.mean(det)), "isolated": float(np.mean(iso)),
                        "isolated_plurality": float(np.mean(plu)),
                        "clear_s": _stats([s["detection"]["per_fault"][n]["clear_s"]
                                           for s in sequences])}
    return {
        "n_realisations": len(sequences),
        "far": _stats([s["detection"]["false_alarm_rate"] for s in sequences]),
        "far_no_grace": _stats([s["detection"]["false_alarm_rate"] for s in no_grace]),
        "far_fault_free": _stats(fault_free),
        "fia": {"mean": float(np.nanmean(fv)) if np.isfinite(fv).any() else None,
                "worst": float(np.nanmin(fv)) if np.isfinite(fv).any() else None},
        "all_detected": bool(all(v["detected"] == 1.0 for v in per_fault.values())),
        "all_isolated": bool(all(v["isolated"] == 1.0 for v in per_fault.values())),
        "per_fault": per_fault,
        "protocol": "each realisation: the Table 4 sequence with its own throttle and noise "
                    "seed, plus a fault-free run of its own seed; FAR at the configured "
                    "grace, with grace 0, and fault-free (whole run after the warm-up); "
                    "worst = largest FAR, lowest FIA",
    }


def pooled_isolation(sequences: list[dict]) -> dict[str, Any]:
    """FIA and per-fault detected / isolated fractions pooled over sequences of one kind
    (e.g. unseen magnitudes): FIA = Σ correct / Σ detected samples is not available from
    summaries, so the mean of the per-sequence FIA is reported (sequences of one length)."""
    fia = np.array([np.nan if s["isolation"]["fia"] is None else s["isolation"]["fia"]
                    for s in sequences], dtype=float)
    faults = [n for n in FAULT_CLASSES[1:] if n in sequences[0]["detection"]["per_fault"]]
    return {
        "n_sequences": len(sequences),
        "fia": float(np.nanmean(fia)) if np.isfinite(fia).any() else None,
        "per_fault": {n: {"detected": float(np.mean(
            [s["detection"]["per_fault"][n]["detected"] for s in sequences])),
            "isolated": float(np.mean(
                [s["isolation"]["per_fault"][n]["isolated"] for s in sequences]))}
            for n in faults},
    }
