"""The least-squares problem of a parameter fit: θ = log(p/p_start) with smooth box
bounds, the residuals of the full or multiple-shooting loss (`FitProblem`,
`make_fit_problem`), and the window states' first guess."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._integrate import Integrator
from .._params import EngineParams
from .._simulate import simulate
from .._state import Inputs, ModelOptions
from ._data import OUTPUT_COLUMNS, _prepare_data, _weights
from ._names import Slot, _values_for, _with_values, parse_names
from ._rollout import (
    STATE_NAMES,
    _guarded_steady_state,
    _stack_state,
    _unstack_state,
    rollout,
)

LOSSES = ("multiple_shooting", "full")
STEPPERS = ("steps", "diffeqsolve")
DEFAULT_WINDOW = 20  # samples: 2 s at dt = 0.1 s, several speed time constants

# --------------------------------------------------------------------------- bounds


def _theta_bounds(slots, start, bounds) -> tuple[np.ndarray, np.ndarray]:
    """Bounds on θ = log(p/p_start) from bounds on p (sign of p is kept by exp)."""
    k = len(slots)
    lo_t, hi_t = np.full(k, -np.inf), np.full(k, np.inf)
    if bounds is None:
        return lo_t, hi_t
    if not isinstance(bounds, Mapping):
        raise ValueError("bounds must be a dict name -> (low, high) (None for no bound)")
    labels = [s.label for s in slots]
    for key, pair in bounds.items():
        idx = ([labels.index(key)] if key in labels else
               [i for i, s in enumerate(slots) if s.name == key])
        if not idx:
            raise ValueError(f"bounds: {key!r} is not among the fitted parameters {labels}")
        try:
            lo, hi = pair
        except (TypeError, ValueError):
            raise ValueError(f"bounds[{key!r}] must be a pair (low, high), got {pair!r}") from None
        lo = -np.inf if lo is None else float(lo)
        hi = np.inf if hi is None else float(hi)
        if not lo < hi:
            raise ValueError(f"bounds[{key!r}]: need low < high, got ({lo}, {hi})")
        for i in idx:
            p0 = start[i]
            if not lo < p0 < hi:
                raise ValueError(f"bounds[{key!r}] = ({lo}, {hi}) exclude the start "
                                 f"{labels[i]} = {float(p0)!r} (it must lie strictly inside)")
            # p = p0·e^θ: for p0 > 0, p in (lo, hi) <=> θ in (log(lo/p0), log(hi/p0));
            # for p0 < 0 the order flips. A bound across 0 is no bound in θ.
            a, b = (lo, hi) if p0 > 0 else (hi, lo)
            lo_t[i] = math.log(a / p0) if a / p0 > 0 else -np.inf
            hi_t[i] = math.log(b / p0) if np.isfinite(b) else np.inf
    return lo_t, hi_t


def _squash(z, lo, hi):
    """θ from the unconstrained z: identity, or a sigmoid/softplus into (lo, hi)."""
    flo, fhi = jnp.isfinite(lo), jnp.isfinite(hi)
    lo0, hi0 = jnp.where(flo, lo, 0.0), jnp.where(fhi, hi, 0.0)
    both = lo0 + (hi0 - lo0) * jax.nn.sigmoid(z)
    lower = lo0 + jax.nn.softplus(z)
    upper = hi0 - jax.nn.softplus(z)
    return jnp.where(flo & fhi, both, jnp.where(flo, lower, jnp.where(fhi, upper, z)))


def _squash_np(z, lo, hi) -> np.ndarray:
    """`_squash` in NumPy (for the report)."""
    sig = 1.0 / (1.0 + np.exp(-z))
    soft = np.logaddexp(0.0, z)
    flo, fhi = np.isfinite(lo), np.isfinite(hi)
    with np.errstate(invalid="ignore"):
        return np.where(flo & fhi, lo + (hi - lo) * sig,
                        np.where(flo, lo + soft, np.where(fhi, hi - soft, z)))


def _unsquash0(lo, hi) -> np.ndarray:
    """z with θ(z) = 0 (the start), per slot."""
    z = np.zeros_like(lo)
    for i, (a, b) in enumerate(zip(lo, hi)):
        if np.isfinite(a) and np.isfinite(b):
            f = -a / (b - a)
            z[i] = math.log(f / (1.0 - f))
        elif np.isfinite(a):
            z[i] = math.log(math.expm1(-a))  # softplus(z) = −lo
        elif np.isfinite(b):
            z[i] = math.log(math.expm1(b))  # softplus(z) = hi
    return z




# --------------------------------------------------------------------------- problem


class FitProblem(eqx.Module):
    """The least-squares problem: `problem(u)` is the residual vector.

    `u = concat(z, s)`: z (K,) the unconstrained parameter variables (θ = squash(z)),
    s (n_windows·7,) the window-start states in units of `state_scale` relative to
    `state_guess` (multiple shooting only; empty for the full loss). Build with
    `make_fit_problem`; array fields are data (no recompilation for new data of the same
    shape), the configuration is static."""

    base: EngineParams
    start: jax.Array  # (K,) start values of the fitted scalars
    lo: jax.Array  # (K,) θ bounds (±inf: none)
    hi: jax.Array
    throttle: jax.Array  # (L,) inputs, padded to n_windows·window for multiple shooting
    fuel: jax.Array
    y_meas: jax.Array  # (L, 4)
    mask: jax.Array  # (L,) 1 for a real sample, 0 for padding
    scale: jax.Array  # (4,) output scales
    weights: jax.Array  # (4,)
    state_guess: jax.Array  # (n_windows, 7)
    state_scale: jax.Array  # (7,)
    continuity_weight: jax.Array
    t0: jax.Array
    slots: tuple[Slot, ...] = eqx.field(static=True)
    loss: str = eqx.field(static=True)
    window: int = eqx.field(static=True)
    n_windows: int = eqx.field(static=True)
    n_samples: int = eqx.field(static=True)
    dt: float = eqx.field(static=True)
    integrator: Integrator = eqx.field(static=True)
    options: ModelOptions = eqx.field(static=True)
    stepper: str = eqx.field(static=True, default="steps")

    @property
    def n_params(self) -> int:
        return len(self.slots)

    @property
    def labels(self) -> tuple[str, ...]:
        return tuple(s.label for s in self.slots)

    def theta(self, u):
        return _squash(u[: self.n_params], self.lo, self.hi)

    def params_of_theta(self, theta) -> EngineParams:
        return _with_values(self.base, self.slots, self.start * jnp.exp(theta))

    def __call__(self, u, args=None):
        """The residual vector at u, with a dense-Jacobian JVP (see `_dense_jvp`)."""

        return _dense_jvp(self, u)

    def residuals(self, u):
        """The residual vector at u, differentiated by plain autodiff."""
        return self.residuals_theta(self.theta(u), u[self.n_params:])

    def residuals_theta(self, theta, s):
        """The residual vector at θ (not z: the Hessian and standard errors are in θ)."""
        params = self.params_of_theta(theta)
        norm = self.weights / self.scale
        if self.loss == "full":
            y0 = _guarded_steady_state(params, self.throttle[0], self.fuel[0], self.options)
            u_prev = Inputs(self.throttle[0], self.fuel[0])
            outs, _, _ = rollout(params, y0, self.throttle, self.fuel, u_prev,
                                 self.t0, self.dt, self.integrator, self.options,
                                 self.stepper)
            return ((outs - self.y_meas) * norm).reshape(-1)
        r_obs, ends = jax.vmap(self._window, in_axes=(None, 0, *[0] * 8))(
            theta, s.reshape(self.n_windows, len(STATE_NAMES)), *self._window_data())
        x0 = self.state_guess + self.state_scale * s.reshape(self.n_windows, -1)
        r_cont = (ends[:-1] - x0[1:]) / self.state_scale * self.continuity_weight
        return jnp.concatenate([r_obs.reshape(-1), r_cont.reshape(-1)])

    def _window_data(self):
        """Per-window arrays (leading axis n_windows) for `_window`."""
        W, nw = self.window, self.n_windows
        thr, fuel = self.throttle.reshape(nw, W), self.fuel.reshape(nw, W)
        # the input held before each window's first sample (window 0: its own first)
        prev_thr = jnp.concatenate([thr[:1, 0], thr[:-1, -1]])
        prev_fuel = jnp.concatenate([fuel[:1, 0], fuel[:-1, -1]])
        t_starts = self.t0 + self.dt * W * jnp.arange(nw, dtype=thr.dtype)
        return (self.state_guess, thr, fuel, prev_thr, prev_fuel, t_starts,
                self.y_meas.reshape(nw, W, 4), self.mask.reshape(nw, W))

    def _window(self, theta, s_j, guess_j, thr, fuel, prev_thr, prev_fuel, t, y_meas, mask):
        """One shooting window: its data residuals (W·4,) and its end state (7,)."""
        params = self.params_of_theta(theta)
        x = guess_j + self.state_scale * s_j
        outs, _, y_end = rollout(params, _unstack_state(x), thr, fuel,
                                 Inputs(prev_thr, prev_fuel), t, self.dt, self.integrator,
                                 self.options, self.stepper)
        r = (outs - y_meas) * (self.weights / self.scale) * mask[:, None]
        return r.reshape(-1), _stack_state(y_end)

    def u0(self):
        z0 = _unsquash0(np.asarray(self.lo), np.asarray(self.hi))
        n_s = self.n_windows * len(STATE_NAMES) if self.loss == "multiple_shooting" else 0
        return jnp.concatenate([jnp.asarray(z0, self.start.dtype),
                                jnp.zeros(n_s, self.start.dtype)])

    @property
    def n_observations(self) -> int:
        """Residual rows that carry data (padding and zero-weight outputs excluded)."""
        return int(self.n_samples * np.count_nonzero(np.asarray(self.weights)))


def make_fit_problem(
    data,
    names: str | Sequence[str],
    *,
    params: EngineParams | None = None,
    start: Mapping | EngineParams | None = None,
    loss: str = "multiple_shooting",
    window: int = DEFAULT_WINDOW,
    bounds: Mapping | None = None,
    weights=None,
    integrator: Integrator = Integrator(),
    options: ModelOptions = ModelOptions(),
    continuity_weight: float = 10.0,
    stepper: str = "steps",
) -> FitProblem:
    """Validate the inputs and build the `FitProblem` (arguments as `fit_parameters`)."""
    if loss not in LOSSES:
        raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")
    if not isinstance(integrator, Integrator):
        raise ValueError("integrator must be an mvem_jax.Integrator")
    if stepper not in STEPPERS:
        raise ValueError(f"stepper must be one of {STEPPERS}, got {stepper!r}")
    base = EngineParams() if params is None else params
    slots = parse_names(names, base)
    d = _prepare_data(data)
    start_v = _values_for(slots, start, "start", base)
    labels = [s.label for s in slots]
    for lab, v in zip(labels, start_v):
        if not np.isfinite(v) or v == 0.0:
            raise ValueError(f"start: {lab} = {float(v)!r}; the fit works in θ = log(p/p_start), "
                             "so every start must be finite and non-zero")
    lo_t, hi_t = _theta_bounds(slots, start_v, bounds)
    w = _weights(weights)
    if not (isinstance(continuity_weight, int | float) and continuity_weight > 0):
        raise ValueError(f"continuity_weight must be a number > 0, got {continuity_weight!r}")
    if isinstance(window, bool) or not isinstance(window, int | np.integer) or window < 2:
        raise ValueError(f"window must be an int >= 2 samples, got {window!r}")
    window = int(window)

    dtype = jnp.result_type(base.p_a)
    n = d["time_s"].shape[0]
    y_meas = np.stack([d[c] for c in OUTPUT_COLUMNS], axis=-1)
    scale = np.mean(np.abs(y_meas), axis=0)
    if np.any(scale <= 0):
        raise ValueError(f"data: an output column is identically 0 (scales {scale})")
    n_unknown_states = 0
    if loss == "multiple_shooting":
        if n < window:
            raise ValueError(f"data: the dataset is too short for window={window}: "
                             f"{n} samples (need >= {window}, or a smaller window)")
        nw = -(-n // window)
        n_unknown_states = nw * len(STATE_NAMES)
    else:
        nw = 1
    n_rows = n * int(np.count_nonzero(w))
    if n_rows <= len(slots) + n_unknown_states:
        raise ValueError(f"data: the dataset is too short: {n_rows} data residuals for "
                         f"{len(slots) + n_unknown_states} unknowns ({len(slots)} parameters"
                         + (f" + {n_unknown_states} window states; use a larger window"
                            if n_unknown_states else "") + ")")
    L = nw * window if loss == "multiple_shooting" else n
    pad = L - n

    def padded(x):
        return np.concatenate([x, np.repeat(x[-1:], pad, axis=0)]) if pad else x

    thr, fuel = padded(d["throttle_deg"]), padded(d["fuel_kg_s"])
    mask = np.concatenate([np.ones(n), np.zeros(pad)])
    problem = FitProblem(
        base=base, start=jnp.asarray(start_v, dtype), lo=jnp.asarray(lo_t, dtype),
        hi=jnp.asarray(hi_t, dtype), throttle=jnp.asarray(thr, dtype),
        fuel=jnp.asarray(fuel, dtype), y_meas=jnp.asarray(padded(y_meas), dtype),
        mask=jnp.asarray(mask, dtype), scale=jnp.asarray(scale, dtype),
        weights=jnp.asarray(w, dtype), state_guess=jnp.zeros((nw, len(STATE_NAMES)), dtype),
        state_scale=jnp.ones(len(STATE_NAMES), dtype),
        continuity_weight=jnp.asarray(continuity_weight, dtype),
        t0=jnp.asarray(d["time_s"][0], dtype), slots=slots, loss=loss, window=window,
        n_windows=nw, n_samples=n, dt=d["dt"], integrator=integrator, options=options,
        stepper=stepper)
    if loss == "multiple_shooting":
        guess, state_scale = _window_guess(problem, d, y_meas)
        problem = eqx.tree_at(lambda p: (p.state_guess, p.state_scale), problem,
                              (jnp.asarray(guess, dtype), jnp.asarray(state_scale, dtype)))
    return problem


def _window_guess(problem: FitProblem, d, y_meas) -> tuple[np.ndarray, np.ndarray]:
    """Window-start states: a first pass at the start parameters from the steady state,
    with the measured components replaced by the data at each window start.

    The first pass is `simulate` itself (no derivatives needed; with the data's shapes it
    is usually compiled already, having made the data)."""
    params = _start_params(problem)
    n = problem.n_samples
    traj = simulate(params, problem.throttle[:n], problem.fuel[:n], dt=problem.dt,
                    t0=problem.t0, integrator=problem.integrator, options=problem.options)
    states = np.asarray(_stack_state(traj.state))  # (n, 7)
    if not bool(traj.ok) or not np.all(np.isfinite(states)):
        raise ValueError("start: the engine with the start parameters cannot be simulated "
                         "over these inputs (no steady state or a solver failure); choose "
                         "other start values")
    idx = np.arange(problem.n_windows) * problem.window
    guess = states[idx].copy()
    w = np.asarray(problem.weights)
    meas = y_meas[idx]
    col = {name: i for i, name in enumerate(STATE_NAMES)}
    if w[0] > 0:
        guess[:, col["n"]] = meas[:, 0] / 1000.0
    if w[1] > 0:
        guess[:, col["p_i"]] = meas[:, 1]
    if w[2] > 0:
        guess[:, col["T_i"]] = meas[:, 2]
    if w[3] > 0 and problem.options.afr_output == "ego":
        guess[:, col["lam_s"]] = meas[:, 3] / float(params.L_th)
    scale = np.mean(np.abs(states), axis=0)
    scale = np.where(scale > 0, scale, 1.0)
    return guess, scale


def _start_params(problem: FitProblem) -> EngineParams:
    return _with_values(problem.base, problem.slots, np.asarray(problem.start))


# ---------------------------------------------------------------- Jacobians and residuals
# Forward mode (reverse on the accurate path), per-window blocks for multiple shooting, and
# the dense-Jacobian JVP the Optimistix solvers linearise.


def _jacobian_of(f, v, method: str):
    """`(f(v), ∂f/∂v)`: forward mode, or reverse on the accurate path (Diffrax's
    checkpointed adjoint admits reverse mode only)."""
    if method == "accurate":
        return f(v), jax.jacrev(f)(v)

    def twice(w):
        r = f(w)
        return r, r

    jac, r = jax.jacfwd(twice, has_aux=True)(v)
    return r, jac


def _block_diag(blocks, offset: int = 0, n_cols: int | None = None):
    """(nb, r, c) blocks -> (nb·r, n_cols·c) with block j at block column j + offset."""
    nb, r, c = blocks.shape
    n_cols = nb if n_cols is None else n_cols
    place = jnp.eye(nb, n_cols, k=offset, dtype=blocks.dtype)
    return jnp.einsum("jrc,jk->jrkc", blocks, place).reshape(nb * r, n_cols * c)


def _jacobian_theta(problem: FitProblem, theta, s):
    """Residuals and their Jacobian with respect to (θ, s).

    Multiple shooting: window j's residuals depend on θ and its own start state only,
    so each window is differentiated with K + 7 tangents (vmapped over windows) and the
    block-sparse J is assembled, instead of K + 7·n_windows tangents through everything."""
    K = problem.n_params
    if problem.loss == "full":
        return _jacobian_of(lambda th: problem.residuals_theta(th, s), theta,
                            problem.integrator.method)
    nw, ns = problem.n_windows, len(STATE_NAMES)
    S = s.reshape(nw, ns)

    def window(v, *data):
        return jnp.concatenate(problem._window(v[:K], v[K:], *data))

    def one(s_j, *data):
        return _jacobian_of(lambda v: window(v, *data), jnp.concatenate([theta, s_j]),
                            problem.integrator.method)

    rw, jw = jax.vmap(one)(S, *problem._window_data())  # (nw, W·4 + 7), (nw, ., K + 7)
    n_obs = problem.window * 4
    r_obs, ends = rw[:, :n_obs], rw[:, n_obs:]
    j_obs_th, j_obs_s = jw[:, :n_obs, :K], jw[:, :n_obs, K:]
    j_end_th, j_end_s = jw[:, n_obs:, :K], jw[:, n_obs:, K:]
    x0 = problem.state_guess + problem.state_scale * S
    cw = problem.continuity_weight
    r_cont = (ends[:-1] - x0[1:]) / problem.state_scale * cw
    r = jnp.concatenate([r_obs.reshape(-1), r_cont.reshape(-1)])
    # continuity row j: (end_j(θ, s_j) − x_{j+1}(s_{j+1}))/scale·cw; ∂x/∂s = diag(scale)
    unit = jnp.broadcast_to(jnp.eye(ns, dtype=r.dtype), (nw - 1, ns, ns))
    j_cont_s = (_block_diag(j_end_s[:-1] / problem.state_scale[:, None], 0, nw)
                - _block_diag(unit, 1, nw)) * cw
    j_cont_th = (j_end_th[:-1] / problem.state_scale[:, None]).reshape(-1, K) * cw
    jac = jnp.concatenate([
        jnp.concatenate([j_obs_th.reshape(-1, K), _block_diag(j_obs_s)], axis=1),
        jnp.concatenate([j_cont_th, j_cont_s], axis=1),
    ])
    return r, jac


@eqx.filter_custom_jvp
def _dense_jvp(problem: FitProblem, u):
    return problem.residuals(u)


@_dense_jvp.def_jvp
def _dense_jvp_rule(primals, tangents):
    # The JVP as J·du with J materialised by vectorised forward mode (`_jacobian_theta`).
    # Optimistix's Gauss–Newton/LM linearise the residual and then transpose the
    # linearisation for J^T r: with a plain JVP that transposes the whole rollout (a
    # reverse-mode compile as large as a gradient's); with a matrix it is a matmul. Roughly
    # halves the solver's compile time. Only u is differentiated (the data are constants).
    problem, u = primals
    t_problem, t_u = tangents
    if any(t is not None for t in jax.tree.leaves(t_problem)):
        raise NotImplementedError("FitProblem: derivatives with respect to the data")
    t_u = jnp.zeros_like(u) if t_u is None else t_u
    K = problem.n_params
    z = u[:K]
    r, jac = _jacobian_theta(problem, problem.theta(u), u[K:])
    dtheta_dz = jax.vmap(jax.grad(_squash))(z, problem.lo, problem.hi)  # diagonal
    return r, jac @ jnp.concatenate([dtheta_dz * t_u[:K], t_u[K:]])


@eqx.filter_jit
def residual_jacobian(problem: FitProblem, theta, s):
    """Residuals and their Jacobian with respect to (θ, s) at one point (the Gauss–Newton
    matrix of the report). Forward mode on the fast path, reverse on the accurate one."""
    return _jacobian_theta(problem, theta, s)


@eqx.filter_jit
def _residuals(problem: FitProblem, u):
    return problem.residuals(u)
