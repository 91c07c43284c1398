"""NARX RBF models of a dynamic system (paper section 4.1): the dependent (one-step,
series-parallel) and independent (free-run, parallel) predictors, and RLS training.

Everything inside the model runs in scaled units: inputs and outputs are mapped to [0, 1]
by the training data's min/max (eq. 14) before the regressor is formed, so the regressor
is scaled too; predictions are mapped back to original units on the way out.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from ._kmeans import kmeans, p_nearest_widths
from ._rbf import RBFNetwork, rbf_from_centres
from ._regressors import (
    RegressorSpec,
    as_spec,
    build_regressors,
    input_regressors,
    output_regressors_from_history,
)
from ._rls import fit_rls
from ._scaling import MinMaxScaler, _as_2d, _check_finite, fit_scaler


class NARXModel(eqx.Module):
    """An RBF network on NARX regressors, with the scalers of its training data.

    Use [`predict_dependent`][] (one step ahead, needs the measured outputs) or
    [`predict_independent`][] (free run, needs only the inputs and the first `max_lag`
    outputs). Build one with [`fit_narx_rls`][] or [`init_narx`][].
    """

    net: RBFNetwork
    """The RBF network, acting on scaled regressors and giving scaled outputs."""
    u_scaler: MinMaxScaler
    """Scaling of the inputs (training min/max per input channel)."""
    y_scaler: MinMaxScaler
    """Scaling of the outputs (training min/max per output channel)."""
    spec: RegressorSpec = eqx.field(static=True)
    """The lags forming the regressor."""

    def __check_init__(self):
        n_reg = self.spec.n_regressors(self.n_inputs, self.n_outputs)
        if self.net.n_inputs != n_reg:
            raise ValueError(
                f"`net` takes {self.net.n_inputs} inputs but the regressor spec gives "
                f"{n_reg} for {self.n_inputs} inputs and {self.n_outputs} outputs."
            )
        if self.net.n_outputs != self.n_outputs:
            raise ValueError(
                f"`net` has {self.net.n_outputs} outputs; `y_scaler` has {self.n_outputs}."
            )

    @property
    def n_inputs(self) -> int:
        return self.u_scaler.lo.shape[0]

    @property
    def n_outputs(self) -> int:
        return self.y_scaler.lo.shape[0]

    @property
    def max_lag(self) -> int:
        """Initial outputs a free run needs, and leading samples without a prediction."""
        return self.spec.max_lag


# ---------------------------------------------------------------------------------------
# scaled-space kernels (shared with gradient training)
# ---------------------------------------------------------------------------------------


# Jitted so that eager (un-jitted) calls reuse one compiled executable per shape instead
# of re-tracing the scan every call; nested inside a user's jit it is simply inlined.
@eqx.filter_jit
def _one_step_scaled(net: RBFNetwork, spec: RegressorSpec, u_s: Array, y_s: Array) -> Array:
    """Scaled one-step predictions for k = max_lag..N−1, shape (N − max_lag, n_y)."""
    x, _ = build_regressors(spec, u_s, y_s)
    return jax.vmap(net.checked()._apply)(x)


@eqx.filter_jit
def _free_run_scaled(
    net: RBFNetwork,
    spec: RegressorSpec,
    u_s: Array,
    y0_s: Array,
    *,
    checkpoint: bool = False,
) -> Array:
    """Scaled free-run predictions for k = max_lag..N−1, shape (N − max_lag, n_y).

    `u_s`: (N, n_u) scaled inputs; `y0_s`: (max_lag, n_y) scaled initial outputs
    y(0..max_lag−1). `checkpoint` rematerialises each step in the backward pass, so a
    gradient stores one small carry per sample rather than the step's intermediates.
    """
    net = net.checked()
    u_reg = input_regressors(spec, u_s)  # known in advance: only the outputs are fed back
    lag = spec.max_output_lag
    # history[j] = y(k−1−j) at the first predicted sample k = max_lag.
    history = y0_s[::-1][:lag]

    def step(history, u_row):
        x = jnp.concatenate([u_row, output_regressors_from_history(spec, history)])
        y_hat = net._apply(x)
        return jnp.concatenate([y_hat[None], history[:-1]], axis=0), y_hat

    if checkpoint:
        step = jax.checkpoint(step)
    _, y_hat = jax.lax.scan(step, history, u_reg)
    return y_hat


def _check_io(model: NARXModel, u, y, y_name: str, min_rows: int | None):
    u = _as_2d("u", u)
    y = _as_2d(y_name, y)
    if u.shape[1] != model.n_inputs:
        raise ValueError(
            f"`u` has {u.shape[1]} columns; the model needs {model.n_inputs} input "
            f"column(s), in its training order."
        )
    if y.shape[1] != model.n_outputs:
        raise ValueError(
            f"`{y_name}` has {y.shape[1]} columns; the model needs {model.n_outputs} "
            f"output column(s), in its training order."
        )
    if u.shape[0] <= model.max_lag:
        raise ValueError(
            f"`u` has {u.shape[0]} samples; need more than the largest lag ({model.max_lag})."
        )
    if min_rows is not None and y.shape[0] < min_rows:
        raise ValueError(f"`{y_name}` has {y.shape[0]} rows; need at least {min_rows}.")
    dtype = model.net.weights.dtype
    return _check_finite("u", u).astype(dtype), _check_finite(y_name, y).astype(dtype)


def predict_dependent(
    model: NARXModel, u: Float[ArrayLike, "N nu"], y: Float[ArrayLike, "N ny"]
) -> Float[Array, "N ny"]:
    """One-step-ahead (dependent, series-parallel) prediction: each ŷ(k) uses the
    *measured* past outputs, so a fault in the measured y shows up in ŷ too.

    **Arguments:**

    - `model`: a [`NARXModel`][].
    - `u`: inputs (N, n_u), original units; `y`: measured outputs (N, n_y), same N.

    **Returns:** ŷ, shape (N, n_y), original units; the first `max_lag` rows, which have
    no prediction, are copied from `y`. Works under `jit` and `vmap`.
    """
    u, y = _check_io(model, u, y, "y", None)
    if y.shape[0] != u.shape[0]:
        raise ValueError(
            f"`u` and `y` must have the same number of samples; got {u.shape[0]} and {y.shape[0]}."
        )
    pred = _one_step_scaled(
        model.net, model.spec, model.u_scaler.transform(u), model.y_scaler.transform(y)
    )
    return jnp.concatenate([y[: model.max_lag], model.y_scaler.inverse(pred)], axis=0)


def predict_independent(
    model: NARXModel,
    u: Float[ArrayLike, "N nu"],
    y_init: Float[ArrayLike, "L ny"],
    *,
    checkpoint: bool = False,
) -> Float[Array, "N ny"]:
    """Free-run (independent, parallel) prediction: a `lax.scan` that feeds back the
    model's own predictions; it needs only the inputs and the first `max_lag` outputs,
    so a fault in the measured outputs after that does not affect it.

    **Arguments:**

    - `model`: a [`NARXModel`][].
    - `u`: inputs (N, n_u), original units.
    - `y_init`: the initial outputs y(0..max_lag−1), original units, shape
      (≥ max_lag, n_y); only the first `max_lag` rows are used (so the whole measured
      series may be passed).
    - `checkpoint`: rematerialise each scan step in a backward pass (bounded memory for
      gradients through long rollouts).

    **Returns:** ŷ, shape (N, n_y), original units; the first `max_lag` rows are
    `y_init`'s. Works under `jit`, `vmap` and `grad`.
    """
    u, y_init = _check_io(model, u, y_init, "y_init", model.max_lag)
    y0 = y_init[: model.max_lag]
    pred = _free_run_scaled(
        model.net,
        model.spec,
        model.u_scaler.transform(u),
        model.y_scaler.transform(y0),
        checkpoint=checkpoint,
    )
    return jnp.concatenate([y0, model.y_scaler.inverse(pred)], axis=0)


# ---------------------------------------------------------------------------------------
# construction and RLS training
# ---------------------------------------------------------------------------------------


NARX_PRESETS: dict[str, dict] = {
    "paper": {"mu": 0.98, "width_scale": 1.0, "linear": False},
    "pipeline": {"mu": 1.0, "width_scale": 5.0, "linear": True},
}
"""`fit_narx_rls` settings by name: the paper's design, and the pipeline's (`reproduce`)."""


def _settings(preset, **given):
    if preset not in NARX_PRESETS:
        raise ValueError(f"`preset` must be one of {sorted(NARX_PRESETS)}; got {preset!r}.")
    return tuple(NARX_PRESETS[preset][k] if v is None else v for k, v in given.items())


def _check_not_swapped(u, y, spec):
    """With a paper lag preset, u (N, 4) and y (N, 2) is the paper's model the wrong way
    round (u = throttle and fuel, y = speed, pressure, temperature, AFR)."""
    if isinstance(spec, str) and np.ndim(u) == 2 and np.ndim(y) == 2 and (
            np.shape(u)[1], np.shape(y)[1]) == (4, 2):
        raise ValueError(
            f"`u` has 4 columns and `y` 2, but the {spec!r} regressors are the paper's model "
            "with u = (throttle, fuel) and y = (speed, pressure, temperature, AFR): are `u` "
            "and `y` swapped? The call is fit_narx_rls(u, y, ...).")


def _prepare(u, y, hidden, spec, linear=False):
    spec = as_spec(spec)
    u = _as_2d("u", u)
    y = _as_2d("y", y)
    if u.shape[0] != y.shape[0]:
        raise ValueError(
            f"`u` and `y` must have the same number of samples; got {u.shape[0]} and {y.shape[0]}."
        )
    if not isinstance(hidden, (int, np.integer)) or hidden < 2:
        raise ValueError(f"`hidden` (number of RBF units) must be an integer >= 2; got {hidden!r}.")
    n_rows = u.shape[0] - spec.max_lag
    # RLS needs at least as many regressor rows as unknowns per output: W, b (and A).
    n_unknown = hidden + 1 + (spec.n_regressors(u.shape[1], y.shape[1]) if linear else 0)
    if n_rows < n_unknown:
        what = "hidden + regressors + 1" if linear else "hidden + 1"
        raise ValueError(
            f"`u`/`y` have {u.shape[0]} samples, which leaves {n_rows} regressors after "
            f"the largest lag ({spec.max_lag}); need at least {what} = {n_unknown}."
        )
    dtype = jnp.result_type(u.dtype, y.dtype)
    u = _check_finite("u", u).astype(dtype)
    y = _check_finite("y", y).astype(dtype)
    u_scaler = fit_scaler(u, name="u")
    y_scaler = fit_scaler(y, name="y")
    x, targets = build_regressors(spec, u_scaler.transform(u), y_scaler.transform(y))
    return spec, u_scaler, y_scaler, x, targets


def _centres_widths(x, hidden, key, centres, p, shared_width, n_init, width_scale):
    if not (isinstance(width_scale, (int, float)) and 0 < width_scale < float("inf")):
        raise ValueError(f"`width_scale` must be a finite number > 0; got {width_scale!r}.")
    if centres == "kmeans":
        c = kmeans(x, hidden, key=key, n_init=n_init).centres
    elif centres == "random":
        c = jax.random.uniform(key, (hidden, x.shape[1]), x.dtype)
    else:
        raise ValueError(f"`centres` must be 'kmeans' or 'random'; got {centres!r}.")
    return c, width_scale * p_nearest_widths(c, p, shared=shared_width)


def init_narx(
    u: Float[ArrayLike, "N nu"],
    y: Float[ArrayLike, "N ny"],
    hidden: int = 15,
    spec: str | RegressorSpec = "paper_text",
    *,
    key: PRNGKeyArray,
    centres: str = "kmeans",
    p: int = 2,
    shared_width: bool = True,
    width_scale: float = 1.0,
    weight_scale: float = 0.1,
    n_init: int = 10,
    linear: bool = False,
) -> NARXModel:
    """A [`NARXModel`][] with scalers, centres and widths from the data and small random
    weights: the "from scratch" start for gradient training.

    **Arguments:**

    - `u`, `y`, `hidden`, `spec`, `p`, `shared_width`, `width_scale`, `n_init`: as for
      [`fit_narx_rls`][].
    - `key`: PRNG key (centres and weights).
    - `centres`: `"kmeans"` (on the regressors) or `"random"` (uniform in the scaled
      regressor box [0, 1]^p).
    - `weight_scale`: standard deviation of the initial weights; the bias starts at 0.5
      (the middle of the scaled output range).
    - `linear`: add a linear tail y = W φ + A x + b (see [`RBFNetwork`][]); A starts at 0.

    **Returns:** the model.
    """
    spec, u_scaler, y_scaler, x, _ = _prepare(u, y, hidden, spec, linear)
    k_c, k_w = jax.random.split(key)
    c, widths = _centres_widths(x, hidden, k_c, centres, p, shared_width, n_init, width_scale)
    n_y = y_scaler.lo.shape[0]
    net = RBFNetwork(
        c,
        widths,
        weight_scale * jax.random.normal(k_w, (n_y, hidden), x.dtype),
        jnp.full((n_y,), 0.5, x.dtype),
        jnp.zeros((n_y, x.shape[1]), x.dtype) if linear else None,
    )
    return NARXModel(net, u_scaler, y_scaler, spec)


def fit_narx_rls(
    u: Float[ArrayLike, "N nu"],
    y: Float[ArrayLike, "N ny"],
    hidden: int = 15,
    spec: str | RegressorSpec = "paper_text",
    *,
    key: PRNGKeyArray,
    preset: str = "paper",
    mu: float | None = None,
    p0: float = 1e8,
    w0: float = 1e-6,
    p: int = 2,
    shared_width: bool = True,
    width_scale: float | None = None,
    n_init: int = 10,
    sqrt: bool | None = None,
    linear: bool | None = None,
) -> NARXModel:
    """Train a NARX RBF model as the paper does (section 4.3).

    Scale u and y to [0, 1] by their min/max; form the dependent (measured-output)
    regressors; K-means (k-means++, `n_init` restarts) for `hidden` centres; the
    p-nearest-centres width (one shared width by default); RLS on [φ; 1] for W and b.

    **Settings.** `preset` fills in `mu`, `width_scale` and `linear` where they are not
    given (`NARX_PRESETS`):

    - `"paper"` (default): the paper's design, μ = 0.98, the published width rule
      (×1), a pure RBF. On the MVEM it free-runs poorly (scaled MAE about 0.12, 0.06,
      0.015, 0.09 for speed, pressure, temperature, AFR).
    - `"pipeline"`: the settings `mvem-fdi reproduce` uses and the ones to start from,
      μ = 1, widths ×5 and a linear tail: free-run scaled MAE about 0.007, 0.007,
      0.010, 0.018 on the same data.

    **Arguments:**

    - `u`: training inputs (N, n_u); `y`: training outputs (N, n_y); finite, same N.
      With a paper lag preset (`spec` a string) u = (throttle, fuel) and y = the four
      outputs: u with 4 columns and y with 2 is refused as swapped.
    - `hidden`: number of RBF units, ≥ 2, with N − max_lag ≥ hidden + 1.
    - `spec`: a [`RegressorSpec`][] or `"paper_text"` / `"paper_16"`.
    - `key`: PRNG key for K-means.
    - `preset`: `"paper"` or `"pipeline"` (above).
    - `mu`, `p0`, `w0`: RLS forgetting factor in (0, 1], P(0) scale > 0, w(0) scale
      (paper: 0.98, 1e8, 1e-6; `mu` from `preset` unless given). `sqrt`: RLS
      covariance form (see [`rls_init`][]).
    - `p`: neighbours for the width rule; `shared_width`: one width for all units;
      `width_scale`: a factor on the rule's widths (1 = the rule as published; wider
      units often free-run better, see the tests); from `preset` unless given.
    - `n_init`: K-means restarts.
    - `linear`: add a linear tail, y = W φ + A x + b (not in the paper; see
      [`RBFNetwork`][]); RLS then fits W, A and b together on [φ; x; 1]. From `preset`
      unless given.

    **Returns:** the trained [`NARXModel`][].
    """
    mu, width_scale, linear = _settings(preset, mu=mu, width_scale=width_scale,
                                        linear=linear)
    _check_not_swapped(u, y, spec)
    spec, u_scaler, y_scaler, x, targets = _prepare(u, y, hidden, spec, linear)
    c, widths = _centres_widths(x, hidden, key, "kmeans", p, shared_width, n_init, width_scale)
    net = rbf_from_centres(c, widths, targets.shape[1], linear=linear)
    phi = jax.vmap(lambda r: net.features(r, with_bias=True))(x)
    state = fit_rls(phi, targets, mu=mu, p0=p0, w0=w0, sqrt=sqrt)
    w = state.w  # rows: [W; A; b] in the order of `features(x, with_bias=True)`
    net = eqx.tree_at(lambda n: (n.weights, n.bias), net, (w[:hidden].T, w[-1]))
    if linear:
        net = eqx.tree_at(lambda n: n.linear, net, w[hidden:-1].T)
    return NARXModel(net, u_scaler, y_scaler, spec)
