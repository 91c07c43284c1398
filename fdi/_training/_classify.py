"""The fault classifier of the detector: the paper's fixed-magnitude one and the
multi-magnitude variants, each with its hidden units chosen on validation runs; the variant
with the best validation accuracy is kept."""

from __future__ import annotations

import jax
import numpy as np

from .._detection._isolation import isolate
from .._detection._rejection import rejection_threshold
from .._detection._thresholds import detect
from .._models._classifier import classify, select_hidden
from ._config import TRAIN_FACTORS, TrainConfig


def _classifier_data(srole: dict, raw_short, labels_short, split: str, paper_only: bool,
                     warmup: int):
    x, y = [], []
    for r, i in srole.items():
        parts = r.split(":")
        if parts[0] != split or (paper_only and parts[1] != "no_fault"
                                 and float(parts[2]) != 1.0):
            continue
        if not paper_only and parts[1] != "no_fault" and float(parts[2]) == 1.0:
            continue  # the paper's magnitude stays unseen by the multi-magnitude ones
        x.append(raw_short[i, warmup:])
        y.append(labels_short[i, warmup:])
    return np.concatenate(x), np.concatenate(y)


def fit_classifiers(cfg: TrainConfig, srole: dict, raw_short, labels_short, key_seed: int):
    """`(classifiers, comparison, chosen)`: every variant by name, their record, and the
    name of the one with the best validation accuracy; `key_seed` seeds the centres."""
    W = cfg.warmup
    k_cls = jax.random.key(key_seed)
    val_xy = _classifier_data(srole, raw_short, labels_short, "cls_val", False, W)
    classifiers, comparison = {}, {}
    for name, feats, paper_only in (("paper (fixed magnitude, raw)", "raw", True),
                                    *((f"multi-magnitude, {f}", f, False)
                                      for f in cfg.classifier_features)):
        train_xy = _classifier_data(srole, raw_short, labels_short, "cls_train", paper_only, W)
        clf, h, sc = select_hidden(train_xy, val_xy, cfg.classifier_hidden, key=k_cls,
                                   n_init=cfg.kmeans_restarts, features=feats)
        classifiers[name] = clf
        comparison[name] = {"features": feats, "hidden": h,
                            "validation_accuracy": {str(k): v for k, v in sc.items()},
                            "training": "Table 3 magnitudes only" if paper_only else
                                        "magnitude factors " + ", ".join(
                                            f"{f:+g}" for f in TRAIN_FACTORS)}
    chosen = max(comparison, key=lambda n: max(comparison[n]["validation_accuracy"].values()))
    return classifiers, comparison, chosen


def fit_rejection(cfg: TrainConfig, detector, srole: dict, raw_short, filtered_short,
                  labels_short) -> float:
    """The `unknown` rule's threshold: the `cfg.unknown_share` quantile of the fit
    (`fdi.class_fit`) over the alarmed faulty samples of the classifier-choice
    (validation) runs, under the trained detector's bands and chosen classifier."""
    idx = [i for r, i in srole.items() if r.startswith("cls_val:")]
    W = cfg.warmup

    def one(e, f):
        a = detect(f, detector.thresholds, detector.n_consecutive).alarm
        iso = isolate(classify(detector.classifier, e), a, mu=detector.mu,
                      threshold=detector.isolation_threshold)
        return a, iso.filtered

    a, sf = jax.jit(jax.vmap(one))(jax.numpy.asarray(raw_short[idx]),
                                   jax.numpy.asarray(filtered_short[idx]))
    a, lab = np.asarray(a)[:, W:], np.asarray(labels_short)[idx, W:]
    if not np.any(a & (lab != 0)):  # no alarm on a fault (bands too wide): no rejection
        return float("nan")
    return rejection_threshold(np.asarray(sf)[:, W:], a, lab, share=cfg.unknown_share)
