"""The scenarios of detector training and evaluation, and their closed-loop runs.

A plan is a list of `(role, seed, faults, prbs_amplitude)`: long runs (model training,
validation and test seeds, band-shape runs, then the evaluation sequences), short runs
(the classifier's training and validation runs) and calibration runs (conformal
calibration and hold-out, `calibration_samples` long).
"""

from __future__ import annotations

import jax
import numpy as np

import mvem_jax as mj

from .._models._regressors import RegressorSpec
from .._scenarios import make_batch, run_scenarios_batched, single_fault, table4_faults
from ._config import TRAIN_FACTORS, UNSEEN, UNSEEN_SHIFT, TrainConfig


def model_spec(name: str):
    """A model candidate's lags by name (`"i12_o12"`: input and output lags 1-2)."""
    if name == "i12_o12":
        return RegressorSpec((1, 2), (1, 2))
    return name


def scenario_plans(cfg: TrainConfig, base: int, n_test: int):
    """The scenarios of the two batches: `(long_plan, short_plan)`."""
    healthy = mj.no_faults()
    long_plan = [("train", base + 1, healthy, cfg.prbs_amplitude),
                 ("val", base + 2, healthy, cfg.prbs_amplitude),
                 ("test_model", base + 3, healthy, cfg.prbs_amplitude)]
    long_plan += [(f"shape:{j}", base + 30 + j, healthy, 0.0) for j in range(cfg.n_shape)]
    long_plan += [(f"test:{j}", base + 100 + j, table4_faults(cfg.dt), 0.0)
                  for j in range(n_test)]
    long_plan += [(f"ff:{j}", base + 200 + j, healthy, 0.0) for j in range(n_test)]
    for i, (kind, f) in enumerate(UNSEEN.items()):
        mags = {n: (m * f if (f > 0 or n != "air_leak") else m)
                for n, m in mj.PAPER_MAGNITUDES.items()}
        for j in range(cfg.unseen_seeds):
            long_plan.append((f"unseen:{kind}:{j}", base + 300 + 10 * i + j,
                              table4_faults(cfg.dt, mags, onset_shift=UNSEEN_SHIFT), 0.0))
    short_plan = []
    for split, off in (("cls_train", 40_000), ("cls_val", 50_000)):
        k = 0
        for j in range(cfg.classifier_no_fault_runs):
            short_plan.append((f"{split}:no_fault:0:{j}", base + off + k, healthy, 0.0))
            k += 1
        for n in mj.FAULT_NAMES:
            for f in (*TRAIN_FACTORS, 1.0):
                if n == "air_leak" and f < 0:
                    continue
                short_plan.append((f"{split}:{n}:{f}:0", base + off + k,
                                   single_fault(n, cfg.classifier_onset, cfg.dt,
                                                mj.PAPER_MAGNITUDES[n] * f), 0.0))
                k += 1
    return long_plan, short_plan


def calibration_plan(cfg: TrainConfig, base: int):
    """The fault-free runs of the band calibration and of its hold-out check."""
    healthy = mj.no_faults()
    return ([(f"cal:{i}", base + 10_000 + i, healthy, 0.0) for i in range(cfg.n_calibration)]
            + [(f"hold:{i}", base + 20_000 + i, healthy, 0.0) for i in range(cfg.n_holdout)])


def simulate_plan(params, controller, plan, n_samples: int, cfg: TrainConfig):
    """The closed-loop runs of a plan on the batched kernel; a `RuntimeError` naming the
    scenarios whose simulation failed."""
    batch = make_batch([p[1] for p in plan], [p[2] for p in plan], [p[3] for p in plan],
                       cfg.noise)
    trajs = run_scenarios_batched(params, controller, batch, n_samples=n_samples, dt=cfg.dt,
                                  noise=cfg.noise)
    jax.block_until_ready(trajs.y_meas)
    ok = np.asarray(trajs.ok)
    if not ok.all():
        bad = [plan[i][0] for i in np.flatnonzero(~ok)]
        raise RuntimeError(f"closed-loop simulation failed for scenarios {bad}")
    return trajs
