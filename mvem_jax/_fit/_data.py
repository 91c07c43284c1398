"""The record a fit runs on: reading a dataset's columns and validating them (finite,
equally spaced, healthy), and the per-output weights (part of `fit_parameters`)."""

from __future__ import annotations

import csv
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from .._checks import check_fuel, check_throttle
from .._measurement import OUTPUT_NAMES

INPUT_COLUMNS = ("time_s", "throttle_deg", "fuel_kg_s")
OUTPUT_COLUMNS = ("speed_rpm", "pressure_bar", "temperature_k", "afr")
REQUIRED_COLUMNS = INPUT_COLUMNS + OUTPUT_COLUMNS

# --------------------------------------------------------------------------- data


def read_log(path) -> dict[str, np.ndarray]:
    """A recorded log: `.npz`, or a `.csv` with at least the columns `time_s, throttle_deg,
    fuel_kg_s, speed_rpm, pressure_bar, temperature_k, afr` (unlike `read_dataset`, a log
    need not carry the true_* and fault columns; other columns are kept as they are)."""
    path = Path(path)
    if not path.exists():
        raise ValueError(f"data: dataset {str(path)!r} does not exist")
    if path.suffix == ".npz":
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    if path.suffix != ".csv":
        raise ValueError(f"data: {str(path)!r}: the suffix must be .csv or .npz")
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
        header = [h.strip() for h in (reader.fieldnames or [])]
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        raise ValueError(f"data: dataset {str(path)!r} is missing column(s) {missing}; "
                         f"fitting needs {list(REQUIRED_COLUMNS)}")
    out: dict[str, np.ndarray] = {}
    for raw in reader.fieldnames or []:
        name = raw.strip()
        values = [r[raw] for r in rows]
        if name in REQUIRED_COLUMNS:
            try:
                out[name] = np.array([float(v) for v in values])
            except (TypeError, ValueError):
                raise ValueError(f"data: column {name!r} of {str(path)!r} has a "
                                 "non-numeric value") from None
        else:
            out[name] = np.array(values)
    return out


def _prepare_data(data) -> dict[str, np.ndarray | float]:
    """Validate the record: required columns, finite values, equal time steps, healthy."""
    if isinstance(data, str | Path):
        data = read_log(data)
    elif hasattr(data, "y_meas") and hasattr(data, "time_s"):  # a Trajectory
        from .._io import trajectory_columns

        data = trajectory_columns(data)
    if not isinstance(data, Mapping):
        raise ValueError("data must be a path, a dict of columns or a Trajectory")
    missing = [c for c in REQUIRED_COLUMNS if c not in data]
    if missing:
        raise ValueError(f"data is missing column(s) {missing}; fitting needs "
                         f"{list(REQUIRED_COLUMNS)}")
    cols = {c: np.asarray(data[c], dtype=float) for c in REQUIRED_COLUMNS}
    n = cols["time_s"].shape
    for c, v in cols.items():
        if v.ndim != 1 or v.shape != n:
            raise ValueError(f"data: column {c!r} must be 1-D of the length of time_s {n}, "
                             f"got shape {v.shape}")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"data: column {c!r} has non-finite values at rows "
                             f"{np.flatnonzero(~np.isfinite(v))[:5].tolist()}")
    if n[0] < 2:
        raise ValueError(f"data: the dataset is too short ({n[0]} samples; need >= 2)")
    t = cols["time_s"]
    steps = np.diff(t)
    dt = float(np.mean(steps))
    if dt <= 0 or np.max(np.abs(steps - dt)) > 1e-6 * max(dt, 1.0):
        raise ValueError("data: time_s must be increasing and equally spaced (steps between "
                         f"{steps.min()} and {steps.max()} s)")
    if "fault" in data:
        labels = np.asarray(data["fault"]).astype(str)
        bad = np.flatnonzero(labels != "no_fault")
        if bad.size:
            raise ValueError(f"data: {bad.size} sample(s) carry a fault label (first at row "
                             f"{int(bad[0])}: {str(labels[bad[0]])!r}); fit on healthy data "
                             "only (`mvem-fdi fit --healthy-only` keeps the samples before "
                             "the first fault)")
    check_throttle(cols["throttle_deg"], "data column throttle_deg")
    check_fuel(cols["fuel_kg_s"], "data column fuel_kg_s")
    return {**cols, "dt": dt}


def _weights(weights) -> np.ndarray:
    if weights is None:
        return np.ones(4)
    if isinstance(weights, Mapping):
        unknown = sorted(set(weights) - set(OUTPUT_NAMES))
        if unknown:
            raise ValueError(f"weights: unknown output(s) {unknown}; outputs: {OUTPUT_NAMES}")
        w = np.array([float(weights.get(k, 1.0)) for k in OUTPUT_NAMES])
    else:
        w = np.asarray(weights, float)
    if w.shape != (4,) or not np.all(np.isfinite(w)) or np.any(w < 0) or not np.any(w > 0):
        raise ValueError(f"weights: 4 finite values >= 0, not all 0, one per output "
                         f"{OUTPUT_NAMES}; got {weights!r}")
    return w
