"""Gradient training of a [`NARXModel`][] through its own free-run (independent) rollout,
with any Optax optimizer.

RLS fits the one-step (dependent) error; the detector uses the free run, whose error can
be much larger. Training on the simulation error itself closes that gap, but over long
horizons that loss becomes very rough (Ribeiro et al. 2020, "On the smoothness of
nonlinear system identification"), hence three losses, all mean squared errors in the
scaled output units:

- `"full"`: one free run over the whole record from the measured initial outputs.
- `"truncated"`: free runs over windows of `window` samples, each started from the
  *measured* outputs just before it (windows every `stride` samples, vmapped).
- `"multiple_shooting"`: contiguous windows, each started from its *own trainable*
  initial outputs (initialised from the measurements), plus `continuity_weight` × the
  mean squared mismatch between each window's initial outputs and the previous window's
  last predictions.

Memory: the rollout's scan body is wrapped in `jax.checkpoint` (default), so the backward
pass stores one (max_lag × n_y) carry per sample instead of every step's intermediates
(O(H·d) per sample); windows bound the horizon further.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np
import optax
from jaxtyping import Array, ArrayLike, Float

from ._narx import NARXModel, _free_run_scaled
from ._scaling import _as_2d, _check_finite

_LOSSES = ("full", "truncated", "multiple_shooting")
_MIN_WIDTH = 1e-4  # widths are projected onto [_MIN_WIDTH, inf) after each step


@dataclasses.dataclass(frozen=True)
class _LossConfig:
    kind: str
    max_lag: int
    window: int
    starts: tuple[int, ...]  # first predicted sample of each window
    continuity_weight: float
    checkpoint: bool
    output_weights: tuple[float, ...] | None = None  # per-output factors on the error


def _window_starts(n: int, max_lag: int, window: int, stride: int) -> tuple[int, ...]:
    return tuple(range(max_lag, n - window + 1, stride))


def _windows(x: Array, starts, before: int, length: int) -> Array:
    """x[s − before : s + length] for each start s, stacked: (W, before + length, c)."""
    idx = np.asarray(starts)[:, None] + np.arange(-before, length)[None, :]
    return x[idx]


def _loss(params, u_s: Array, y_s: Array, cfg: _LossConfig) -> Array:
    model, shoot_y0 = params
    net, spec, lag = model.net, model.spec, cfg.max_lag
    if cfg.kind == "full":
        pred = _free_run_scaled(net, spec, u_s, y_s[:lag], checkpoint=cfg.checkpoint)
        return jnp.mean(_weighted(pred - y_s[lag:], cfg) ** 2)
    u_w = _windows(u_s, cfg.starts, lag, cfg.window)  # (W, lag + window, n_u)
    target = _windows(y_s, cfg.starts, 0, cfg.window)  # (W, window, n_y)
    if cfg.kind == "truncated":
        y0 = _windows(y_s, cfg.starts, lag, 0)  # measured initial outputs
    else:
        y0 = shoot_y0
    run = lambda u, y0: _free_run_scaled(net, spec, u, y0, checkpoint=cfg.checkpoint)
    pred = jax.vmap(run)(u_w, y0)  # (W, window, n_y)
    loss = jnp.mean(_weighted(pred - target, cfg) ** 2)
    if cfg.kind == "multiple_shooting":
        # Window w+1 starts where window w ends (stride = window ≥ max_lag), so its initial
        # outputs are window w's last `lag` predictions.
        gap = y0[1:] - pred[:-1, cfg.window - lag :]
        loss = loss + cfg.continuity_weight * jnp.mean(_weighted(gap, cfg) ** 2)
    return loss


def _weighted(e: Array, cfg: _LossConfig) -> Array:
    """The error times the per-output weights (last axis), if any."""
    if cfg.output_weights is None:
        return e
    return e * jnp.asarray(cfg.output_weights, e.dtype)


def simulation_loss(
    model: NARXModel,
    u: Float[ArrayLike, "N nu"],
    y: Float[ArrayLike, "N ny"],
    *,
    loss: str = "full",
    window: int = 100,
    stride: int | None = None,
    checkpoint: bool = True,
    output_weights: ArrayLike | None = None,
) -> Float[Array, ""]:
    """The free-run simulation loss (mean squared error, scaled outputs) of `model` on
    (u, y), `"full"` or `"truncated"` (see the module docstring); differentiable with
    respect to the model (`eqx.filter_grad`).

    `output_weights`: optional per-output factors (n_y,), > 0, on the scaled error before
    it is squared (`None`, the default: all 1).

    **Returns:** the scalar loss.
    """
    if loss not in ("full", "truncated"):
        raise ValueError(f"`loss` must be 'full' or 'truncated' here; got {loss!r}.")
    u_s, y_s, cfg = _setup(model, u, y, loss, window, stride, 0.0, checkpoint, output_weights)
    return _loss((model, None), u_s, y_s, cfg)


def _output_weights(w, n_y):
    if w is None:
        return None
    w = np.asarray(w, float)
    if w.shape != (n_y,) or not np.all(np.isfinite(w) & (w > 0)):
        raise ValueError(
            f"`output_weights` must be None or {n_y} finite numbers > 0 (one per output); "
            f"got {w.tolist()}."
        )
    return tuple(float(x) for x in w)


def _setup(model, u, y, loss, window, stride, continuity_weight, checkpoint, output_weights=None):
    if loss not in _LOSSES:
        raise ValueError(f"`loss` must be one of {_LOSSES}; got {loss!r}.")
    u = _as_2d("u", u)
    y = _as_2d("y", y)
    if u.shape[0] != y.shape[0]:
        raise ValueError(
            f"`u` and `y` must have the same number of samples; got {u.shape[0]} and {y.shape[0]}."
        )
    if u.shape[1] != model.n_inputs or y.shape[1] != model.n_outputs:
        raise ValueError(
            f"`u`/`y` have {u.shape[1]}/{y.shape[1]} columns; the model needs "
            f"{model.n_inputs}/{model.n_outputs}."
        )
    n, lag = u.shape[0], model.max_lag
    if n <= lag + 1:
        raise ValueError(f"`u`/`y` have {n} samples; need more than max_lag + 1 = {lag + 1}.")
    dtype = model.net.weights.dtype
    u = _check_finite("u", u).astype(dtype)
    y = _check_finite("y", y).astype(dtype)
    if loss == "full":
        starts = ()
        window = n - lag
    else:
        stride = window if stride is None else stride
        lo = lag if loss == "multiple_shooting" else 1
        if not isinstance(window, (int, np.integer)) or not lo <= window <= n - lag:
            raise ValueError(
                f"`window` must be an integer in [{lo}, {n - lag}] (for multiple shooting "
                f"at least max_lag); got {window!r}."
            )
        if loss == "multiple_shooting":
            stride = window
        elif not isinstance(stride, (int, np.integer)) or stride < 1:
            raise ValueError(f"`stride` must be an integer >= 1; got {stride!r}.")
        starts = _window_starts(n, lag, int(window), int(stride))
    if not continuity_weight >= 0:
        raise ValueError(f"`continuity_weight` must be >= 0; got {continuity_weight!r}.")
    cfg = _LossConfig(
        loss,
        lag,
        int(window),
        starts,
        float(continuity_weight),
        bool(checkpoint),
        _output_weights(output_weights, model.n_outputs),
    )
    return model.u_scaler.transform(u), model.y_scaler.transform(y), cfg


@eqx.filter_jit
def _train_step(diff, static, opt_state, u_s, y_s, optimizer, cfg):
    def f(diff):
        return _loss(eqx.combine(diff, static), u_s, y_s, cfg)

    loss, grads = jax.value_and_grad(f)(diff)
    updates, opt_state = optimizer.update(grads, opt_state, diff)
    diff = eqx.apply_updates(diff, updates)
    model, y0 = diff
    if model.net.widths is not None:  # projection keeps the widths positive
        model = eqx.tree_at(
            lambda m: m.net.widths, model, jnp.maximum(model.net.widths, _MIN_WIDTH)
        )
    return (model, y0), opt_state, loss


def train_narx_grad(
    model: NARXModel,
    u: Float[ArrayLike, "N nu"],
    y: Float[ArrayLike, "N ny"],
    *,
    optimizer: optax.GradientTransformation | None = None,
    steps: int = 300,
    loss: str = "truncated",
    window: int = 100,
    stride: int | None = None,
    continuity_weight: float = 10.0,
    train_centres: bool = True,
    train_widths: bool = True,
    checkpoint: bool = True,
    output_weights: ArrayLike | None = None,
) -> tuple[NARXModel, np.ndarray]:
    """Train `model` by gradients of a free-run loss (module docstring).

    **Arguments:**

    - `model`: the start, e.g. from [`fit_narx_rls`][] (the RLS solution) or
      [`init_narx`][] (from scratch). Its scalers are kept fixed.
    - `u`, `y`: training inputs (N, n_u) and measured outputs (N, n_y), original units.
    - `optimizer`: any Optax optimizer (default `optax.adam(1e-3)`).
    - `steps`: optimizer steps (full batch: every step sees all windows).
    - `loss`: `"full"`, `"truncated"` or `"multiple_shooting"`.
    - `window`: window length in samples (truncated and multiple shooting).
    - `stride`: spacing of truncated windows (default `window`; smaller overlaps them).
      Multiple-shooting windows are contiguous.
    - `continuity_weight`: weight of the multiple-shooting continuity penalty, ≥ 0.
    - `train_centres`, `train_widths`: otherwise frozen (the weights and bias always
      train). Widths are projected onto [1e-4, inf) after each step.
    - `checkpoint`: `jax.checkpoint` on the rollout's scan body.
    - `output_weights`: optional per-output factors (n_y,), > 0, on the scaled error
      before it is squared (default: all 1).

    A linear tail and a distance metric (`RBFNetwork.metric`), if the network has them,
    train with the weights.

    **Returns:** `(trained_model, loss_history)`, the history one loss per step
    (before that step's update), as a NumPy array.
    """
    if not isinstance(steps, (int, np.integer)) or steps < 0:
        raise ValueError(f"`steps` must be an integer >= 0; got {steps!r}.")
    u_s, y_s, cfg = _setup(
        model, u, y, loss, window, stride, continuity_weight, checkpoint, output_weights
    )
    optimizer = optax.adam(1e-3) if optimizer is None else optimizer

    trainable = jtu.tree_map(lambda _: False, model)
    trainable = eqx.tree_at(
        lambda m: (m.net.weights, m.net.bias, m.net.centres, m.net.widths),
        trainable,
        (True, True, bool(train_centres), bool(train_widths)),
    )
    if model.net.linear is not None:  # the linear tail is a weight like W
        trainable = eqx.tree_at(lambda m: m.net.linear, trainable, True)
    if model.net.metric is not None:  # as is a distance metric
        trainable = eqx.tree_at(lambda m: m.net.metric, trainable, True)
    if loss == "multiple_shooting":
        shoot_y0 = _windows(y_s, cfg.starts, cfg.max_lag, 0)
        filter_spec = (trainable, True)
    else:
        shoot_y0 = None
        filter_spec = (trainable, None)
    diff, static = eqx.partition((model, shoot_y0), filter_spec)
    opt_state = optimizer.init(diff)
    history = np.empty(int(steps))
    for i in range(int(steps)):
        diff, opt_state, value = _train_step(diff, static, opt_state, u_s, y_s, optimizer, cfg)
        history[i] = float(value)
    trained, _ = eqx.combine(diff, static)
    return trained, history
