"""The one place where the study gets its trained detector: the `reproduce` pipeline's
training (`fdi.train_detector`), reduced to what the comparisons read."""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class Trained:
    """What the comparisons need from a training run.

    - `detector` (`fdi.Detector`), `model` (its `fdi.NARXModel`), `params`
      (`mj.EngineParams`), `table` (`mj.FeedForwardTable`), `controller` (`mj.Controller`).
    - `U` (R, N, 2) inputs, `Y` (R, N, 4) measured and `Y_true` (R, N, 4) noise-free
      outputs, `labels` (R, N) true fault classes of the long runs.
    - `index`: run role ("train", "val", "test_model", "test:j") → row; `seeds`: role →
      the run's seed.
    - `warmup`, `grace` [samples]: the scoring rule's.
    - `selection`: what our model was chosen from, and on which seed.
    """

    detector: object
    model: object
    params: object
    table: object
    controller: object
    U: np.ndarray
    Y: np.ndarray
    Y_true: np.ndarray
    labels: np.ndarray
    index: dict
    seeds: dict
    warmup: int
    grace: int
    selection: dict


def train(quick: bool, seed: int, n_test: int) -> Trained:
    """Train the `reproduce` pipeline's detector (its quick configuration if `quick`) with
    `n_test` Table 4 sequences in the batch."""
    import fdi

    cfg = fdi.TrainConfig.quick() if quick else fdi.TrainConfig()
    tr = fdi.train_detector(cfg, seed, n_test=n_test)
    info = tr.model_info
    return Trained(
        detector=tr.detector, model=tr.model, params=tr.params, table=tr.table,
        controller=tr.controller, U=np.asarray(tr.U), Y=np.asarray(tr.Y),
        Y_true=np.asarray(tr.trajs.y_true), labels=np.asarray(tr.labels),
        index=dict(tr.role), seeds={r: int(tr.plan[i][1]) for r, i in tr.role.items()},
        warmup=int(cfg.warmup), grace=int(cfg.grace),
        selection={"n_candidates": len(info["candidates"]),
                   "candidates": info["candidates"], "chosen": {
                       "spec": info["spec"], "width_scale": info["width_scale"]},
                   "seeds": list(info["selection_seeds"]),
                   # the peers are scored on the first of the model's Table 5 test seeds
                   "test_seed": info["test_seeds"][0]})
