"""NARX regressors with configurable lags, and picking the model's columns from a dataset.

A regressor for the prediction of y(k) is

    x(k) = [u(k − a_1), …, u(k − a_p), y(k − b_1), …, y(k − b_q)]

with input lags a (≥ 0) and output lags b (≥ 1); each u(·) contributes all n_u input
channels and each y(·) all n_y output channels, in column order, lag blocks in the order
given. So x has n_u·p + n_y·q entries.

The paper (section 4.3) says the regressor is "first order for process input and second
order for process output" and also that "the RBF model has 16 inputs". With 2 inputs and 4
outputs these cannot both hold, so two named presets are provided:

- `"paper_text"`: input lags (1,), output lags (1, 2): u(k−1), y(k−1), y(k−2); 2 + 8 = 10.
- `"paper_16"`: input lags (1, 2), output lags (1, 2, 3); 4 + 12 = 16. This is the text's
  orders read as one-step-ahead prediction y(k+1) = f(u(k), u(k−1), y(k), y(k−1), y(k−2)),
  i.e. "first order" = the current value and one delay, "second order" = the current
  value and two delays, shifted by one sample so that nothing at time k is used to
  predict y(k). It is the only reading with lags starting at one that gives 16.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._scaling import _as_2d

# Column names of the project's dataset format (CSV/NPZ); see docs/architecture.md.
DEFAULT_INPUT_COLUMNS = ("throttle_deg", "fuel_kg_s")
DEFAULT_OUTPUT_COLUMNS = ("speed_rpm", "pressure_bar", "temperature_k", "afr")

_PRESETS = {
    "paper_text": ((1,), (1, 2)),
    "paper_16": ((1, 2), (1, 2, 3)),
}


@dataclasses.dataclass(frozen=True)
class RegressorSpec:
    """Which lags of the inputs and outputs form the regressor (hashable, so it can be a
    static field of a model).

    **Arguments:**

    - `input_lags`: distinct integers ≥ 0 (0 = direct feed-through of u(k)); may be empty.
    - `output_lags`: distinct integers ≥ 1, non-empty for a dynamic (NARX) model.

    Build a named one with `RegressorSpec.preset("paper_text")` or `"paper_16"`.
    """

    input_lags: tuple[int, ...]
    output_lags: tuple[int, ...]

    def __post_init__(self):
        for name, lags, lo in (
            ("input_lags", self.input_lags, 0),
            ("output_lags", self.output_lags, 1),
        ):
            lags = tuple(int(v) for v in lags)
            if any(v < lo for v in lags) or len(set(lags)) != len(lags):
                raise ValueError(f"`{name}` must be distinct integers >= {lo}; got {lags}.")
            object.__setattr__(self, name, lags)
        if not self.output_lags:
            raise ValueError("`output_lags` must hold at least one lag (>= 1).")

    @classmethod
    def preset(cls, name: str) -> RegressorSpec:
        """The named lag configurations `"paper_text"` and `"paper_16"` (module docstring)."""
        if name not in _PRESETS:
            raise ValueError(f"`spec` must be one of {sorted(_PRESETS)}; got {name!r}.")
        return cls(*_PRESETS[name])

    @property
    def max_lag(self) -> int:
        """Largest lag: the number of leading samples with no full regressor, and the
        number of initial outputs a free run needs."""
        return max(self.input_lags + self.output_lags)

    @property
    def max_output_lag(self) -> int:
        return max(self.output_lags)

    def n_regressors(self, n_inputs: int, n_outputs: int) -> int:
        """Length of x for n_u inputs and n_y outputs."""
        return n_inputs * len(self.input_lags) + n_outputs * len(self.output_lags)


def as_spec(spec: str | RegressorSpec) -> RegressorSpec:
    """A preset name or a [`RegressorSpec`][] -> a [`RegressorSpec`][]."""
    if isinstance(spec, RegressorSpec):
        return spec
    if isinstance(spec, str):
        return RegressorSpec.preset(spec)
    raise ValueError(f"`spec` must be a RegressorSpec or one of {sorted(_PRESETS)}; got {spec!r}.")


def _lagged(x: Array, lags: Sequence[int], max_lag: int) -> Array:
    """Rows k = max_lag..N−1 of [x(k − l) for l in lags], shape (N − max_lag, c·len(lags))."""
    n = x.shape[0]
    if not lags:
        return jnp.zeros((n - max_lag, 0), x.dtype)
    return jnp.concatenate([x[max_lag - lag : n - lag] for lag in lags], axis=1)


def input_regressors(spec: RegressorSpec, u: Float[Array, "N nu"]) -> Float[Array, "M pu"]:
    """The input part of the regressor for k = max_lag..N−1 (known in advance in a free
    run)."""
    return _lagged(u, spec.input_lags, spec.max_lag)


def output_regressors_from_history(
    spec: RegressorSpec, history: Float[Array, "L ny"]
) -> Float[Array, " py"]:
    """The output part of one regressor from a history buffer with history[j] = y(k−1−j),
    L = spec.max_output_lag."""
    return history[jnp.asarray(spec.output_lags) - 1].reshape(-1)


def build_regressors(
    spec: str | RegressorSpec, u: Float[ArrayLike, "N nu"], y: Float[ArrayLike, "N ny"]
) -> tuple[Float[Array, "M p"], Float[Array, "M ny"]]:
    """Regressor matrix and targets for one-step (series-parallel) prediction.

    **Arguments:**

    - `spec`: a [`RegressorSpec`][] or a preset name.
    - `u`: inputs, shape (N, n_u).
    - `y`: outputs, shape (N, n_y), the same N.

    **Returns:** `(X, Y)` with X of shape (N − max_lag, p) whose row j is the regressor
    x(k) for k = max_lag + j (see the module docstring), and Y = y[max_lag:].
    """
    spec = as_spec(spec)
    u = _as_2d("u", u)
    y = _as_2d("y", y)
    if u.shape[0] != y.shape[0]:
        raise ValueError(
            f"`u` and `y` must have the same number of samples; got {u.shape[0]} and {y.shape[0]}."
        )
    if u.shape[0] <= spec.max_lag:
        raise ValueError(
            f"`u`/`y` have {u.shape[0]} samples; need more than the largest lag ({spec.max_lag})."
        )
    dtype = jnp.result_type(u.dtype, y.dtype)
    u, y = u.astype(dtype), y.astype(dtype)
    x = jnp.concatenate(
        [_lagged(u, spec.input_lags, spec.max_lag), _lagged(y, spec.output_lags, spec.max_lag)],
        axis=1,
    )
    return x, y[spec.max_lag :]


def stack_columns(data: Mapping[str, ArrayLike], names: Sequence[str]) -> Array:
    """Stack the named 1-D columns of a dataset (a dict, an `np.load` NPZ, …) into
    an (N, len(names)) array.

    **Arguments:**

    - `data`: mapping from column name to a 1-D array of N samples.
    - `names`: the columns wanted, in order (e.g. `DEFAULT_INPUT_COLUMNS`).

    **Returns:** the stacked array. Raises a ValueError listing any missing columns and
    those present, or naming a column of the wrong shape or length.
    """
    missing = [n for n in names if n not in data]
    if missing:
        raise ValueError(
            f"`data` is missing the column(s) {missing} that the model needs; it has "
            f"{sorted(data.keys())}."
        )
    cols = [np.asarray(data[n]) for n in names]
    for n, c in zip(names, cols):
        if c.ndim != 1 or c.shape[0] != cols[0].shape[0]:
            raise ValueError(
                f"column `{n}` of `data` must be 1-D with {cols[0].shape[0]} samples; "
                f"got shape {c.shape}."
            )
    return jnp.asarray(np.stack(cols, axis=1))
