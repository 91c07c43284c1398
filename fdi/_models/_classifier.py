"""The fault classifier (paper sections 5.1, 5.4): a second RBF network that maps the
modelling-error vector (one residual per output) to one score per fault class
(`no_fault` first, then the six faults), trained by RLS on one-hot targets.

Centres by K-means, one shared p-nearest width, RLS with μ = 1 and P(0) = 1e5·I (the
paper's values); the residuals are scaled to [0, 1] by the training data's min/max
(eq. 14) first, so channels in rpm, bar, K and AFR units weigh alike.

Features (`features=`):

- `"raw"` (the paper): the residual vector e itself.
- `"direction"`: a soft-normalised residual, z = e / s (s: a per-channel scale, by
  default the fault-free std of e in the training data), x = z / sqrt(1 + |z|² / κ²).
  Small residuals stay as they are (x ≈ z, so fault-free samples sit near the origin);
  large ones map to radius → κ in their own direction, so a fault twice or ten times as
  large as any trained one lands where the trained ones did: the classifier sees the
  fault's *direction* in residual space, which is what isolates it.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int, PRNGKeyArray

from .._labels import N_CLASSES
from ._kmeans import kmeans, p_nearest_widths
from ._rbf import RBFNetwork, rbf_from_centres
from ._rls import fit_rls
from ._scaling import MinMaxScaler, fit_scaler


class FaultClassifier(eqx.Module):
    """RBF classifier on scaled residual vectors.

    **Fields:**
    - `scaler`: min/max scaling of the residual channels (training data).
    - `net`: `RBFNetwork` from n_channels inputs to `N_CLASSES` scores.
    """

    scaler: MinMaxScaler
    net: RBFNetwork
    feature_scale: Float[Array, " c"] | None = None  # s of the "direction" features
    features: str = eqx.field(default="raw", static=True)
    softness: float = eqx.field(default=3.0, static=True)  # κ of the "direction" features

    def __check_init__(self):
        if self.features not in FEATURES:
            raise ValueError(f"features must be one of {FEATURES}, got {self.features!r}")
        if (self.features == "direction") != (self.feature_scale is not None):
            raise ValueError("feature_scale is required with (and only with) "
                             "features='direction'")

    @property
    def n_channels(self) -> int:
        return self.scaler.lo.shape[0]

    def featurise(self, e: Float[Array, "N c"]) -> Float[Array, "N c"]:
        """The classifier's input features of residual vectors (module docstring)."""
        if self.features == "raw":
            return e
        return _soft_normalise(e, self.feature_scale, self.softness)

    def __call__(self, e: Float[Array, " c"]) -> Float[Array, " classes"]:
        """Scores of one residual vector (raw units)."""
        return self.net(self.scaler.transform(self.featurise(e[None]))[0])


FEATURES = ("raw", "direction")


def _soft_normalise(e, scale, softness):
    z = e / scale
    return z / jnp.sqrt(1.0 + jnp.sum(z * z, axis=-1, keepdims=True) / softness**2)


def classify(clf: FaultClassifier, residuals: Float[ArrayLike, "N c"]) -> Float[Array, "N k"]:
    """Raw classifier outputs for a residual sequence, shape (N, N_CLASSES)."""
    residuals = jnp.asarray(residuals)
    if residuals.ndim != 2 or residuals.shape[1] != clf.n_channels:
        raise ValueError(f"`residuals` must have shape (N, {clf.n_channels}); "
                         f"got {residuals.shape}")
    return clf.net.batch(clf.scaler.transform(clf.featurise(residuals)))


def fit_classifier(
    residuals: Float[ArrayLike, "N c"],
    labels: Int[ArrayLike, " N"],
    hidden: int = 250,
    *,
    key: PRNGKeyArray,
    mu: float = 1.0,
    p0: float = 1e5,
    w0: float = 1e-6,
    p: int = 2,
    n_init: int = 4,
    width_scale: float = 1.0,
    features: str = "raw",
    feature_scale: ArrayLike | None = None,
    softness: float = 3.0,
) -> FaultClassifier:
    """Train the classifier on residual vectors with integer class labels.

    **Arguments:**
    - `residuals`: (N, c) modelling errors (raw units), finite.
    - `labels`: (N,) class indices in [0, N_CLASSES): the target is one-hot.
    - `hidden`: RBF units (≥ 2, ≤ N); the paper chose 250 on its training error.
    - `key`: PRNG key (K-means).
    - `mu`, `p0`, `w0`: RLS forgetting factor, P(0) scale and w(0) scale (paper: 1, 1e5,
      1e-6).
    - `p`: neighbours for the width rule; `width_scale`: a factor on that width.
    - `n_init`: K-means restarts.
    - `features`: `"raw"` (the paper) or `"direction"` (module docstring).
    - `feature_scale`: s of the direction features, shape (c,), > 0; default the std of
      the `no_fault` (label 0) residuals. `softness`: κ > 0.

    **Returns:** a `FaultClassifier`.
    """
    e = jnp.asarray(residuals)
    y = np.asarray(labels)
    if e.ndim != 2 or y.shape != (e.shape[0],):
        raise ValueError(f"`residuals` (N, c) and `labels` (N,) must agree; got {e.shape} and "
                         f"{y.shape}")
    if np.any((y < 0) | (y >= N_CLASSES)):
        raise ValueError(f"`labels` must lie in [0, {N_CLASSES}); got {np.unique(y).tolist()}")
    if not isinstance(hidden, int | np.integer) or not 2 <= hidden <= e.shape[0]:
        raise ValueError(f"`hidden` must be an integer in [2, {e.shape[0]}] (the number of "
                         f"samples); got {hidden!r}")
    if features not in FEATURES:
        raise ValueError(f"`features` must be one of {FEATURES}; got {features!r}")
    if not softness > 0:
        raise ValueError(f"`softness` must be > 0; got {softness!r}")
    fs = None
    if features == "direction":
        if feature_scale is None:
            if not np.any(y == 0):
                raise ValueError("`feature_scale` defaults to the std of the no_fault "
                                 "residuals, but there are none; pass it")
            feature_scale = np.std(np.asarray(e)[y == 0], axis=0)
        fs = jnp.asarray(feature_scale, e.dtype)
        if fs.shape != (e.shape[1],) or not bool(jnp.all(fs > 0)):
            raise ValueError(f"`feature_scale` must be positive with shape ({e.shape[1]},); "
                             f"got {np.asarray(fs).tolist()}")
        e = _soft_normalise(e, fs, softness)
    scaler = fit_scaler(e, name="residuals")
    x = scaler.transform(e)
    centres = kmeans(x, int(hidden), key=key, n_init=n_init).centres
    width = width_scale * p_nearest_widths(centres, p, shared=True)
    net = rbf_from_centres(centres, width, N_CLASSES)
    phi = jax.vmap(lambda r: net.features(r, with_bias=True))(x)
    targets = jax.nn.one_hot(jnp.asarray(y), N_CLASSES, dtype=x.dtype)
    state = fit_rls(phi, targets, mu=mu, p0=p0, w0=w0)
    net = eqx.tree_at(lambda n: (n.weights, n.bias), net,
                      (state.w[:hidden].T, state.w[hidden]))
    return FaultClassifier(scaler, net, fs, features, float(softness))


def classification_accuracy(clf: FaultClassifier, residuals, labels) -> float:
    """Fraction of samples whose largest raw score is the true class (for model choice)."""
    pred = np.asarray(jnp.argmax(classify(clf, residuals), axis=1))
    return float(np.mean(pred == np.asarray(labels)))


def select_hidden(
    train: tuple[ArrayLike, ArrayLike],
    validation: tuple[ArrayLike, ArrayLike],
    candidates=(25, 50, 100, 250),
    *,
    key: PRNGKeyArray,
    **fit_kwargs,
) -> tuple[FaultClassifier, int, dict[int, float]]:
    """Choose the number of hidden units by validation accuracy (ties: fewer units).

    **Returns:** `(classifier, hidden, {hidden: validation accuracy})`."""
    scores: dict[int, float] = {}
    best = None
    for h in candidates:
        clf = fit_classifier(*train, int(h), key=key, **fit_kwargs)
        scores[int(h)] = classification_accuracy(clf, *validation)
        if best is None or scores[int(h)] > scores[best[1]]:
            best = (clf, int(h))
    return best[0], best[1], scores
