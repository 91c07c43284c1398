"""Saving and loading models: Equinox leaf serialisation plus a small JSON side-car.

`save_model("m.eqx", model, hyper)` writes two files:

- `m.eqx`: the array leaves (`eqx.tree_serialise_leaves`, NumPy's `.npy` format; no pickle);
- `m.eqx.json`: format name and version, the model kind, dtype and shapes (enough to
  rebuild the pytree skeleton), the lags, the scaling (also readable by humans), the
  user's hyper-parameters, and the SHA-256 of the leaf file (so a mismatched pair is
  caught).

Each file is written to a temporary file in the same folder and moved into place with
`os.replace` (atomic on POSIX and Windows), the leaves first: a reader never sees a
half-written file, and a side-car only exists once its leaves do.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import mvem_jax as mj

from ._narx import NARXModel
from ._rbf import RBFNetwork
from ._regressors import RegressorSpec
from ._scaling import MinMaxScaler
from ._sidecar import SavedFormatError, check_leaves, read_sidecar

FORMAT_NAME = "mvem-fdi-model"
FORMAT_VERSION = 1


def _sidecar(path: Path) -> Path:
    return path.with_name(path.name + ".json")


def _rbf_structure(net: RBFNetwork) -> dict:
    s = {
        "hidden": net.n_hidden,
        "n_regressors": net.n_inputs,
        "n_outputs": net.n_outputs,
        "widths_shape": list(net.widths.shape),
        "linear": net.linear is not None,
    }
    if net.metric is not None:  # only then, so side-cars of metric-free models are unchanged
        s["metric_shape"] = list(net.metric.shape)
    return s


def _rbf_like(s: dict, dtype) -> RBFNetwork:
    h, d, m = s["hidden"], s["n_regressors"], s["n_outputs"]
    return RBFNetwork(
        jnp.zeros((h, d), dtype),
        jnp.ones(tuple(s["widths_shape"]), dtype),
        jnp.zeros((m, h), dtype),
        jnp.zeros((m,), dtype),
        # Side-cars written before the linear tail existed have no "linear" key: no tail.
        jnp.zeros((m, d), dtype) if s.get("linear", False) else None,
        # Side-cars without "metric_shape": the Euclidean distance (no metric).
        jnp.zeros(tuple(s["metric_shape"]), dtype) if s.get("metric_shape") else None,
    )


def _scaler_like(n: int, dtype) -> MinMaxScaler:
    return MinMaxScaler(jnp.zeros((n,), dtype), jnp.zeros((n,), dtype))


def _describe(model) -> tuple[str, dict, dict]:
    if isinstance(model, NARXModel):
        structure = _rbf_structure(model.net) | {
            "n_inputs": model.n_inputs,
            "input_lags": list(model.spec.input_lags),
            "output_lags": list(model.spec.output_lags),
        }
        scaling = {
            "u_lo": np.asarray(model.u_scaler.lo).tolist(),
            "u_hi": np.asarray(model.u_scaler.hi).tolist(),
            "y_lo": np.asarray(model.y_scaler.lo).tolist(),
            "y_hi": np.asarray(model.y_scaler.hi).tolist(),
        }
        return "NARXModel", structure, scaling
    if isinstance(model, RBFNetwork):
        return "RBFNetwork", _rbf_structure(model), {}
    if isinstance(model, MinMaxScaler):
        return (
            "MinMaxScaler",
            {"n": int(model.lo.shape[0])},
            {
                "lo": np.asarray(model.lo).tolist(),
                "hi": np.asarray(model.hi).tolist(),
            },
        )
    raise ValueError(
        f"`model` must be a NARXModel, RBFNetwork or MinMaxScaler; got {type(model).__name__}."
    )


def _like(kind: str, s: dict, dtype):
    if kind == "NARXModel":
        spec = RegressorSpec(tuple(s["input_lags"]), tuple(s["output_lags"]))
        return NARXModel(
            _rbf_like(s, dtype),
            _scaler_like(s["n_inputs"], dtype),
            _scaler_like(s["n_outputs"], dtype),
            spec,
        )
    if kind == "RBFNetwork":
        return _rbf_like(s, dtype)
    if kind == "MinMaxScaler":
        return _scaler_like(s["n"], dtype)
    raise ValueError(f"saved model has unknown kind {kind!r}.")


def save_model(path: str | os.PathLike, model, hyper: dict[str, Any] | None = None) -> Path:
    """Save `model` to `path` (leaves) and `path + ".json"` (side-car), atomically.

    **Arguments:**

    - `path`: the leaf file, e.g. `"model.eqx"`; its folder must exist.
    - `model`: a [`NARXModel`][], [`RBFNetwork`][] or [`MinMaxScaler`][] with concrete
      arrays of one floating dtype.
    - `hyper`: JSON-serialisable hyper-parameters to keep with it (hidden units, μ, the
      training seed, …).

    **Returns:** the path of the leaf file.
    """
    path = Path(path)
    hyper = {} if hyper is None else dict(hyper)
    try:
        json.dumps(hyper)
    except TypeError as e:
        raise ValueError(f"`hyper` must be JSON-serialisable: {e}") from None
    kind, structure, scaling = _describe(model)
    dtypes = {str(x.dtype) for x in jax.tree_util.tree_leaves(model)}
    if len(dtypes) != 1:
        raise ValueError(f"`model` must have one dtype throughout; has {sorted(dtypes)}.")
    if not path.parent.is_dir():
        raise FileNotFoundError(f"folder {str(path.parent)!r} for `path` does not exist.")

    mj.atomic_write(path, lambda tmp: eqx.tree_serialise_leaves(tmp, model))
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    meta = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "kind": kind,
        "dtype": dtypes.pop(),
        "structure": structure,
        "scaling": scaling,
        "hyper": hyper,
        "leaves_file": path.name,
        "leaves_sha256": digest,
    }
    text = json.dumps(meta, indent=2, allow_nan=False).encode()
    mj.atomic_write(_sidecar(path), lambda tmp: Path(tmp).write_bytes(text))
    return path


def load_model(path: str | os.PathLike):
    """Load a model written by [`save_model`][], bit for bit.

    **Arguments:**

    - `path`: the leaf file given to [`save_model`][].

    **Returns:** `(model, hyper)`. Raises `SavedFileNotFoundError` (a FileNotFoundError)
    naming the missing file, and `SavedFormatError` (a ValueError) for another format, an
    incompatible format version, a leaf file that does not match its side-car, or a
    float64 model in a process without x64 enabled (it would be silently rounded to
    float32).
    """
    path = Path(path)
    meta = read_sidecar(path, _sidecar(path), format_name=FORMAT_NAME,
                        format_version=FORMAT_VERSION, what="model", where=str(path))
    data = check_leaves(path, meta)
    dtype = jnp.dtype(meta["dtype"])
    if dtype == jnp.float64 and jnp.result_type(float) != jnp.float64:
        raise SavedFormatError(
            f"{str(path)!r} holds a float64 model; enable float64 before loading "
            '(jax.config.update("jax_enable_x64", True)) or it would lose precision.'
        )
    like = _like(meta["kind"], meta["structure"], dtype)
    model = eqx.tree_deserialise_leaves(io.BytesIO(data), like)
    return model, meta["hyper"]
