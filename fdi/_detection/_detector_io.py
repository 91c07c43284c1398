"""Saving and loading a whole `Detector`: Equinox leaf serialisation plus a JSON side-car.

`save_detector(DIR, detector, meta)` writes two files into the folder `DIR`:

- `DIR/detector.eqx`: every array leaf of the `Detector` (the NARX model and its scalers,
  the bands, the classifier, μ, the isolation threshold) by `eqx.tree_serialise_leaves`
  (NumPy's `.npy` format per leaf; no pickle);
- `DIR/detector.json`: format name and version, the structure needed to rebuild the
  pytree skeleton (model and classifier sizes, lags, `n_consecutive`, `scaled`), every
  leaf's shape and dtype, the values a human wants to read (bands, μ, scaling), the
  caller's `meta`, and the SHA-256 of the leaf file (a mismatched pair is caught).

Both are written to a temporary file in `DIR` and moved into place with `os.replace`,
the leaves first: the side-car exists only once its leaves do, so its presence marks a
complete save (a sweep that caches its detector relies on this).

`load_detector(DIR)` rebuilds the skeleton from the side-car and reads the leaves back
bit for bit. Errors are named: `DetectorNotFoundError` (a `FileNotFoundError`) for a
missing folder or file, `DetectorFormatError` (a `ValueError`) for another format, an
incompatible version, a leaf file that does not match its side-car, or a float64
detector in a process without x64.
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

from .._models._classifier import FaultClassifier
from .._models._serialise import _describe, _like, _rbf_like, _rbf_structure, _scaler_like
from .._models._sidecar import (
    SavedFileNotFoundError,
    SavedFormatError,
    check_leaves,
    read_sidecar,
)
from ._detector import Detector
from ._thresholds import Thresholds

FORMAT_NAME = "mvem-fdi-detector"
FORMAT_VERSION = 1
LEAVES_FILE = "detector.eqx"
SIDECAR_FILE = "detector.json"


class DetectorNotFoundError(SavedFileNotFoundError):
    """No saved detector at the given folder (the folder or one of its two files is
    missing)."""


class DetectorFormatError(SavedFormatError):
    """A saved detector that this library cannot read: another format, an incompatible
    format version, a leaf file that does not match its side-car, or float64 leaves in a
    process without x64."""


def _structure(det: Detector) -> dict:
    _, model_structure, scaling = _describe(det.model)
    clf = None
    if det.classifier is not None:
        clf = _rbf_structure(det.classifier.net) | {"n_channels": det.classifier.n_channels}
        if det.classifier.features != "raw":  # absent for the paper's features (older saves)
            clf |= {"features": det.classifier.features,
                    "softness": float(det.classifier.softness)}
    return {
        "model": model_structure,
        "model_scaling": scaling,
        "n_out": det.thresholds.n_out,
        "classifier": clf,
        "n_consecutive": int(det.n_consecutive),
        "scaled": bool(det.scaled),
    }


def _skeleton(s: dict, dtype) -> Detector:
    model = _like("NARXModel", s["model"], dtype)
    n = s["n_out"]
    thresholds = Thresholds(-jnp.ones((n,), dtype), jnp.ones((n,), dtype))
    clf = None
    if s["classifier"] is not None:
        c = s["classifier"]
        features = c.get("features", "raw")
        fs = jnp.ones((c["n_channels"],), dtype) if features == "direction" else None
        clf = FaultClassifier(_scaler_like(c["n_channels"], dtype), _rbf_like(c, dtype), fs,
                              features, float(c.get("softness", 3.0)))
    return Detector(model, thresholds, clf, jnp.zeros((), dtype), jnp.full((), 0.5, dtype),
                    n_consecutive=int(s["n_consecutive"]), scaled=bool(s["scaled"]))


def _leaf_specs(tree) -> list[dict]:
    return [{"shape": list(np.shape(x)), "dtype": str(x.dtype)}
            for x in jax.tree_util.tree_leaves(tree)]


def save_detector(directory: str | os.PathLike, detector: Detector,
                  meta: dict[str, Any] | None = None) -> Path:
    """Save `detector` into the folder `directory` (created if needed), atomically.

    **Arguments:**

    - `directory`: the folder; `detector.eqx` and `detector.json` are written into it
      (replacing an earlier save).
    - `detector`: a `Detector` with concrete array leaves.
    - `meta`: JSON-serialisable information to keep with it (how it was trained, the
      training seed, the package version, ...); `load_detector` returns it.

    **Returns:** the folder, as a `Path`.
    """
    directory = Path(directory)
    if not isinstance(detector, Detector):
        raise ValueError(f"`detector` must be an fdi.Detector; got {type(detector).__name__}.")
    meta = {} if meta is None else dict(meta)
    try:
        json.dumps(meta, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise ValueError(f"`meta` must be JSON-serialisable: {e}") from None
    leaves = jax.tree_util.tree_leaves(detector)
    if any(isinstance(x, jax.core.Tracer) for x in leaves):
        raise ValueError("`detector` must hold concrete arrays, not tracers (save outside jit).")
    dtypes = sorted({str(x.dtype) for x in leaves})
    structure = _structure(detector)
    directory.mkdir(parents=True, exist_ok=True)
    leaves_path = directory / LEAVES_FILE
    mj.atomic_write(leaves_path, lambda tmp: eqx.tree_serialise_leaves(tmp, detector))
    side = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "dtype": dtypes[0] if len(dtypes) == 1 else dtypes,
        "structure": structure,
        "leaves": _leaf_specs(detector),
        "readable": {  # for people; the leaves are the truth
            "thresholds_lower": np.asarray(detector.thresholds.lower).tolist(),
            "thresholds_upper": np.asarray(detector.thresholds.upper).tolist(),
            "mu": float(detector.mu),
            "isolation_threshold": float(detector.isolation_threshold),
        },
        "meta": meta,
        "leaves_file": LEAVES_FILE,
        "leaves_sha256": hashlib.sha256(leaves_path.read_bytes()).hexdigest(),
    }
    text = json.dumps(side, indent=2, allow_nan=False).encode()
    mj.atomic_write(directory / SIDECAR_FILE, lambda tmp: Path(tmp).write_bytes(text))
    return directory


def read_detector_meta(directory: str | os.PathLike) -> dict:
    """The side-car of a saved detector (checked for format and version), without loading
    the leaves. Raises like `load_detector`."""
    directory = Path(directory)
    if not directory.is_dir():
        raise DetectorNotFoundError(f"no saved detector at {str(directory)!r}: the folder does "
                                    "not exist.")
    info = read_sidecar(directory / LEAVES_FILE, directory / SIDECAR_FILE,
                        format_name=FORMAT_NAME, format_version=FORMAT_VERSION,
                        what="detector", where=str(directory),
                        not_found=DetectorNotFoundError, bad_format=DetectorFormatError)
    return info


def load_detector(directory: str | os.PathLike) -> tuple[Detector, dict]:
    """Load a detector written by `save_detector`, bit for bit.

    **Arguments:**

    - `directory`: the folder given to `save_detector`.

    **Returns:** `(detector, meta)`. Raises `DetectorNotFoundError` naming the missing
    folder or file, and `DetectorFormatError` as described in the module docstring.
    """
    directory = Path(directory)
    info = read_detector_meta(directory)
    data = check_leaves(directory / LEAVES_FILE, info, bad_format=DetectorFormatError)
    specs = info["leaves"]
    if (any(s["dtype"] == "float64" for s in specs)
            and jnp.result_type(float) != jnp.float64):
        raise DetectorFormatError(
            f"{str(directory)!r} holds a float64 detector; enable float64 before loading "
            '(jax.config.update("jax_enable_x64", True)) or it would lose precision.')
    try:
        like = _skeleton(info["structure"], jnp.float64 if jnp.result_type(float) ==
                         jnp.float64 else jnp.float32)
    except (KeyError, TypeError, ValueError) as e:
        raise DetectorFormatError(f"side-car of {str(directory)!r} has a bad structure: "
                                  f"{e}") from None
    leaves, treedef = jax.tree_util.tree_flatten(like)
    if len(leaves) != len(specs):
        raise DetectorFormatError(
            f"side-car of {str(directory)!r} lists {len(specs)} leaves but its structure "
            f"gives {len(leaves)}.")
    # The skeleton takes each leaf's own recorded shape and dtype, so mixed dtypes load too.
    like = jax.tree_util.tree_unflatten(
        treedef, [jnp.zeros(tuple(s["shape"]), s["dtype"]) for s in specs])
    det = eqx.tree_deserialise_leaves(io.BytesIO(data), like)
    for x, s in zip(jax.tree_util.tree_leaves(det), specs):
        if list(np.shape(x)) != s["shape"] or str(x.dtype) != s["dtype"]:
            raise DetectorFormatError(
                f"leaf file of {str(directory)!r} does not match its side-car (a leaf has "
                f"shape {list(np.shape(x))} {x.dtype}, expected {s['shape']} {s['dtype']}).")
    return det, info.get("meta", {})
