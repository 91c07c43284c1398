"""The detection bands: their shape from fault-free long runs (quantile rule), their scale
from the run-level conformal bound on fault-free calibration runs."""

from __future__ import annotations

from .._detection._conformal import conformal_bands
from .._detection._thresholds import thresholds_from_fault_free
from ._config import TrainConfig


def fit_bands(cfg: TrainConfig, filtered, filtered_short, role: dict, srole: dict):
    """`(thresholds, quantile_bands, calibration)`: the bands the detector uses (by
    `cfg.band_rule`), the quantile-rule bands, and the conformal calibration record."""
    W = cfg.warmup
    shape_idx = [role[f"shape:{j}"] for j in range(cfg.n_shape)]
    quantile_bands = thresholds_from_fault_free(filtered[shape_idx, W:], quantile=cfg.quantile,
                                                margin=cfg.margin)
    cal_idx = [srole[f"cal:{i}"] for i in range(cfg.n_calibration)]
    calib = conformal_bands(quantile_bands, filtered_short[cal_idx], target=cfg.target_far,
                            n_consecutive=cfg.n_consecutive, warmup=W)
    thresholds = calib.thresholds if cfg.band_rule == "conformal" else quantile_bands
    return thresholds, quantile_bands, calib
