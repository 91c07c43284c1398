"""The whole detector as one pure function of a scenario's data (Fig. 18 of the paper):
independent model beside the engine → residuals (eq. 15) → low-pass filter (eq. 16)
and norm (eq. 17) → bands with an N-consecutive rule → classifier → isolation.

`diagnose` acts on one scenario and is `jit`/`vmap`-able, so a sweep runs simulation
and diagnosis for a whole chunk of scenarios in one compiled call.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from .._models._classifier import FaultClassifier, classify
from .._models._narx import NARXModel, predict_independent
from ._isolation import PAPER_ISOLATION_THRESHOLD, isolate
from ._residuals import compute_residuals
from ._thresholds import Thresholds, detect


class Detector(eqx.Module):
    """A trained detector.

    **Fields:**
    - `model`: the independent (free-run) `NARXModel` of the healthy engine.
    - `thresholds`: per-output bands on the filtered residuals.
    - `classifier`: the `FaultClassifier` (or `None`: detection only).
    - `mu`: the eq. 16 filter constant, in [0, 1), for residuals and classifier outputs.
    - `isolation_threshold`: in (0, 1) (paper: 0.1).
    - `n_consecutive`: samples a channel must stay outside its band to alarm (static).
    - `scaled`: residuals in the model's scaled units (eq. 14: each output divided by its
      training range, the paper's convention for thresholds), else raw units (static).
    """

    model: NARXModel
    thresholds: Thresholds
    classifier: FaultClassifier | None
    mu: Float[Array, ""] = eqx.field(converter=jnp.asarray)
    isolation_threshold: Float[Array, ""] = eqx.field(
        default=PAPER_ISOLATION_THRESHOLD, converter=jnp.asarray)
    n_consecutive: int = eqx.field(default=1, static=True)
    scaled: bool = eqx.field(default=True, static=True)

    def __check_init__(self):
        if self.thresholds.n_out != self.model.n_outputs:
            raise ValueError(f"thresholds have {self.thresholds.n_out} channels but the model "
                             f"has {self.model.n_outputs} outputs")
        if self.classifier is not None and self.classifier.n_channels != self.model.n_outputs:
            raise ValueError(f"the classifier takes {self.classifier.n_channels} residual "
                             f"channels but the model has {self.model.n_outputs} outputs")


class Diagnosis(eqx.Module):
    """Per-sample outputs of `diagnose` (N samples)."""

    y_hat: Float[Array, "N c"]  # independent-model prediction
    raw: Float[Array, "N c"]  # e = y − ŷ (eq. 15), scaled by the training ranges if `scaled`
    filtered: Float[Array, "N c"]  # eq. 16
    norm: Float[Array, " N"]  # ε (eq. 17)
    alarm: Bool[Array, " N"]  # any channel outside its band (N-consecutive rule)
    flags: Bool[Array, "N c"]  # per-channel alarms
    scores: Float[Array, "N k"]  # raw classifier outputs
    scores_filtered: Float[Array, "N k"]
    decision: Int[Array, " N"]  # isolated class per sample (0 = no_fault)


def diagnose(det: Detector, u: Float[Array, "N nu"], y: Float[Array, "N c"]) -> Diagnosis:
    """Run the detector on one scenario: inputs `u` (N, n_u) and measured outputs `y`
    (N, c) in the model's units. The independent model starts from the first `max_lag`
    measured outputs and then runs free."""
    if y.shape[-1] != det.model.n_outputs or u.shape[-1] != det.model.n_inputs:
        raise ValueError(f"the detector's model takes {det.model.n_inputs} inputs and "
                         f"{det.model.n_outputs} outputs; got u {u.shape}, y {y.shape}")
    y_hat = predict_independent(det.model, u, y)
    if det.scaled:
        sc = det.model.y_scaler
        res = compute_residuals(sc.transform(y), sc.transform(y_hat), mu=det.mu)
    else:
        res = compute_residuals(y, y_hat, mu=det.mu)
    d = detect(res.filtered, det.thresholds, det.n_consecutive)
    if det.classifier is None:
        scores = jnp.zeros((y.shape[0], 7), y.dtype)
        iso_f, decision = scores, jnp.zeros(y.shape[0], jnp.int32)
    else:
        scores = classify(det.classifier, res.raw)
        iso = isolate(scores, d.alarm, mu=det.mu, threshold=det.isolation_threshold)
        iso_f, decision = iso.filtered, iso.decision
    return Diagnosis(y_hat, res.raw, res.filtered, res.norm, d.alarm, d.flags, scores, iso_f,
                     decision)
