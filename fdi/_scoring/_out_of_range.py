"""Scores of faults outside everything trained: detection, isolation and `unknown` share
per episode, where an episode may hold several faults at once or an intermittent fault.

An *episode* is a maximal stretch of samples with a fault in force, stretches closer than
the grace window merged (the on-phases of an intermittent fault are one episode). Per set
of runs of one kind:

- `detection_probability`: the share of episodes with an alarm in [start, stop + grace)
  (clipped at the next episode);
- `mean_delay_s`: the mean time from an episode's start to its first alarm (detected ones);
- `fia`: over the scored samples with a fault in force and an alarm, the share decided as
  one of the faults in force (either fault of a pair counts);
- `unknown_share`: over the same samples, the share decided `unknown`;
- `far`: false alarms over the scored fault-free samples (after the warm-up, outside the
  grace window after each episode);
- `detected_per_fault`: per fault kind, the share of the episodes it is in that are
  detected.
"""

from __future__ import annotations

import numpy as np
from jaxtyping import ArrayLike

import mvem_jax as mj

from .._detection._rejection import UNKNOWN

FAULT_NAMES = mj.FAULT_NAMES


def episodes(in_force: np.ndarray, grace: int) -> list[tuple[int, int]]:
    """`[(start, stop), ...]` of one run's `(N,)` any-fault-in-force mask, stretches less
    than `grace` samples apart merged."""
    on = np.asarray(in_force, bool)
    edges = np.diff(np.r_[0, on.astype(int), 0])
    runs = list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)))
    merged: list[list[int]] = []
    for a, b in runs:
        if merged and a - merged[-1][1] < grace:
            merged[-1][1] = b
        else:
            merged.append([int(a), int(b)])
    return [(a, b) for a, b in merged]


def score_out_of_range(alarm: ArrayLike, decision: ArrayLike, in_force: ArrayLike, *,
                       dt: float, warmup: int = 0, grace: int = 0) -> dict:
    """Detection, FIA and `unknown` share of a set of runs (module docstring).

    **Arguments:**
    - `alarm`: `(R, N)` alarms; `decision`: `(R, N)` decided classes (0 = no fault,
      1 + i = `FAULT_NAMES[i]`, `UNKNOWN` = -1).
    - `in_force`: `(R, N, 6)` bool, the faults in force per sample (`FaultSet.in_force`).
    - `dt` [s]; `warmup`, `grace`: samples (as in `summarise_scenario`).

    **Returns:** a dict of plain Python values (None where undefined).
    """
    alarm = np.asarray(alarm, bool)
    decision = np.asarray(decision)
    in_force = np.asarray(in_force, bool)
    if alarm.ndim != 2 or decision.shape != alarm.shape or in_force.shape[:2] != alarm.shape:
        raise ValueError(f"alarm {alarm.shape} and decision {decision.shape} must be (R, N) "
                         f"and in_force {in_force.shape} (R, N, 6)")
    n_ep = n_det = 0
    per_fault: dict[str, list[bool]] = {}
    delays, correct, unknown, scored, fa, ff = [], 0, 0, 0, 0, 0
    for r in range(alarm.shape[0]):
        eps = episodes(in_force[r].any(-1), grace)
        faulty = in_force[r].any(-1)
        quiet = np.ones(alarm.shape[1], bool)  # fault-free and outside grace
        for i, (a, b) in enumerate(eps):
            nxt = eps[i + 1][0] if i + 1 < len(eps) else alarm.shape[1]
            hit = np.flatnonzero(alarm[r, a:min(b + grace, nxt)])
            n_ep += 1
            for i_f in np.flatnonzero(in_force[r, a:b].any(0)):
                per_fault.setdefault(FAULT_NAMES[i_f], []).append(bool(hit.size))
            if hit.size:
                n_det += 1
                delays.append(float(hit[0]) * dt)
            quiet[a:min(b + grace, alarm.shape[1])] = False
        quiet[:warmup] = False
        fa += int(np.sum(alarm[r] & quiet))
        ff += int(np.sum(quiet))
        sel = faulty & alarm[r]
        sel[:warmup] = False
        d = decision[r, sel]
        truth = in_force[r, sel]  # (n, 6)
        ok = np.array([1 <= c <= truth.shape[1] and truth[j, c - 1] for j, c in enumerate(d)],
                      bool)
        correct += int(ok.sum())
        unknown += int(np.sum(d == UNKNOWN))
        scored += int(d.size)
    return {
        "n_runs": int(alarm.shape[0]),
        "n_episodes": n_ep,
        "detection_probability": n_det / n_ep if n_ep else None,
        "mean_delay_s": float(np.mean(delays)) if delays else None,
        "fia": correct / scored if scored else None,
        "unknown_share": unknown / scored if scored else None,
        "n_scored_alarmed_faulty": scored,
        "far": fa / ff if ff else None,
        "detected_per_fault": {k: float(np.mean(v)) for k, v in per_fault.items()},
    }
