"""The scenarios of detector training and evaluation, and their closed-loop runs.

A plan is a list of `(role, seed, faults, prbs_amplitude)`: long runs (model training,
validation and test seeds, band-shape runs, then the evaluation sequences) and short runs
(conformal calibration, hold-out, the classifier's training and validation runs).
"""

from __future__ import annotations

import jax
import numpy as np

import mvem_jax as mj

from .._models._regressors import RegressorSpec
from .._scenarios import make_batch, run_scenarios_batched, single_fault, table4_faults
from .._seeds import seed_roles
from ._config import TRAIN_FACTORS, UNSEEN, UNSEEN_SHIFT, TrainConfig


def model_spec(name: str):
    """A model candidate's lags by name (`"i12_o12"`: input and output lags 1-2)."""
    if name == "i12_o12":
        return RegressorSpec((1, 2), (1, 2))
    return name


def scenario_plans(cfg: TrainConfig, seed: int, n_test: int):
    """The scenarios of the two batches: `(long_plan, short_plan)`, every seed from its
    role's range of the seed registry (`fdi.seed_roles(seed)`, the `reproduce` study)."""
    sr = seed_roles(seed)
    healthy = mj.no_faults()
    long_plan = [("train", sr["model_training"][0], healthy, cfg.prbs_amplitude),
                 ("val", sr["model_selection"][0], healthy, cfg.prbs_amplitude)]
    long_plan += [("test_model" + (f":{j}" if j else ""), sr["model_test"][j], healthy,
                   cfg.prbs_amplitude) for j in range(cfg.n_model_test)]
    long_plan += [(f"shape:{j}", sr["band_shape"][j], healthy, 0.0) for j in range(cfg.n_shape)]
    long_plan += [(f"test:{j}", sr["table4"][j], table4_faults(cfg.dt), 0.0)
                  for j in range(n_test)]
    long_plan += [(f"ff:{j}", sr["fault_free"][j], healthy, 0.0) for j in range(n_test)]
    for i, (kind, f) in enumerate(UNSEEN.items()):
        mags = {n: (m * f if (f > 0 or n != "air_leak") else m)
                for n, m in mj.PAPER_MAGNITUDES.items()}
        for j in range(cfg.unseen_seeds):
            long_plan.append((f"unseen:{kind}:{j}", sr["unseen"][10 * i + j],
                              table4_faults(cfg.dt, mags, onset_shift=UNSEEN_SHIFT), 0.0))
    short_plan = [(f"cal:{i}", sr["band_calibration"][i], healthy, 0.0)
                  for i in range(cfg.n_calibration)]
    short_plan += [(f"hold:{i}", sr["holdout"][i], healthy, 0.0)
                   for i in range(cfg.n_holdout)]
    for split, role in (("cls_train", "classifier_training"),
                        ("cls_val", "classifier_validation")):
        k = 0
        for j in range(cfg.classifier_no_fault_runs):
            short_plan.append((f"{split}:no_fault:0:{j}", sr[role][k], healthy, 0.0))
            k += 1
        for n in mj.FAULT_NAMES:
            for f in (*TRAIN_FACTORS, 1.0):
                if n == "air_leak" and f < 0:
                    continue
                short_plan.append((f"{split}:{n}:{f}:0", sr[role][k],
                                   single_fault(n, cfg.classifier_onset, cfg.dt,
                                                mj.PAPER_MAGNITUDES[n] * f), 0.0))
                k += 1
    return long_plan, short_plan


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
