"""The detection bands: their shape from fault-free long runs (quantile rule), each
channel widened to its own run maxima on other fault-free runs, their common scale from the
run-level conformal bound on fault-free calibration runs of `calibration_samples` samples
(the longest fault-free run the per-run statement covers)."""

from __future__ import annotations

from .._detection._conformal import conformal_bands, widen_to_run_maxima
from .._detection._thresholds import thresholds_from_fault_free
from ._config import TrainConfig


def fit_bands(cfg: TrainConfig, filtered, filtered_cal, role: dict, cal_role: dict):
    """`(thresholds, quantile_bands, calibration)`: the bands the detector uses (by
    `cfg.band_rule`), the quantile-rule bands, and the conformal calibration record (at
    the calibration maximum: the per-run statement holds for runs of at most
    `calibration_samples` samples).

    `filtered` holds the long runs (index by `role`), `filtered_cal` the width and
    calibration runs (index by `cal_role`, `width:i` and `cal:i`). The conformal base is
    the quantile shape widened per channel to the width runs' maxima (none: the quantile
    shape)."""
    W = cfg.warmup
    shape_idx = [role[f"shape:{j}"] for j in range(cfg.n_shape)]
    quantile_bands = thresholds_from_fault_free(filtered[shape_idx, W:], quantile=cfg.quantile,
                                                margin=cfg.margin)
    base = quantile_bands
    if cfg.n_width_runs:
        width_idx = [cal_role[f"width:{i}"] for i in range(cfg.n_width_runs)]
        base = widen_to_run_maxima(quantile_bands, filtered_cal[width_idx],
                                   n_consecutive=cfg.n_consecutive, warmup=W)
    cal_idx = [cal_role[f"cal:{i}"] for i in range(cfg.n_calibration)]
    calib = conformal_bands(base, filtered_cal[cal_idx], target=cfg.target_far,
                            n_consecutive=cfg.n_consecutive, warmup=W, per_run=True)
    thresholds = calib.thresholds if cfg.band_rule == "conformal" else quantile_bands
    return thresholds, quantile_bands, calib
