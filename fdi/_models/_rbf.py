"""The Gaussian RBF network of the paper's section 4 (eqs. 12-13), acting on one sample."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._scaling import _is_concrete


def _check_widths_concrete(widths: Array, n_hidden: int) -> None:
    if widths.ndim not in (0, 1) or (widths.ndim == 1 and widths.shape[0] != n_hidden):
        raise ValueError(
            f"`widths` must be a scalar (one shared width) or of shape ({n_hidden},) "
            f"(one per hidden unit); got shape {widths.shape}."
        )
    if _is_concrete(widths):
        w = np.asarray(widths)
        if not np.all(np.isfinite(w) & (w > 0)):
            raise ValueError(
                f"`widths` must be finite and > 0 (allowed range (0, inf)); got "
                f"min {float(np.min(w)):.6g}."
            )


def _optional_array(x):
    return None if x is None else jnp.asarray(x)


class RBFNetwork(eqx.Module):
    """Gaussian radial basis function network, one sample in, one sample out.

    φ_i(x) = exp(−‖x − c_i‖² / σ_i²),   y = W φ + b   (paper eqs. 13 and 12),

    or, with the optional *linear tail* A (not in the paper), y = W φ + A x + b. The tail
    is still linear in the trainable output parameters, so RLS fits W, A and b together
    from the regressor [φ; x; 1] (see `features`). It carries the near-linear part of a
    dynamic map (e.g. speed(k) ≈ speed(k−1) + …) that a few Gaussian bumps fit poorly,
    and keeps a free run from decaying to the bias away from the centres.

    The paper's eq. 13 prints exp(+‖x − c‖²/σ²); that grows without bound away from the
    centres, so the decaying (usual Gaussian) form is used here.

    Acts on one sample `x` of shape (d,); `jax.vmap` it for a batch. All four fields are
    arrays (the optional `linear` is an array or `None`), so new values (trained
    weights, other widths) do not recompile, and `grad` with respect to any of them works.
    """

    centres: Float[Array, "H d"] = eqx.field(converter=jnp.asarray)
    """Centre c_i of each hidden unit, in the (scaled) input space."""
    widths: Float[Array, " *H"] = eqx.field(converter=jnp.asarray)
    """σ: a scalar shared by all units (the paper's choice), or one per unit, shape (H,);
    in the input space's unit; must be > 0."""
    weights: Float[Array, "m H"] = eqx.field(converter=jnp.asarray)
    """Output weights W (eq. 12)."""
    bias: Float[Array, " m"] = eqx.field(converter=jnp.asarray)
    """Output bias b (eq. 12)."""
    linear: Float[Array, "m d"] | None = eqx.field(default=None, converter=_optional_array)
    """Optional linear tail A (output units per input unit); `None` (the default, the
    paper's network) for none."""
    metric: Float[Array, "*k d"] | None = eqx.field(default=None, converter=_optional_array)
    """Optional distance metric (not in the paper): a (d, d) matrix P, so that
    φ_i = exp(−‖P (x − c_i)‖² / σ_i²) (a Mahalanobis / generalised RBF), or a (d,)
    vector s of per-input scales, ‖s ⊙ (x − c_i)‖²; P = I (or s = 1) is the plain
    network. Trainable by gradients like every other field. `None` (the default, the
    paper's Euclidean distance) for none. See `fdi._models._rbf.with_metric`."""

    def __check_init__(self):
        if self.centres.ndim != 2:
            raise ValueError(f"`centres` must have shape (H, d); got {self.centres.shape}.")
        n_hidden = self.centres.shape[0]
        _check_widths_concrete(self.widths, n_hidden)
        if self.weights.ndim != 2 or self.weights.shape[1] != n_hidden:
            raise ValueError(
                f"`weights` must have shape (m, {n_hidden}); got {self.weights.shape}."
            )
        if self.bias.shape != (self.weights.shape[0],):
            raise ValueError(
                f"`bias` must have shape ({self.weights.shape[0]},); got {self.bias.shape}."
            )
        if self.linear is not None and self.linear.shape != (self.n_outputs, self.n_inputs):
            raise ValueError(
                f"`linear` must be None or of shape ({self.n_outputs}, {self.n_inputs}); "
                f"got {self.linear.shape}."
            )
        if self.metric is not None and self.metric.shape not in (
            (self.n_inputs,),
            (self.n_inputs, self.n_inputs),
        ):
            raise ValueError(
                f"`metric` must be None or of shape ({self.n_inputs},) or "
                f"({self.n_inputs}, {self.n_inputs}); got {self.metric.shape}."
            )

    @property
    def n_hidden(self) -> int:
        return self.centres.shape[0]

    @property
    def n_inputs(self) -> int:
        return self.centres.shape[1]

    @property
    def n_outputs(self) -> int:
        return self.weights.shape[0]

    @property
    def n_features(self) -> int:
        """Length of `features(x)`: H, plus d with a linear tail."""
        return self.n_hidden + (0 if self.linear is None else self.n_inputs)

    def checked(self) -> RBFNetwork:
        """This network with its widths checked > 0: at once for concrete widths, or by an
        `eqx.error_if` for traced ones (where the construction-time check cannot see
        values). Call once outside a loop, then use the result inside it."""
        if _is_concrete(self.widths):
            _check_widths_concrete(self.widths, self.n_hidden)
            return self
        widths = eqx.error_if(
            self.widths, ~jnp.all(self.widths > 0), "`widths` must be > 0 (range (0, inf))."
        )
        return eqx.tree_at(lambda n: n.widths, self, widths)

    def _features(self, x: Float[Array, " d"]) -> Float[Array, " H"]:
        # Squared distance as a sum of squared differences: no cancellation, and a smooth
        # gradient at x = c_i (no sqrt).
        if self.metric is None:  # static: a structure choice, not a traced value
            d2 = jnp.sum((x[None, :] - self.centres) ** 2, axis=-1)
        else:
            z = x[None, :] - self.centres
            z = z * self.metric if self.metric.ndim == 1 else z @ self.metric.T
            d2 = jnp.sum(z**2, axis=-1)
        return jnp.exp(-d2 / self.widths**2)

    def features(self, x: Float[ArrayLike, " d"], *, with_bias: bool = False) -> Float[Array, " F"]:
        """The regressor the output is linear in: φ(x), or [φ(x); x] with a linear tail.

        **Arguments:**

        - `x`: one input sample, shape (d,).
        - `with_bias`: append a trailing 1, giving the regressor [φ; 1] (or [φ; x; 1])
          that RLS uses to fit W (, A) and b together: the output is
          [W, A, b] · features(x, with_bias=True).

        **Returns:** shape (H,), (H + d,) with a linear tail, one more with `with_bias`.
        """
        x = jnp.asarray(x)
        if x.shape != (self.n_inputs,):
            raise ValueError(f"`x` must have shape ({self.n_inputs},); got {x.shape}.")
        phi = self.checked()._features(x)
        if self.linear is not None:
            phi = jnp.concatenate([phi, x.astype(phi.dtype)])
        if with_bias:
            phi = jnp.concatenate([phi, jnp.ones((1,), phi.dtype)])
        return phi

    def _apply(self, x: Float[Array, " d"]) -> Float[Array, " m"]:
        y = self.weights @ self._features(x) + self.bias
        if self.linear is not None:  # static: a structure choice, not a traced value
            y = y + self.linear @ x
        return y

    def batch(self, x: Float[ArrayLike, "N d"]) -> Float[Array, "N m"]:
        """The network on N samples at once, shape (N, d) -> (N, m): the same numbers as
        `jax.vmap(net)(x)` (to rounding), with the width check done once for the batch
        instead of once per sample (twice as fast in a sweep's classifier)."""
        x = jnp.asarray(x)
        if x.ndim != 2 or x.shape[1] != self.n_inputs:
            raise ValueError(f"`x` must have shape (N, {self.n_inputs}); got {x.shape}.")
        net = self.checked()
        if net.metric is None:
            d2 = jnp.sum((x[:, None, :] - net.centres[None]) ** 2, axis=-1)
        else:
            z = x[:, None, :] - net.centres[None]
            z = z * net.metric if net.metric.ndim == 1 else z @ net.metric.T
            d2 = jnp.sum(z**2, axis=-1)
        y = jnp.exp(-d2 / net.widths**2) @ net.weights.T + net.bias
        if net.linear is not None:
            y = y + x @ net.linear.T
        return y

    def __call__(self, x: Float[ArrayLike, " d"]) -> Float[Array, " m"]:
        """**Arguments:** `x`, one input sample, shape (d,).

        **Returns:** y = W φ(x) + b (+ A x with a linear tail), shape (m,).
        """
        x = jnp.asarray(x)
        if x.shape != (self.n_inputs,):
            raise ValueError(f"`x` must have shape ({self.n_inputs},); got {x.shape}.")
        return self.checked()._apply(x)


def rbf_from_centres(
    centres: Float[ArrayLike, "H d"],
    widths: Float[ArrayLike, " *H"],
    n_outputs: int,
    *,
    dtype=None,
    linear: bool = False,
) -> RBFNetwork:
    """An [`RBFNetwork`][] with the given centres and widths and zero weights and bias.

    **Arguments:**

    - `centres`: (H, d).
    - `widths`: scalar or (H,), > 0.
    - `n_outputs`: m ≥ 1.
    - `dtype`: of the weights (default: that of `centres`).
    - `linear`: add a linear tail A, shape (m, d), of zeros.

    **Returns:** the network.
    """
    centres = jnp.asarray(centres)
    if n_outputs < 1:
        raise ValueError(f"`n_outputs` must be >= 1; got {n_outputs}.")
    dtype = centres.dtype if dtype is None else dtype
    return RBFNetwork(
        centres,
        jnp.asarray(widths, dtype),
        jnp.zeros((n_outputs, centres.shape[0]), dtype),
        jnp.zeros((n_outputs,), dtype),
        jnp.zeros((n_outputs, centres.shape[1]), dtype) if linear else None,
    )


def with_metric(net: RBFNetwork, kind: str = "full") -> RBFNetwork:
    """`net` with a distance metric that leaves it unchanged (P = I, or s = 1), as the
    start for gradient training of the metric (see `RBFNetwork.metric`).

    **Arguments:**

    - `net`: an [`RBFNetwork`][] (with or without a metric; an existing one is replaced).
    - `kind`: `"full"` (a (d, d) matrix) or `"diag"` (per-input scales, shape (d,)).

    **Returns:** the network with the identity metric.
    """
    d, dtype = net.n_inputs, net.centres.dtype
    if kind == "full":
        metric = jnp.eye(d, dtype=dtype)
    elif kind == "diag":
        metric = jnp.ones((d,), dtype)
    else:
        raise ValueError(f"`kind` must be 'full' or 'diag'; got {kind!r}.")
    return RBFNetwork(net.centres, net.widths, net.weights, net.bias, net.linear, metric)
