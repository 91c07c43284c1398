"""The checks a recorded engine log passes before a detector reads it.

A log is a table with the dataset columns that `mvem-fdi simulate` writes: `time_s` [s],
`throttle_deg` [deg], `fuel_kg_s` [kg/s] (the ECU's fuel command), `speed_rpm` [rpm],
`pressure_bar` [bar], `temperature_k` [K] and `afr` [-]; other columns are ignored. Every
failure is one `LogError` (a `ValueError`) whose one-line message names the column or the
data row (rows count from 0, the first line after a CSV's header).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from .._detection._detector import Detector

INPUT_COLUMNS = ("throttle_deg", "fuel_kg_s")
OUTPUT_COLUMNS = ("speed_rpm", "pressure_bar", "temperature_k", "afr")
LOG_COLUMNS = ("time_s", *INPUT_COLUMNS, *OUTPUT_COLUMNS)
# what a value far outside the model's range most likely is (a unit slip)
UNIT_HINTS = {"throttle_deg": "radians", "fuel_kg_s": "g/s", "speed_rpm": "rad/s",
              "pressure_bar": "kPa", "temperature_k": "degrees C", "afr": "lambda"}
SPACING_RTOL = 1e-3  # relative tolerance on each time step against the detector's dt


class LogError(ValueError):
    """A log the detector cannot read: the message names the column or row."""


def accepted_ranges(det: Detector) -> dict[str, tuple[float, float]]:
    """Per column, the values the detector accepts: within a factor 3 of the model's
    training range, [lo/3, 3·hi] (a large sensor fault stays inside; a value in another
    unit, e.g. a pressure in kPa, a speed in rad/s or a temperature in degrees C, falls
    outside)."""
    out = {}
    for names, sc in ((INPUT_COLUMNS, det.model.u_scaler), (OUTPUT_COLUMNS,
                                                             det.model.y_scaler)):
        lo, hi = np.asarray(sc.lo, float), np.asarray(sc.hi, float)
        for name, a, b in zip(names, lo, hi):
            span = b - a
            low = a / 3.0 if a > 0 else a - 2.0 * span
            high = 3.0 * b if b > 0 else b + 2.0 * span
            out[name] = (float(low), float(high))
    return out


def commission_samples(commission_s: float, dt: float) -> int:
    """The number of commissioning samples in the first `commission_s` seconds."""
    c = float(commission_s)
    if not np.isfinite(c) or c < 0:
        raise LogError(f"commission_s must be a finite number >= 0 (seconds), got "
                       f"{commission_s!r}")
    return int(round(c / float(dt)))


def check_log(log: Mapping, det: Detector, *, dt: float, commission_s: float = 0.0
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Check a log for `det` sampled every `dt` seconds.

    **Returns:** `(time_s (N,), u (N, 2), y (N, 4))` as float arrays (inputs throttle and
    fuel command, outputs speed, pressure, temperature, AFR).

    **Raises:** `LogError` for a missing column, a non-numeric or non-finite value, time
    that does not increase, a sample spacing other than `dt`, a value outside the
    detector's accepted range (`accepted_ranges`), or a log not longer than the model's
    lags plus the commissioning.
    """
    if not isinstance(log, Mapping):
        raise LogError(f"the log must be a mapping of columns, got {type(log).__name__}")
    missing = [c for c in LOG_COLUMNS if c not in log]
    if missing:
        raise LogError(f"the log is missing column(s) {missing}; a log has "
                       f"{', '.join(LOG_COLUMNS)}")
    cols = {}
    for c in LOG_COLUMNS:
        try:
            v = np.asarray(log[c], dtype=float)
        except (TypeError, ValueError):
            raise LogError(f"column {c!r} holds a non-numeric value") from None
        if v.ndim != 1:
            raise LogError(f"column {c!r} must be one value per row, got shape {v.shape}")
        cols[c] = v
    n = cols["time_s"].shape[0]
    for c, v in cols.items():
        if v.shape[0] != n:
            raise LogError(f"column {c!r} has {v.shape[0]} rows but time_s has {n}")
        bad = np.flatnonzero(~np.isfinite(v))
        if bad.size:
            raise LogError(f"column {c!r} has a missing or non-finite value at row "
                           f"{int(bad[0])} ({bad.size} such rows)")
    t = cols["time_s"]
    if n >= 2:
        steps = np.diff(t)
        bad = np.flatnonzero(steps <= 0)
        if bad.size:
            k = int(bad[0]) + 1
            raise LogError(f"time_s does not increase at row {k} ({t[k - 1]!r} s then "
                           f"{t[k]!r} s)")
        bad = np.flatnonzero(np.abs(steps - dt) > SPACING_RTOL * dt)
        if bad.size:
            k = int(bad[0]) + 1
            raise LogError(f"time_s steps by {steps[k - 1]:.6g} s at row {k}; this detector "
                           f"samples every {dt:g} s (resample the log)")
    for c, (low, high) in accepted_ranges(det).items():
        v = cols[c]
        bad = np.flatnonzero((v < low) | (v > high))
        if bad.size:
            k = int(bad[0])
            raise LogError(f"column {c!r} holds {v[k]:.6g} at row {k}, outside the range "
                           f"this detector accepts [{low:.4g}, {high:.4g}] (is it in "
                           f"{UNIT_HINTS[c]}?)")
    n_comm = commission_samples(commission_s, dt)
    need = det.model.max_lag + n_comm + 1
    if n < need:
        raise LogError(f"the log has {n} rows; this detector needs at least {need} (its "
                       f"model's lags {det.model.max_lag} + commissioning {n_comm} + 1)")
    u = np.stack([cols[c] for c in INPUT_COLUMNS], axis=1)
    y = np.stack([cols[c] for c in OUTPUT_COLUMNS], axis=1)
    return t, u, y
