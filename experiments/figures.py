"""The figures the README and the documentation show, regenerated from the current pipeline.

    python -m experiments.figures --out docs            # the full runs
    python -m experiments.figures --out docs --quick    # the smoke configurations

- `fig25_filtered_errors.png`: `mvem-fdi reproduce` (Fig. 25 of its report: filtered
  prediction errors of the Table 4 sequence, the bands and the alarm);
- `detector_design.png`: `mvem-fdi design` (its `design.png`: delay per fault, delay
  against FAR).

Beside them, `figures.json` records for each figure the command, seed, quick flag, the
training configuration and the defaults it ran with (integrator, engine parameters, PID
gains), the package version and the PNG's SHA-256; `tests/test_figures.py` fails when a
shipped figure's record differs from the current defaults or from the file.

This is a study of a checkout (the figures live in its `docs/`), not a command of the
installed package.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import shutil
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

import fdi
import mvem_jax as mj
from fdi.commands import design, reproduce

RECORD = "figures.json"
FIGURES = ("fig25_filtered_errors.png", "detector_design.png")


def _digest(tree) -> str:
    h = hashlib.sha256()
    for leaf in jax.tree.leaves(tree):
        h.update(np.asarray(leaf, dtype=np.float64).tobytes())
    return h.hexdigest()[:16]


def current_defaults() -> dict:
    """The library defaults a figure depends on beyond its training configuration."""
    return {"integrator": repr(mj.Integrator()),
            "engine_params_sha256": _digest(mj.EngineParams()),
            "pid_gains": {k: float(getattr(mj.paper_gains(), k))
                          for k in ("kp", "ti", "td", "setpoint")}}


def reproduce_config(quick: bool) -> fdi.TrainConfig:
    """The configuration `mvem-fdi reproduce [--quick]` trains with."""
    return fdi.TrainConfig.quick() if quick else fdi.TrainConfig()


def design_protocol() -> dict:
    """The sweep settings of `mvem-fdi design`."""
    return {"n_samples": design.N_SAMPLES, "onset": design.ONSET, "duration": design.DURATION,
            "fractions": list(design.FRACTIONS), "safety": design.SAFETY,
            "target_sweep": list(design.TARGET_SWEEP)}


def expected_settings(name: str, quick: bool) -> dict:
    """What the record of figure `name` must say when made today (`quick` or full)."""
    if name == "fig25_filtered_errors.png":
        cfg, extra = reproduce_config(quick), {}
    elif name == "detector_design.png":
        cfg, extra = design.train_config(quick), {"protocol": design_protocol()}
    else:
        raise ValueError(f"name must be one of {FIGURES}, got {name!r}")
    return {"train_config": json.loads(json.dumps(dataclasses.asdict(cfg))),
            "defaults": current_defaults(), **extra}


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def main(*, out_dir="docs", quick: bool = False, seed: int = 0, verbose: bool = True) -> dict:
    """Run `reproduce` and `design`, copy their figures into `out_dir` and write the record
    `out_dir/figures.json`. Returns the record."""
    jax.config.update("jax_enable_x64", True)
    out = mj.output_dir(out_dir)
    flag = " --quick" if quick else ""
    record = {"version": mj.__version__,
              "command": f"python -m experiments.figures --out {out_dir}{flag}", "figures": {}}
    with tempfile.TemporaryDirectory(prefix="mvem-fdi-figures-") as tmp:
        runs = (("fig25_filtered_errors.png", "reproduce", "fig25_filtered_errors.png",
                 lambda d: reproduce.main(quick=quick, seed=seed, out_dir=d, verbose=verbose)),
                ("detector_design.png", "design", "design.png",
                 lambda d: design.main(quick=quick, seed=seed, out_dir=d, verbose=verbose)))
        for name, command, made, run in runs:
            t0 = time.perf_counter()
            d = Path(tmp) / command
            run(d)
            shutil.copyfile(d / made, out / (name + ".tmp"))
            (out / (name + ".tmp")).replace(out / name)
            record["figures"][name] = {
                "command": f"mvem-fdi {command} --seed {seed}{flag}", "file": made,
                "seed": seed, "quick": quick, **expected_settings(name, quick),
                "sha256": sha256(out / name)}
            if verbose:
                print(f"{name}: {command} ({time.perf_counter() - t0:.1f} s)")
    tmp_rec = out / (RECORD + ".tmp")
    tmp_rec.write_text(json.dumps(record, indent=2) + "\n")
    tmp_rec.replace(out / RECORD)
    return record


def cli(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.figures", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="docs", help="folder of the figures (default: docs)")
    p.add_argument("--quick", action="store_true",
                   help="the commands' smoke configurations (recorded as such)")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    main(out_dir=a.out, quick=a.quick, seed=a.seed)
    return 0


if __name__ == "__main__":
    raise SystemExit(cli())
