"""Online adaptation of the detector to the engine it watches, frozen while an alarm is up.

A detector trained on the nominal engine sees an offset on every other engine of a fleet
(parameter dispersion) or on a plant whose structure differs (adiabatic manifold, no
transport delays): its fault-free residuals leave the bands and the false-alarm rate rises.
`diagnose_adaptive` corrects the independent model's prediction on each engine, online,
during fault-free operation:

    ŷ_c(k) = ŷ(k) + Θ(k−1)ᵀ z(k)     (scaled outputs, eq. 14)

with z(k) the free run's own output-layer regressor (`features="output_layer"`: the hidden
activations φ of the free-run regressor, the linear-tail regressor if the model has one,
and 1) or z = 1 (`features="offset"`: a per-channel output offset). Θ is fitted by
recursive least squares with forgetting factor λ on the a-priori residual
r(k) = y_s(k) − ŷ_s(k) − Θ(k−1)ᵀ z(k), which is also the residual the bands see
(eqs. 15-17 and the N-consecutive rule run inside the same `lax.scan`). The correction is
*not* fed back into the free run, so the free run stays the trained model's and the
adaptation cannot destabilise it.

**The freeze.** Θ and P do not change on a sample where an alarm is up, where any channel
is outside its band (a pending alarm, before the N-consecutive rule fires), or within
`hold_off` samples after the last alarm sample, so a fault is not learned away while it
is being reported. During the first `learn` samples (commissioning: the engine is assumed
healthy) the update always runs and no alarm is raised.

**Why this choice.** A fleet member's mismatch is not a
constant: a larger manifold or another volumetric efficiency shifts each output by an
amount that depends on the operating point, which the RAS throttle keeps moving. An offset
alone cannot follow that; the output-layer regressor is the basis the trained model
already uses to describe the operating point, so a correction linear in it can. The
forgetting factor trades tracking against a slowly growing fault: with a memory shorter
than a ramp's rise (λ = 0.99, ~100 samples) the correction follows the ramp and hides it;
with a longer one (λ = 0.999, ~1000 samples) it does not. Hence the defaults: output
layer, λ = 0.999; `docs/howto/robustness.md` has the development-fleet figures that chose
them and the command that makes them.

`diagnose_adaptive` acts on one scenario and is `jit`/`vmap`-able; batches are `vmap`.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .._checks import check_nonneg_int as _check_nonneg_int
from .._checks import check_range as _check_range
from .._detection._detector import Detector
from .._detection._isolation import isolate
from .._models._classifier import classify
from .._models._regressors import input_regressors, output_regressors_from_history

FEATURES = ("output_layer", "offset")


class Adaptation(eqx.Module):
    """Settings of the online adaptation.

    **Fields:**
    - `forgetting`: RLS forgetting factor λ in (0, 1] (memory ≈ 1/(1 − λ) samples;
      1 = no forgetting).
    - `hold_off`: samples after the last alarm sample during which the update stays frozen
      (integer ≥ 0).
    - `learn`: commissioning samples at the start of the run (integer ≥ 0): the update
      runs whatever the residual and no alarm is raised.
    - `p0`: P(0) = p0·I, the initial covariance in (scaled output / feature)² units, > 0
      (a small p0 is a strong pull towards Θ = 0, the trained model unchanged).
    - `features`: `"output_layer"` or `"offset"` (module docstring); static.
    """

    forgetting: Float[Array, ""] = eqx.field(default=0.999, converter=jnp.asarray)
    hold_off: Int[Array, ""] = eqx.field(default=50, converter=jnp.asarray)
    learn: Int[Array, ""] = eqx.field(default=300, converter=jnp.asarray)
    p0: Float[Array, ""] = eqx.field(default=10.0, converter=jnp.asarray)
    features: str = eqx.field(default="output_layer", static=True)

    def __check_init__(self):
        if self.features not in FEATURES:
            raise ValueError(f"features must be one of {FEATURES}, got {self.features!r}")

    def checked(self) -> Adaptation:
        """These settings with their ranges checked: a ValueError for concrete values, an
        `eqx.error_if` for traced ones. Use the result."""
        lam = _check_range("forgetting", self.forgetting, 0.0, 1.0, low_closed=False,
                           high_closed=True)
        p0 = _check_range("p0", self.p0, 0.0, np.inf, low_closed=False, high_closed=False)
        hold = _check_nonneg_int("hold_off", self.hold_off)
        learn = _check_nonneg_int("learn", self.learn)
        return Adaptation(lam, hold, learn, p0, self.features)


class AdaptState(eqx.Module):
    """The adaptation's carry at one sample (F features, c channels)."""

    theta: Float[Array, "F c"]  # correction weights (scaled output per feature)
    P: Float[Array, "F F"]  # RLS covariance
    filtered: Float[Array, " c"]  # eq. 16 filter state
    run: Int[Array, " c"]  # samples each channel has been outside its band
    hold: Int[Array, ""]  # hold-off samples left


class AdaptiveDiagnosis(eqx.Module):
    """Per-sample outputs of `diagnose_adaptive` (N samples), as `Diagnosis` plus the
    adaptation's trace."""

    y_hat: Float[Array, "N c"]  # corrected prediction, original units
    raw: Float[Array, "N c"]  # a-priori residual r(k); scaled units if `det.scaled`
    filtered: Float[Array, "N c"]
    norm: Float[Array, " N"]
    alarm: Bool[Array, " N"]
    flags: Bool[Array, "N c"]
    frozen: Bool[Array, " N"]  # True where Θ and P were not updated at sample k
    scores_filtered: Float[Array, "N k"]
    decision: Int[Array, " N"]
    theta: Float[Array, "N F c"] | None  # Θ(k) after sample k (only with record_theta)
    final: AdaptState  # the carry after the last sample


def free_run_features(det: Detector, u: Float[Array, "N nu"], y: Float[Array, "N c"],
                      features: str = "output_layer"):
    """The independent model's free run and its output-layer regressor per sample.

    **Returns:** `(y_hat, z)`: ŷ (N, c) in original units (the first `max_lag` rows are the
    measured ones, as `predict_independent` gives) and z (N, F), the regressor the
    correction is linear in (zeros on the first `max_lag` rows, which have no prediction).
    """
    if features not in FEATURES:
        raise ValueError(f"features must be one of {FEATURES}, got {features!r}")
    model = det.model
    if y.shape[-1] != model.n_outputs or u.shape[-1] != model.n_inputs:
        raise ValueError(f"the detector's model takes {model.n_inputs} inputs and "
                         f"{model.n_outputs} outputs; got u {u.shape}, y {y.shape}")
    if u.ndim != 2 or y.shape[0] != u.shape[0] or u.shape[0] <= model.max_lag:
        raise ValueError(f"u (N, n_u) and y (N, c) need one N > max_lag = {model.max_lag}; "
                         f"got u {u.shape}, y {y.shape}")
    spec, net, L = model.spec, model.net.checked(), model.max_lag
    dtype = net.weights.dtype
    u_s = model.u_scaler.transform(u.astype(dtype))
    y0_s = model.y_scaler.transform(y[:L].astype(dtype))
    history = y0_s[::-1][: spec.max_output_lag]

    def step(history, u_row):
        x = jnp.concatenate([u_row, output_regressors_from_history(spec, history)])
        y_hat = net._apply(x)
        z = (net.features(x, with_bias=True) if features == "output_layer"
             else jnp.ones((1,), dtype))
        return jnp.concatenate([y_hat[None], history[:-1]], axis=0), (y_hat, z)

    _, (y_hat_s, z) = jax.lax.scan(step, history, input_regressors(spec, u_s))
    y_hat = jnp.concatenate([y[:L].astype(dtype), model.y_scaler.inverse(y_hat_s)], axis=0)
    z = jnp.concatenate([jnp.zeros((L, z.shape[1]), dtype), z], axis=0)
    return y_hat, z


def adapt_scan(e0: Float[Array, "N c"], z: Float[Array, "N F"], valid: Bool[Array, " N"],
               lower: Float[Array, " c"], upper: Float[Array, " c"], mu, n_consecutive: int,
               adaptation: Adaptation, *, record_theta: bool = False):
    """The adaptation loop on precomputed residuals (the part `diagnose_adaptive` shares
    with any model): e0 = y − ŷ before correction, z the regressor, `valid` the samples
    with a prediction. Returns `(final_state, (r, e_f, flags, alarm, frozen, theta))`."""
    ad = adaptation.checked()
    n, c = e0.shape
    F = z.shape[1]
    dtype = e0.dtype
    lam = jnp.asarray(ad.forgetting, dtype)
    state0 = AdaptState(jnp.zeros((F, c), dtype), ad.p0.astype(dtype) * jnp.eye(F, dtype=dtype),
                        jnp.zeros(c, dtype), jnp.zeros(c, jnp.int32), jnp.zeros((), jnp.int32))

    def step(s: AdaptState, xs):
        k, e0_k, z_k, ok = xs
        r = jnp.where(ok, e0_k - s.theta.T @ z_k, 0.0)  # a-priori residual
        ef = mu * s.filtered + (1.0 - mu) * r
        outside = (ef < lower) | (ef > upper)
        run = jnp.where(outside, s.run + 1, 0)
        learning = k < ad.learn
        flags = (run >= n_consecutive) & ~learning
        alarm = jnp.any(flags)
        frozen = ~ok | (~learning & (alarm | jnp.any(outside) | (s.hold > 0)))
        Pz = s.P @ z_k
        g = Pz / (lam + z_k @ Pz)
        theta_new = s.theta + jnp.outer(g, r)
        P_new = (s.P - jnp.outer(g, Pz)) / lam
        P_new = 0.5 * (P_new + P_new.T)
        theta = jnp.where(frozen, s.theta, theta_new)
        P = jnp.where(frozen, s.P, P_new)
        hold = jnp.where(alarm, ad.hold_off.astype(jnp.int32), jnp.maximum(s.hold - 1, 0))
        out = (r, ef, flags, alarm, frozen, theta if record_theta else None)
        return AdaptState(theta, P, ef, run, hold), out

    return jax.lax.scan(step, state0, (jnp.arange(n), e0, z, valid))


def diagnose_adaptive(det: Detector, adaptation: Adaptation, u: Float[Array, "N nu"],
                      y: Float[Array, "N c"], *, record_theta: bool = False
                      ) -> AdaptiveDiagnosis:
    """Run the detector on one scenario with the online adaptation (module docstring).

    **Arguments:**

    - `det`: a trained `Detector` (its filter constant, bands, N-consecutive rule,
      classifier and isolation threshold are used as they are).
    - `adaptation`: an `Adaptation` (forgetting in (0, 1], hold-off ≥ 0, learn ≥ 0, p0 > 0).
    - `u` (N, n_u), `y` (N, c): inputs and measured outputs in the model's units.
    - `record_theta`: keep Θ(k) of every sample (N·F·c numbers; for tests and figures).

    **Returns:** an `AdaptiveDiagnosis`. `jit`- and `vmap`-able; with `adaptation.learn`
    ≥ N and λ = 1, p0 → 0 it is `diagnose` (no correction).
    """
    if not isinstance(adaptation, Adaptation):
        raise TypeError(f"adaptation must be an Adaptation, got {type(adaptation).__name__}")
    adaptation = adaptation.checked()  # before any tracing: a ValueError names the field
    y_hat, z = free_run_features(det, u, y, adaptation.features)
    sc = det.model.y_scaler
    dtype = y_hat.dtype
    y = y.astype(dtype)
    e0 = sc.transform(y) - sc.transform(y_hat) if det.scaled else y - y_hat
    valid = jnp.arange(y.shape[0]) >= det.model.max_lag
    final, (r, ef, flags, alarm, frozen, theta) = adapt_scan(
        e0, z, valid, det.thresholds.lower, det.thresholds.upper, det.mu, det.n_consecutive,
        adaptation, record_theta=record_theta)
    y_c = y - (r * sc.span if det.scaled else r)  # ŷ_c = y − r, original units
    y_c = jnp.where(valid[:, None], y_c, y)
    norm = jnp.sqrt(jnp.sum(ef**2, axis=-1))
    if det.classifier is None:
        iso_f = jnp.zeros((y.shape[0], 7), dtype)
        decision = jnp.zeros(y.shape[0], jnp.int32)
    else:
        iso = isolate(classify(det.classifier, r), alarm, mu=det.mu,
                      threshold=det.isolation_threshold)
        iso_f, decision = iso.filtered, iso.decision
    return AdaptiveDiagnosis(y_c, r, ef, norm, alarm, flags, frozen, iso_f, decision, theta,
                             final)
