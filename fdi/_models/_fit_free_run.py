"""Levenberg–Marquardt fitting of a [`NARXModel`][] on its free-run (output-error)
residuals: the independent model trained through its own multi-step rollout.

The residuals are the scaled errors of a free run over the training record (eq. 14
units), times optional per-output weights. A rollout *horizon* H restarts the run from
the measured outputs every H samples (H = the record length: one free run from the first
`max_lag` outputs), so a schedule of growing horizons (truncated rollouts that grow)
walks from the smooth one-step-like loss to the rough full free-run loss while the same
compiled program serves every stage: H is a traced integer, not a shape.

Each iteration linearises the rollout: a forward run records the regressors, the
derivatives of the network's output with respect to its parameters θ and to the fed-back
outputs are formed at every sample at once (closed form; by `jax.jacrev` per sample for
a network with a distance metric), and one scan of the forward sensitivity recursion
S(k+1) = ∂ŷ(k)/∂θ + ∂ŷ(k)/∂history · S(k) (S = 0 at each restart) gives the Jacobian J
of all residuals, the same numbers as `jax.jacfwd` through the rollout at a fraction of
its cost. LM then solves the Marquardt-scaled damped normal equations
(JᵀJ + λ D) δ = −Jᵀr, D = diag(JᵀJ), and adds the geodesic acceleration (Transtrum and
Sethna 2012): a second solve with the same factors for the residuals' second directional
derivative along δ (one forward-over-forward and one reverse pass through the rollout),
½ a added to the step when ‖a‖ ≤ 0.375 ‖δ‖ (D-norm). The step is kept if it lowers the
loss; λ follows Nielsen's gain-ratio rule; a rejected step keeps the Jacobian. Widths
are trained as log σ (so they stay positive). With validation data the iterate with the
lowest validation free-run score (mean scaled MAE over the outputs, one free run from
the first outputs) is returned, the start included.

All of it runs in one `jax.lax.fori_loop` under `jit`.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree
from jaxtyping import Array, ArrayLike, Float

from ._narx import NARXModel
from ._rbf import RBFNetwork
from ._regressors import input_regressors, output_regressors_from_history
from ._scaling import _check_finite

PARAMETER_GROUPS = ("weights", "bias", "linear", "widths", "centres", "metric")
"""Names accepted by `fit_free_run(train=...)`: the fields of [`RBFNetwork`][]."""


class FreeRunFit(eqx.Module):
    """The record of a [`fit_free_run`][] call (one entry per iteration)."""

    loss: Float[Array, " T"]
    """Training loss (mean squared weighted scaled residual at that iteration's horizon)
    after the iteration (the kept iterate's)."""
    validation: Float[Array, " T"]
    """Validation score (mean over outputs of the scaled free-run MAE) of the kept
    iterate after the iteration; NaN without validation data."""
    horizon: Float[Array, " T"]
    """The rollout horizon of the iteration, samples."""
    damping: Float[Array, " T"]
    """λ after the iteration."""
    accepted: Float[Array, " T"]
    """1 where the iteration's step was kept."""
    start_validation: Float[Array, ""]
    """Validation score of the starting model (NaN without validation data)."""
    best_iteration: Array
    """Iteration (1-based) of the returned model; 0 = the start."""


# ---------------------------------------------------------------------------------------
# parameters <-> flat vector
# ---------------------------------------------------------------------------------------


def _groups(net: RBFNetwork, train) -> dict:
    out = {}
    for name in train:
        value = getattr(net, name)
        if value is None:
            continue  # no linear tail / no metric: nothing to train
        out[name] = jnp.log(value) if name == "widths" else value
    return out


def _net_from(params: dict, net: RBFNetwork) -> RBFNetwork:
    get = lambda n: params.get(n, getattr(net, n))  # noqa: E731
    widths = jnp.exp(params["widths"]) if "widths" in params else net.widths
    return RBFNetwork(get("centres"), widths, get("weights"), get("bias"), get("linear"),
                      get("metric"))


# ---------------------------------------------------------------------------------------
# the rollout with restarts
# ---------------------------------------------------------------------------------------


def _measured_history(spec, y_s: Array) -> Array:
    """hist[j, i] = y(max_lag + j − 1 − i): the measured history buffer at every predicted
    sample, shape (N − max_lag, max_output_lag, n_y)."""
    n, lag, m = y_s.shape[0], spec.max_output_lag, spec.max_lag
    idx = m + np.arange(n - m)[:, None] - 1 - np.arange(lag)[None, :]
    return y_s[idx]


def _rollout(net: RBFNetwork, spec, u_reg: Array, hist: Array, horizon) -> Array:
    """Scaled predictions (N − max_lag, n_y) of a free run that restarts from the measured
    history every `horizon` samples (from the first sample only when horizon ≥ N)."""

    def step(h, xs):
        j, u_row, h_meas = xs
        h = jnp.where(j % horizon == 0, h_meas, h)
        y_hat = net._apply(jnp.concatenate([u_row, output_regressors_from_history(spec, h)]))
        return jnp.concatenate([y_hat[None], h[:-1]], axis=0), y_hat

    xs = (jnp.arange(u_reg.shape[0]), u_reg, hist)
    return jax.lax.scan(step, hist[0], xs)[1]


class _Data(eqx.Module):
    u_reg: Array  # (R, M, p_u)
    hist: Array  # (R, M, L, n_y)
    target: Array  # (R, M, n_y)


def _prepare(model: NARXModel, u, y, name: str) -> _Data:
    u, y = jnp.asarray(u), jnp.asarray(y)
    if u.ndim == 2:
        u, y = u[None], y[None]
    if u.ndim != 3 or y.ndim != 3 or u.shape[:2] != y.shape[:2]:
        raise ValueError(
            f"`{name}` inputs and outputs must be (N, n) or (R, N, n) arrays with the same "
            f"R and N; got shapes {u.shape} and {y.shape}.")
    if u.shape[2] != model.n_inputs or y.shape[2] != model.n_outputs:
        raise ValueError(
            f"`{name}` has {u.shape[2]} input and {y.shape[2]} output columns; the model "
            f"needs {model.n_inputs} and {model.n_outputs}.")
    if u.shape[1] <= model.max_lag + 1:
        raise ValueError(f"`{name}` has {u.shape[1]} samples; need more than max_lag + 1 = "
                         f"{model.max_lag + 1}.")
    dtype = model.net.weights.dtype
    u = _check_finite(name, u.astype(dtype))
    y = _check_finite(name, y.astype(dtype))
    u_s, y_s = model.u_scaler.transform(u), model.y_scaler.transform(y)
    spec = model.spec
    return _Data(jax.vmap(lambda a: input_regressors(spec, a))(u_s),
                 jax.vmap(lambda a: _measured_history(spec, a))(y_s),
                 y_s[:, spec.max_lag:])


def _sensitivities(net: RBFNetwork, spec, u_reg, hist, horizon, grad_fn):
    """A free run (as `_rollout`) and the Jacobian of its predictions with respect to θ,
    shape (M, n_y, P), by the forward sensitivity recursion blocked over time: the
    per-sample derivatives ∂ŷ/∂θ and ∂ŷ/∂history at the run's regressors, all samples at
    once; then one scan of S(k) = ∂history(k)/∂θ, J(k) = ∂ŷ/∂θ + ∂ŷ/∂history · S(k),
    with S = 0 at every restart."""

    def step(h, xs):
        j, u_row, h_meas = xs
        h = jnp.where(j % horizon == 0, h_meas, h)
        y_hat = net._apply(jnp.concatenate([u_row, output_regressors_from_history(spec, h)]))
        return jnp.concatenate([y_hat[None], h[:-1]], axis=0), (h, y_hat)

    idx = jnp.arange(u_reg.shape[0])
    hs, y_hat = jax.lax.scan(step, hist[0], (idx, u_reg, hist))[1]
    d_theta, d_hist = jax.vmap(grad_fn)(u_reg, hs)  # (M, n_y, P), (M, n_y, L, n_y)

    def sens(s, xs):
        j, dt, dh = xs
        s = jnp.where(j % horizon == 0, jnp.zeros_like(s), s)
        row = dt + jnp.einsum("alb,lbp->ap", dh, s)
        return jnp.concatenate([row[None], s[:-1]], axis=0), row

    s0 = jnp.zeros(hist.shape[1:] + (d_theta.shape[-1],), d_theta.dtype)
    return y_hat, jax.lax.scan(sens, s0, (idx, d_theta, d_hist))[1]


def _analytic_derivatives(net: RBFNetwork, spec, names, u_row, h):
    """∂ŷ/∂θ (n_y, P), in `ravel_pytree`'s order of the trained groups `names`, and
    ∂ŷ/∂history (n_y, L, n_y) at one regressor, in closed form (no distance metric)."""
    x = jnp.concatenate([u_row, output_regressors_from_history(spec, h)])
    diff = x[None, :] - net.centres  # (H, d)
    d2 = jnp.sum(diff**2, axis=-1)
    phi = jnp.exp(-d2 / net.widths**2)
    wg = net.weights * (2 * phi / net.widths**2)  # (n_y, H)
    dydx = -(wg @ diff) + (0 if net.linear is None else net.linear)  # (n_y, d)
    sel = jax.jacfwd(lambda hh: output_regressors_from_history(spec, hh))(jnp.zeros_like(h))
    d_hist = jnp.einsum("ak,klb->alb", dydx[:, u_row.shape[0]:], sel)
    eye = jnp.eye(net.n_outputs, dtype=x.dtype)
    blocks = {"weights": eye[:, :, None] * phi, "bias": eye,
              "linear": eye[:, :, None] * x, "centres": wg[:, :, None] * diff,
              "widths": (wg * d2) if net.widths.ndim == 1 else jnp.sum(wg * d2, axis=1)}
    # ravel_pytree's order: the dict's sorted keys, each leaf in C order
    d_theta = jnp.concatenate(
        [blocks[k].reshape(net.n_outputs, -1) for k in sorted(names)], axis=1)
    return d_theta, d_hist


def _linearised(theta, unravel, net0, spec, data: _Data, horizon, weights):
    """(residuals, Jacobian) of `_residuals` at θ, the Jacobian (R·M·n_y, P)."""
    net = _net_from(unravel(theta), net0)
    names = tuple(unravel(theta))
    if net.metric is None:
        grad_fn = lambda u_row, h: _analytic_derivatives(net, spec, names, u_row, h)  # noqa: E731
    else:
        def one(th, u_row, h):
            n = _net_from(unravel(th), net0)
            return n._apply(jnp.concatenate([u_row, output_regressors_from_history(spec, h)]))

        grad_fn = lambda u_row, h: jax.jacrev(one, argnums=(0, 2))(theta, u_row, h)  # noqa: E731
    pred, jac = jax.vmap(lambda u, h: _sensitivities(net, spec, u, h, horizon, grad_fn))(
        data.u_reg, data.hist)
    r = ((pred - data.target) * weights).reshape(-1)
    return r, (jac * weights[:, None]).reshape(-1, theta.shape[0])


def _transform(r: Array, eps) -> tuple[Array, Array]:
    """The Charbonnier residual t(r) = sign(r)·√(√(r² + ε²) − ε) (so Σ t² ≈ Σ |r| for
    |r| ≫ ε) and its derivative; `eps` None leaves r as it is (least squares)."""
    if eps is None:
        return r, jnp.ones_like(r)
    q = jnp.sqrt(r**2 + eps**2)
    a = 1 / jnp.sqrt(q + eps)  # t = r·a: √(q − ε) = |r|/√(q + ε), no cancellation
    return r * a, a * (1 - r**2 / (2 * q * (q + eps)))


def _residuals(theta, unravel, net, spec, data: _Data, horizon, weights) -> Array:
    net = _net_from(unravel(theta), net)
    run = jax.vmap(lambda u, h: _rollout(net, spec, u, h, horizon))
    return ((run(data.u_reg, data.hist) - data.target) * weights).reshape(-1)


def _score(theta, unravel, net, spec, data: _Data) -> Array:
    """Mean over outputs (and records) of the scaled free-run MAE; inf if not finite."""
    net = _net_from(unravel(theta), net)
    horizon = data.u_reg.shape[1] + 1  # never restarts
    pred = jax.vmap(lambda u, h: _rollout(net, spec, u, h, horizon))(data.u_reg, data.hist)
    s = jnp.mean(jnp.abs(pred - data.target))
    return jnp.where(jnp.isfinite(s), s, jnp.inf)


# ---------------------------------------------------------------------------------------
# Levenberg–Marquardt
# ---------------------------------------------------------------------------------------


@eqx.filter_jit
def _lm(theta0, unravel, net, spec, train: _Data, val: _Data | None, horizons, weights,
        damping0, eps, accel):
    res = lambda th, h: _residuals(th, unravel, net, spec, train, h, weights)  # noqa: E731
    score = ((lambda th: _score(th, unravel, net, spec, val)) if val is not None
             else (lambda th: jnp.asarray(jnp.nan, th.dtype)))
    n_iter, n_p = horizons.shape[0], theta0.shape[0]
    dtype = theta0.dtype

    def loss(th, h):
        return jnp.sum(_transform(res(th, h), eps)[0] ** 2)

    def linearise(th, h):
        r, jac = _linearised(th, unravel, net, spec, train, h, weights)
        r, slope = _transform(r, eps)
        jac = jac * slope[:, None]
        return jnp.sum(r**2), jac.T @ jac, jac.T @ r

    def body(i, s):
        th, lam, nu, f, jtj, g, h_prev, best_th, best_v, best_i, hist = s
        h = horizons[i]
        f, jtj, g = jax.lax.cond(jnp.isfinite(h_prev) & (h == h_prev),
                                 lambda: (f, jtj, g), lambda: linearise(th, h))
        d = jnp.diag(jtj)
        d = jnp.maximum(d, 1e-9 * jnp.max(d) + jnp.finfo(dtype).tiny)
        lu = jax.scipy.linalg.lu_factor(jtj + lam * jnp.diag(d))
        step = jax.scipy.linalg.lu_solve(lu, -g)
        accel_ok = True
        if accel:
            big_r = lambda t: _transform(res(t, h), eps)[0]  # noqa: E731
            rvv = jax.jvp(lambda t: jax.jvp(big_r, (t,), (step,))[1], (th,), (step,))[1]
            a = jax.scipy.linalg.lu_solve(lu, -jax.vjp(big_r, th)[1](rvv)[0])
            sd = jnp.sqrt(d)
            accel_ok = 2 * jnp.linalg.norm(sd * a) <= 0.75 * jnp.linalg.norm(sd * step)
            full = step + 0.5 * a
        else:
            full = step
        th_new = th + full
        f_new = loss(th_new, h)
        predicted = step @ (lam * d * step - g)  # 2 × the model's predicted decrease
        rho = (f - f_new) / jnp.where(predicted > 0, predicted, jnp.inf)
        ok = (jnp.isfinite(f_new) & (f_new < f) & jnp.all(jnp.isfinite(full))
              & accel_ok)
        lam = jnp.where(ok, lam * jnp.maximum(1 / 3, 1 - (2 * rho - 1) ** 3), lam * nu)
        nu = jnp.where(ok, 2.0, 2.0 * nu)
        th = jnp.where(ok, th_new, th)
        f = jnp.where(ok, f_new, f)
        # a kept step changes the point: the next iteration linearises again (h_prev = nan)
        h_next = jnp.where(ok, jnp.asarray(jnp.nan, dtype), h.astype(dtype))
        v = jax.lax.cond(ok & (val is not None), lambda: score(th), lambda: best_v + 1.0)
        better = v < best_v
        best_th = jnp.where(better, th, best_th)
        best_i = jnp.where(better, i + 1, best_i)
        best_v = jnp.minimum(v, best_v)
        n_res = train.target.size
        hist = tuple(a.at[i].set(b) for a, b in zip(
            hist, (f / n_res, best_v, h.astype(dtype), lam, ok.astype(dtype))))
        return (th, lam, nu, f, jtj, g, h_next, best_th, best_v, best_i, hist)

    v0 = score(theta0)
    zeros = jnp.zeros((n_iter,), dtype)
    init = (theta0, jnp.asarray(damping0, dtype), jnp.asarray(2.0, dtype),
            jnp.asarray(jnp.inf, dtype), jnp.zeros((n_p, n_p), dtype), jnp.zeros((n_p,), dtype),
            jnp.asarray(jnp.nan, dtype), theta0, jnp.where(jnp.isnan(v0), jnp.inf, v0),
            jnp.asarray(0), (zeros,) * 5)
    out = jax.lax.fori_loop(0, n_iter, body, init)
    th, best_th, best_i, hist = out[0], out[7], out[9], out[10]
    if val is None:
        best_th, best_i = th, jnp.asarray(n_iter)
    return best_th, best_i, v0, hist


# ---------------------------------------------------------------------------------------
# the public function
# ---------------------------------------------------------------------------------------


def _schedule(horizons, iterations, n_max: int) -> np.ndarray:
    if len(horizons) != len(iterations) or not horizons:
        raise ValueError(
            f"`horizons` and `iterations` must be non-empty and of the same length; got "
            f"{len(horizons)} and {len(iterations)}.")
    out = []
    for h, k in zip(horizons, iterations):
        if h is not None and not (isinstance(h, (int, np.integer)) and h >= 1):
            raise ValueError(f"`horizons` entries must be integers >= 1 or None (the whole "
                             f"record); got {h!r}.")
        if not (isinstance(k, (int, np.integer)) and k >= 0):
            raise ValueError(f"`iterations` entries must be integers >= 0; got {k!r}.")
        out += [n_max + 1 if h is None else min(int(h), n_max + 1)] * int(k)
    return np.asarray(out)


def fit_free_run(
    model: NARXModel,
    u: Float[ArrayLike, "*R N nu"],
    y: Float[ArrayLike, "*R N ny"],
    *,
    validation: tuple[ArrayLike, ArrayLike] | None = None,
    horizons: tuple[int | None, ...] = (20, 100, None),
    iterations: tuple[int, ...] = (10, 10, 30),
    train: tuple[str, ...] = ("weights", "bias", "linear", "widths", "centres"),
    per_unit_widths: bool = True,
    output_weights: ArrayLike | None = None,
    damping: float = 1e-2,
    l1_scale: float | None = None,
    acceleration: bool = True,
) -> tuple[NARXModel, FreeRunFit]:
    """Fit `model` by Levenberg–Marquardt on its free-run residuals (module docstring).

    **Arguments:**

    - `model`: the start, e.g. [`fit_narx_rls`][]'s solution; its scalers and lags are kept.
    - `u`, `y`: training inputs and outputs, original units: one record (N, n_u) and
      (N, n_y), or R records (R, N, ·) fitted together.
    - `validation`: optional `(u, y)` records (same shapes rule): the returned model is
      the iterate, start included, with the lowest validation score. Without it the last
      iterate is returned.
    - `horizons`, `iterations`: the schedule, `iterations[i]` LM iterations at rollout
      horizon `horizons[i]` samples (an integer >= 1, or `None` for one free run over the
      whole record).
    - `train`: which network fields are fitted, among `PARAMETER_GROUPS`; fields the
      network lacks (no linear tail, no metric) are skipped.
    - `per_unit_widths`: give each unit its own width (from a shared one) before fitting.
    - `output_weights`: optional per-output factors (n_y,), > 0, on the residuals.
    - `damping`: the initial λ, > 0.
    - `l1_scale`: `None` (least squares) or ε > 0 (scaled units): minimise the Charbonnier
      loss Σ (√(r² + ε²) − ε), which is Σ |r| (the mean absolute error Table 5 scores) for
      |r| ≫ ε and quadratic below ε, by LM on the residuals sign(r)·√(√(r² + ε²) − ε).
    - `acceleration`: add the geodesic acceleration (module docstring) to each step.

    **Returns:** `(fitted_model, record)`; the record (an `eqx.Module`) has, per
    iteration, `loss` (training loss after it), `validation` (the kept iterate's score),
    `horizon`, `damping` (λ) and `accepted` (1 where the step was kept), and
    `start_validation` and `best_iteration` (0 = the start was kept).
    """
    bad = [t for t in train if t not in PARAMETER_GROUPS]
    if bad or not train:
        raise ValueError(f"`train` must name some of {PARAMETER_GROUPS}; got {train!r}.")
    if not (isinstance(damping, (int, float)) and 0 < damping < float("inf")):
        raise ValueError(f"`damping` must be a finite number > 0; got {damping!r}.")
    if l1_scale is not None and not (isinstance(l1_scale, (int, float))
                                     and 0 < l1_scale < float("inf")):
        raise ValueError(f"`l1_scale` must be None or a finite number > 0; got {l1_scale!r}.")
    net = model.net
    if per_unit_widths and net.widths.ndim == 0:
        net = eqx.tree_at(lambda n: n.widths, net,
                          jnp.full((net.n_hidden,), net.widths, net.widths.dtype))
    model = eqx.tree_at(lambda m: m.net, model, net)
    data = _prepare(model, u, y, "u/y")
    val = None if validation is None else _prepare(model, *validation, "validation")
    dtype = net.weights.dtype
    if output_weights is None:
        weights = jnp.ones((model.n_outputs,), dtype)
    else:
        weights = jnp.asarray(output_weights, dtype)
        if weights.shape != (model.n_outputs,) or not bool(
                jnp.all(jnp.isfinite(weights) & (weights > 0))):
            raise ValueError(f"`output_weights` must be None or {model.n_outputs} finite "
                             f"numbers > 0; got {np.asarray(output_weights).tolist()}.")
    sched = _schedule(tuple(horizons), tuple(iterations), data.u_reg.shape[1])
    theta0, unravel = ravel_pytree(_groups(net, train))
    theta, best_i, v0, hist = _lm(theta0, unravel, net, model.spec, data, val,
                                  jnp.asarray(sched), weights, damping, l1_scale,
                                  bool(acceleration))
    fitted = eqx.tree_at(lambda m: m.net, model, _net_from(unravel(theta), net))
    record = FreeRunFit(*hist, v0, best_i)
    return fitted, record
