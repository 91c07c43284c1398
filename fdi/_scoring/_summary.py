"""`summarise_scenario`: the JSON-ready per-scenario summary (the `metrics.json` shape)."""

import math
from typing import Any

import jax
import numpy as np
from jaxtyping import ArrayLike

from .._labels import FAULT_CLASSES
from ._metrics import _check_labels, scenario_metrics

# ---------------------------------------------------------------- JSON-ready summary


def _num(x) -> float | None:
    x = float(x)
    return None if math.isnan(x) else x


def _mean_or_none(xs: list[float | None]) -> float | None:
    vals = [x for x in xs if x is not None]
    return float(np.mean(vals)) if vals else None


def summarise_scenario(
    alarm: ArrayLike,
    labels: ArrayLike,
    *,
    dt: float,
    warmup: int = 0,
    grace: int = 0,
    decision: ArrayLike | None = None,
    class_names: tuple[str, ...] = FAULT_CLASSES,
) -> dict[str, Any]:
    """A JSON-ready summary of one scenario, keyed by fault name (the `metrics.json` shape).

    Shape of the result (floats; None where undefined, e.g. the delay of a missed fault)::

        {"protocol": {"n_samples", "dt_s", "warmup_samples", "grace_samples", "rates",
                      "events"},
         "detection": {"true_detection_rate", "false_alarm_rate", "n_scored_faulty",
                       "n_scored_fault_free",
                       "per_fault": {NAME: {"detected", "delay_s", "tdr", "clear_s",
                                            "n_events",
                                            "events": [{"start_sample", "stop_sample",
                                                        "detected", "delay_s",
                                                        "clear_s"}]}}},
         "isolation": {"labels", "confusion", "accuracy", "fia",   # only with `decision`
                       "per_fault": {NAME: {"isolated", "isolated_plurality", "delay_s",
                                            "events": [...]}}}}

    `per_fault` holds the faults that occur in the scenario. With several events of one
    fault, "detected"/"isolated" mean every event was, and "delay_s" is the mean over the
    events where it is defined (each event is listed under "events").

    **Arguments:**

    - `alarm`, `labels`, `dt`, `warmup`, `grace`, `decision`: as for `scenario_metrics`.
    - `class_names`: the names of the classes, index order (default `FAULT_CLASSES`).

    **Returns:**

    A dict of plain Python values.
    """
    n_classes = len(class_names)
    labels_np = np.asarray(labels)
    lab = _check_labels(labels_np, n_classes)
    n_events = int(np.sum((labels_np != 0) & np.r_[True, labels_np[1:] != labels_np[:-1]]))
    m = scenario_metrics(
        alarm,
        lab,
        dt=dt,
        warmup=warmup,
        grace=grace,
        decision=decision,
        max_events=max(n_events, 1),
        n_classes=n_classes,
    )
    m = jax.tree.map(np.asarray, m)
    ev = m.events
    per_event = []
    for i in range(n_events):
        per_event.append(
            {
                "fault": class_names[int(ev.events.label[i])],
                "start_sample": int(ev.events.start[i]),
                "stop_sample": int(ev.events.stop[i]),
                "detected": bool(ev.detected[i]),
                "detection_delay_s": _num(ev.detection_delay[i]),
                "isolated": bool(ev.isolated[i]),
                "isolated_plurality": bool(ev.isolated_plurality[i]),
                "isolation_delay_s": _num(ev.isolation_delay[i]),
                "clear_s": _num(ev.clear_time[i]),
            }
        )
    det_pf: dict[str, Any] = {}
    iso_pf: dict[str, Any] = {}
    for c in range(1, n_classes):
        name = class_names[c]
        mine = [e for e in per_event if e["fault"] == name]
        if not mine:
            continue
        det_pf[name] = {
            "detected": all(e["detected"] for e in mine),
            "delay_s": _mean_or_none([e["detection_delay_s"] for e in mine]),
            "tdr": _num(m.tdr_per_class[c]),
            "clear_s": (None if any(e["clear_s"] is None for e in mine)
                        else _mean_or_none([e["clear_s"] for e in mine])),
            "n_events": len(mine),
            "events": [
                {
                    "start_sample": e["start_sample"],
                    "stop_sample": e["stop_sample"],
                    "detected": e["detected"],
                    "delay_s": e["detection_delay_s"],
                    "clear_s": e["clear_s"],
                }
                for e in mine
            ],
        }
        iso_pf[name] = {
            "isolated": all(e["isolated"] for e in mine),
            "isolated_plurality": all(e["isolated_plurality"] for e in mine),
            "delay_s": _mean_or_none([e["isolation_delay_s"] for e in mine]),
            "events": [
                {
                    "start_sample": e["start_sample"],
                    "stop_sample": e["stop_sample"],
                    "isolated": e["isolated"],
                    "isolated_plurality": e["isolated_plurality"],
                    "delay_s": e["isolation_delay_s"],
                }
                for e in mine
            ],
        }
    out: dict[str, Any] = {
        "protocol": {
            "n_samples": int(labels_np.shape[0]),
            "dt_s": float(dt),
            "warmup_samples": int(warmup),
            "grace_samples": int(grace),
            "rates": "per sample; TDR over scored faulty samples, FAR over scored fault-free "
            "samples (not in the warm-up, not in a grace window after a fault)",
            "events": "per event: detected = an alarm in [k_on, k_off + grace) (clipped at "
            "the next event), delay = first alarm - k_on; clear_s = time from k_off until "
            "the alarm stays off for the rest of the grace window (None: not cleared within "
            "it); isolated = more than half of the samples from the first alarm to k_off "
            "decided as the true class; isolated_plurality (older, looser rule) = the true "
            "class is the unique most frequent decision over the alarmed samples of "
            "[k_on, k_off); FIA = isolation accuracy = fraction of detected (alarmed) "
            "scored faulty samples decided as the true class; isolation delay = first "
            "sample from which the decision stays the true class to k_off - 1",
        },
        "detection": {
            "true_detection_rate": _num(m.tdr),
            "false_alarm_rate": _num(m.far),
            "n_scored_faulty": int(m.counts.n_faulty),
            "n_scored_fault_free": int(m.counts.n_fault_free),
            "per_fault": det_pf,
        },
    }
    if decision is not None:
        out["isolation"] = {
            "labels": list(class_names),
            "confusion": [[_num(v) for v in row] for row in m.confusion],
            "accuracy": _num(m.isolation_accuracy),
            "fia": _num(m.isolation_accuracy),
            "per_fault": iso_pf,
        }
    return out
