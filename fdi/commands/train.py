"""`mvem-fdi train`: train the detector of `reproduce` (`fdi.train_detector`) and save it
(`fdi.save_detector`) with `train.json`, the record of how it was made."""

from __future__ import annotations

import argparse
import dataclasses
import time

import fdi
import mvem_jax as mj

from ._argtypes import SEED
from ._runtime import configure

TRAIN_JSON = "train.json"


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register `mvem-fdi train` on an `argparse` subparsers object."""
    t = subparsers.add_parser(
        "train", help="train the detector and save it (for `mvem-fdi diagnose`)",
        description="Train the detector of `mvem-fdi reproduce` (independent RBF model, "
                    "conformal bands, fault classifier) on the simulator's closed loop and "
                    "save it into --out: detector.eqx and detector.json (fdi.save_detector) "
                    "and train.json (the data roles and seeds, the band calibration and the "
                    "run length its false-alarm statement covers, the model and classifier "
                    "selection, the configuration and the package version).")
    t.add_argument("--out", required=True, help="output directory (created if missing)")
    t.add_argument("--quick", action="store_true",
                   help="a smaller configuration (one model candidate, one classifier "
                        "variant, fewer hold-out runs), same protocol")
    t.add_argument("--seed", type=SEED, default=0, help="PRNG seed (an integer >= 0): every "
                   "data role's seeds derive from it")
    t.set_defaults(func=run)
    return t


def train_record(tr: fdi.TrainedDetector, *, quick: bool, wall_s: float | None = None
                 ) -> dict:
    """The JSON record of a trained detector (`train.json`, and the detector's meta)."""
    cfg, cal = tr.config, tr.calibration
    info = tr.model_info
    return {
        "version": mj.__version__,
        "seed": tr.seed,
        "quick": bool(quick),
        "dt": cfg.dt,
        "config": dataclasses.asdict(cfg),
        "data_roles": fdi.data_roles(cfg, tr.seed, 0),
        "band_calibration": dict(
            cal.summary(), rule=cfg.band_rule, run_length_s=cal.run_length * cfg.dt,
            thresholds_lower=[float(v) for v in tr.thresholds.lower],
            thresholds_upper=[float(v) for v in tr.thresholds.upper]),
        "model_selection": {k: info[k] for k in ("method", "training", "hidden", "spec",
                                                 "width_scale", "linear_tail", "rls_mu",
                                                 "candidates", "training_seed",
                                                 "selection_seeds", "test_seeds",
                                                 "mae_scaled", "mae_scaled_worst",
                                                 "protocol")},
        "classifier_selection": {"chosen": tr.classifier_chosen,
                                 "hidden": tr.hidden_classifier,
                                 "comparison": tr.classifier_comparison},
        "timings_s": {"total": wall_s} if wall_s is not None else {},
    }


def run(args) -> int:
    configure()
    out = mj.output_dir(args.out)
    cfg = fdi.TrainConfig.quick() if args.quick else fdi.TrainConfig()
    t0 = time.perf_counter()
    tr = fdi.train_detector(cfg, args.seed, progress=fdi.StageLog(fdi.TRAIN_STAGES))
    record = train_record(tr, quick=args.quick, wall_s=time.perf_counter() - t0)
    meta = {k: record[k] for k in ("version", "seed", "quick", "dt")}
    meta["band_calibration"] = record["band_calibration"]
    fdi.save_detector(out, tr.detector, meta)
    mj.write_json(out / TRAIN_JSON, record)
    cal = tr.calibration
    run_txt = (f"P(any false alarm in a fault-free run of <= {cal.run_length} samples) <= "
               f"{cal.run_bound:.2e}" if cal.run_bound is not None else
               "no per-run statement")
    print(f"wrote {out / 'detector.eqx'}, {out / 'detector.json'} and {out / TRAIN_JSON} "
          f"({run_txt})")
    return 0
