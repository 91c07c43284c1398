"""`mvem-fdi fit`: MVEM parameters from a user's dataset, by least squares through the
Diffrax rollout (`mvem_jax.fit_parameters`)."""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

import numpy as np

import mvem_jax as mj

from ._argtypes import integer
from ._runtime import configure


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register `mvem-fdi fit` on an `argparse` subparsers object."""
    f = subparsers.add_parser(
        "fit", help="fit MVEM parameters to an open-loop dataset (CSV/NPZ)",
        description="Fit a subset of the engine parameters to a dataset by least squares "
                    "through the differentiable MVEM; write estimates, standard errors and "
                    "the Hessian's condition number as JSON. The dataset must be healthy "
                    "(every fault label no_fault), or pass --healthy-only to fit the "
                    "samples before the first fault.")
    f.add_argument("--data", required=True, help="dataset FILE.csv or FILE.npz (columns "
                   "time_s, throttle_deg, fuel_kg_s, speed_rpm, pressure_bar, "
                   "temperature_k, afr; fuel_kg_s is the open-loop command)")
    f.add_argument("--params", required=True, metavar="NAMES",
                   help="comma-separated parameter names, e.g. I_ac,tau_f,x_film[1]")
    f.add_argument("--out", required=True, help="FILE.json for the estimates")
    f.add_argument("--loss", choices=("multiple_shooting", "full"),
                   default="multiple_shooting",
                   help="least squares over shooting windows, or over one full trajectory")
    f.add_argument("--window", type=integer(2, 1_000_000), default=20,
                   help="samples per shooting window (>= 2)")
    f.add_argument("--optimizer", choices=("levenberg_marquardt", "gauss_newton"),
                   default="levenberg_marquardt", help="the least-squares solver")
    f.add_argument("--max-steps", type=integer(1, 1_000_000), default=100,
                   help="solver iterations at most (>= 1)")
    f.add_argument("--start", action="append", metavar="NAME=VALUE", default=[],
                   help="start value (repeatable; default the nominal parameters)")
    f.add_argument("--steps-per-second", type=integer(1, 1_000_000), default=400,
                   help="RK4 steps per simulated second (use the data's own; 400 is the "
                        "library default)")
    f.add_argument("--healthy-only", action="store_true",
                   help="fit only the samples before the first fault label (e.g. a "
                        "`mvem-fdi simulate --fault ...` dataset); an error if the first "
                        "sample is already faulty")
    f.set_defaults(func=cmd_fit)
    return f


def healthy_prefix(data: dict) -> dict:
    """The samples of a dataset's columns before the first fault label (all of them if
    it has no `fault` column or no fault)."""
    if "fault" not in data:
        return data
    labels = np.asarray(data["fault"]).astype(str)
    bad = np.flatnonzero(labels != "no_fault")
    if not bad.size:
        return data
    if bad[0] < 2:
        raise ValueError(f"--healthy-only: the fault label {str(labels[bad[0]])!r} starts "
                         f"at row {int(bad[0])}, leaving fewer than 2 healthy samples")
    n = int(bad[0])
    return {k: (np.asarray(v)[:n] if np.ndim(v) == 1 and len(v) == len(labels) else v)
            for k, v in data.items()}


def _parse_start(items) -> dict[str, float]:
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            if not sep:
                raise ValueError
            v = float(value)
            if not math.isfinite(v):
                raise ValueError
            out[name.strip()] = v
        except ValueError:
            raise ValueError(f"--start {item!r}: expected NAME=VALUE with a finite number, "
                             "e.g. I_ac=0.5") from None
    return out


def cmd_fit(args) -> int:
    configure()

    out = Path(args.out)
    directory = out.parent if str(out.parent) else Path(".")
    if not directory.is_dir() or not os.access(directory, os.W_OK):
        raise ValueError(f"--out {args.out!r}: directory {str(directory)!r} does not exist "
                         "or is not writable")
    data = args.data
    if args.healthy_only:
        data = healthy_prefix(mj.read_log(args.data))
        print(f"--healthy-only: fitting the first {len(data['time_s'])} sample(s)")
    res = mj.fit_parameters(data, args.params, start=_parse_start(args.start) or None,
                         loss=args.loss, window=args.window, optimizer=args.optimizer,
                         max_steps=args.max_steps,
                         integrator=mj.Integrator(steps_per_second=args.steps_per_second))
    print(res.table())
    payload = {"version": mj.__version__, "data": str(args.data), "command": "fit",
               **res.to_dict()}
    path = mj.write_json(out, payload)
    print(f"wrote {path}")
    return 0 if res.success else 1

