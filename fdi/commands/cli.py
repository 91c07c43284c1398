"""The `mvem-fdi` command line: calibrate, simulate and reproduce here, and the sub-commands
registered by their own modules (sweep, design, bench, fit)."""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import jax
import jax.numpy as jnp

import mvem_jax as mj

from ._argtypes import SEED, integer, real

MAX_SAMPLES = 10_000_000
DEFAULT_SAMPLES = 2070  # the paper's training record: 207 s at 0.1 s

FAULT_SPEC = re.compile(r"^(?P<name>[a-z_]+):(?P<mag>[-+]?[0-9.eE+-]+)"
                        r"(@(?P<start>[0-9.eE+-]+)-(?P<end>[0-9.eE+-]+|inf))?$")


def _x64():
    """float64 and the compilation cache for the command line (`fdi.commands._runtime`)."""
    from ._runtime import configure

    configure()


def parse_fault(text: str) -> tuple[str, tuple[float, float, float]]:
    """`NAME:MAG@START-END` (seconds; `@...` omitted = the whole run, END `inf` = open)."""
    m = FAULT_SPEC.match(text.strip())
    if not m:
        raise ValueError(f"--fault {text!r}: expected NAME:MAG@START-END, e.g. "
                         "air_leak:0.1@145-150 (times in seconds)")
    try:
        mag = float(m["mag"])
        start = float(m["start"]) if m["start"] else 0.0
        end = float(m["end"]) if m["end"] else math.inf
    except ValueError:
        raise ValueError(f"--fault {text!r}: MAG, START and END must be numbers, e.g. "
                         "air_leak:0.1@145-150") from None
    if not (math.isfinite(mag) and math.isfinite(start)) or math.isnan(end):
        raise ValueError(f"--fault {text!r}: MAG and START must be finite numbers")
    if start < 0 or end <= start:
        raise ValueError(f"--fault {text!r}: the window needs 0 <= START < END "
                         f"(got START={start:g}, END={end:g} s)")
    return m["name"], (mag, start, end)


def _fault_json(spec: dict) -> dict:
    """`{name: [magnitude, onset_s, end_s]}` with a permanent fault's end as null."""
    return {k: [m, o, None if math.isinf(e) else e] for k, (m, o, e) in spec.items()}


def _check_out(out: Path, arg: str = "--out", suffixes=(".csv", ".npz")) -> None:
    if out.suffix not in suffixes:
        raise ValueError(f"{arg} {str(out)!r}: the suffix must be {' or '.join(suffixes)}")
    directory = out.parent if str(out.parent) else Path(".")
    if not directory.is_dir() or not os.access(directory, os.W_OK):
        raise ValueError(f"{arg} {str(out)!r}: directory {str(directory)!r} does not exist "
                         "or is not writable")


def cmd_calibrate(args) -> int:
    _x64()

    table = mj.calibrate_feedforward(mj.EngineParams())
    rows = []
    print("Feed-forward table (steady-state fuel for AFR 14.7, the model's own Table 2)")
    print(f"{'throttle':>9} {'gain k':>12} {'fuel kg/s':>11} {'paper kg/s':>11} {'diff %':>7}")
    for a, f, k, pf in zip(table.angles_deg.tolist(), table.fuel_kg_s.tolist(),
                           table.gain.tolist(), mj.PAPER_TABLE2_FUEL):
        diff = 100.0 * (f - pf) / pf
        print(f"{a:9.1f} {k:12.4e} {f:11.7f} {pf:11.7f} {diff:+7.2f}")
        rows.append({"throttle_deg": a, "fuel_kg_s": f, "afr": 14.7, "gain_k": k,
                     "paper_fuel_kg_s": pf, "diff_pct": diff})
    if args.out:
        path = mj.write_json(args.out, {"feedforward": rows})
        print(f"wrote {path}")
    return 0


def cmd_simulate(args) -> int:
    _x64()

    out = Path(args.out)
    _check_out(out)
    if args.inputs and args.samples is not None:
        raise ValueError("--samples: not used with --inputs (the trace sets the length)")
    params = mj.EngineParams()
    spec = dict(parse_fault(f) for f in args.fault or [])
    try:
        faults = mj.make_faults(spec)
    except ValueError as e:
        raise ValueError(f"--fault: {e}") from None
    key = jax.random.key(args.seed)
    k_sched, k_noise = jax.random.split(key)
    noise_key = k_noise if args.noise > 0 else None
    meta = {"version": mj.__version__, "command": args.argv, "seed": args.seed,
            "dt": args.dt, "noise": args.noise, "faults": _fault_json(spec),
            "start": args.start, "gains": args.gains, "x64": True}
    if args.inputs:
        trace = mj.read_inputs_csv(args.inputs)
        dt = trace["dt"]
        meta.update(inputs=str(args.inputs), dt=dt)
        if trace["fuel_kg_s"] is not None:
            meta["loop"] = "open"
            traj = mj.simulate(params, trace["throttle_deg"], trace["fuel_kg_s"], dt=dt,
                               t0=float(trace["time_s"][0]), faults=faults, noise=args.noise,
                               key=noise_key)
        else:
            meta["loop"] = "closed"
            traj = mj.simulate_closed_loop(
                params, _controller(mj, params, args.gains), trace["throttle_deg"], dt=dt,
                t0=float(trace["time_s"][0]), faults=faults, start=args.start,
                noise=args.noise, key=noise_key)
    else:
        n = args.samples
        if n is None and args.schedule != "staircase":
            n = DEFAULT_SAMPLES
        sched = mj.make_schedule(args.schedule, k_sched, n)
        meta.update(loop="closed", schedule=args.schedule, samples=sched.n_samples,
                    schedule_defaults={"prbs_amplitude_kg_s":
                                       mj.DEFAULT_PRBS_AMPLITUDE_KG_S})
        traj = mj.simulate_closed_loop(
            params, _controller(mj, params, args.gains), sched.throttle_deg,
            fuel_offset_kg_s=sched.fuel_offset_kg_s, dt=args.dt, faults=faults,
            start=args.start, noise=args.noise, key=noise_key)
    if not bool(traj.ok):
        raise RuntimeError("the simulation failed (solver failure or non-finite values)")
    path = mj.write_dataset(out, traj, meta)
    print(f"wrote {path} ({int(jnp.shape(traj.time_s)[0])} samples) and {path}.json")
    return 0


def cmd_reproduce(args) -> int:
    _x64()
    from . import reproduce

    m = reproduce.main(quick=args.quick, seed=args.seed, out_dir=args.out)
    return 0 if m["summary"]["all_detected"] else 1


def _controller(mj, params, gains: str):
    table = mj.calibrate_feedforward(params)
    if gains == "tuned":
        return mj.Controller(table, mj.tune_pid(params, table)[0])
    if gains == "none":
        return mj.Controller(table, mj.PAPER_GAINS, feedback=False)
    return mj.Controller(table, mj.PAPER_GAINS)


SIMULATE_DESCRIPTION = """\
Simulate one dataset: the closed loop (feed-forward table + PID on the measured AFR)
driven by a throttle schedule, or a replay of a user's input trace (--inputs; open loop
when the trace has a fuel_kg_s column). Writes FILE.csv or FILE.npz and the side-car
FILE.csv.json (or FILE.npz.json) together: both files or neither.

Output columns, in order:
  time_s [s], throttle_deg [deg], fuel_kg_s [kg/s] (the fuel command),
  speed_rpm [rpm], pressure_bar [bar], temperature_k [K], afr [-]  (measured: faults
  and noise applied), true_speed_rpm, true_pressure_bar, true_temperature_k, true_afr
  (the engine's own values), fault (no_fault or the active fault's name),
  afr_instant [-], and for the closed loop pid_error, pid_p, pid_i, pid_d,
  pid_feedforward [kg/s], pid_saturated.

The side-car JSON holds the package version, the command line, seed, dt, noise,
faults ({name: [magnitude, onset_s, end_s]}, end_s null for a permanent fault), the
start, the gains, the loop (closed/open) and the schedule and its length.
"""

COMMON_HELP = {  # for subcommands registered by other modules, where they give none
    "seed": "PRNG seed (an integer >= 0): the same seed gives the same results",
    "num_processes": "number of processes sharing the work (one part each)",
    "process_id": "this process's part, 0 .. num-processes - 1",
    "quick": "a fast, smaller run of the same protocol",
    "out": "output path",
}


COMMON_TYPES = {  # checked types for plain `type=int` arguments of those sub-commands
    "seed": SEED,
    "num_processes": integer(1),
    "process_id": integer(0),
}


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Defaults shown (except None/False); descriptions wrapped per paragraph, and
    paragraphs with indented lines (lists) printed as written."""
    def _get_help_string(self, action):
        text = action.help or ""
        default = action.default
        if "%(default)" in text or "(default" in text or not action.option_strings or (
                action.required or default is None or default is False
                or default is argparse.SUPPRESS or default == []):
            return text
        return f"{text} (default: %(default)s)" if text else "default: %(default)s"

    def _fill_text(self, text, width, indent):
        paragraphs = text.strip("\n").split("\n\n")
        out = [p if any(line.startswith(" ") for line in p.splitlines())
               else super(HelpFormatter, self)._fill_text(p, width, indent)
               for p in paragraphs]
        return "\n\n".join(out)


class Parser(argparse.ArgumentParser):
    """An `ArgumentParser` whose sub-commands show their defaults (`HelpFormatter`)."""
    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)


def _version() -> str:
    try:
        return version("mvem-fdi")
    except PackageNotFoundError:
        return "unknown (not installed)"


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="mvem-fdi", description="The mvem-fdi command line: simulate the "
               "Hendricks mean-value engine model in closed loop, fit its parameters, "
               "and build, sweep and benchmark RBF-network fault detection and isolation."
               "\n\nRun `mvem-fdi COMMAND --help` for one command.")
    p.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    r = sub.add_parser(
        "reproduce", help="the paper end to end: figures, report.md, metrics.json",
        description="Reproduce the paper end to end: simulate the training and fault data, "
                    "train the RBF engine model and classifier, detect and isolate the six "
                    "faults, and write the figures, report.md and metrics.json to --out. "
                    "Exit status 1 when a fault goes undetected.")
    r.add_argument("--out", required=True, help="output directory")
    r.add_argument("--quick", action="store_true", help="a fast run (fewer seeds and "
                   "classifier candidates) with the same protocol")
    r.add_argument("--seed", type=SEED, default=0, help=COMMON_HELP["seed"])
    r.set_defaults(func=cmd_reproduce)

    c = sub.add_parser(
        "calibrate", help="the feed-forward table (the paper's Table 2)",
        description="Calibrate the feed-forward table: the steady-state fuel flow for AFR "
                    "14.7 at throttle 20, 25, ..., 60 deg, printed beside the paper's "
                    "Table 2 (and written as JSON with --out).")
    c.add_argument("--out", help="write the `feedforward` list as JSON to this file")
    c.set_defaults(func=cmd_calibrate)

    s = sub.add_parser("simulate", help="one closed-loop (or replayed open-loop) dataset",
                       description=SIMULATE_DESCRIPTION)
    s.add_argument("--schedule", choices=("staircase", "ras", "prbs"), default="ras",
                   help="throttle schedule: the paper's staircase (Fig. 11), a random "
                        "amplitude sequence, or RAS plus a PRBS on the fuel")
    s.add_argument("--fault", action="append", metavar="NAME:MAG@START-END",
                   help="a fault (repeatable), times in seconds, e.g. air_leak:0.1@145-150; "
                        "without @START-END it lasts the whole run. Names: "
                        "speed_sensor, pressure_sensor, temperature_sensor, afr_sensor, "
                        "air_leak, injector; MAG a signed fraction in [-0.99, 0.99]")
    s.add_argument("--samples", type=integer(2, MAX_SAMPLES), default=None,
                   help=f"number of samples, 2 .. {MAX_SAMPLES} (default 2070 for ras/prbs, "
                        "the staircase's own 180)")
    s.add_argument("--dt", type=real(0.0, 10.0, lo_open=True), default=0.1,
                   help="sample period [s], in (0, 10]")
    s.add_argument("--seed", type=SEED, default=0, help=COMMON_HELP["seed"] +
                   " (schedule and noise)")
    s.add_argument("--noise", type=real(0.0, 1.0), default=0.0,
                   help="relative sensor noise (std as a fraction of each value), in [0, 1]")
    s.add_argument("--gains", choices=("paper", "tuned", "none"), default="paper",
                   help="PID gains: the paper's eq. 11, our SIMC-tuned PI, or FF only")
    s.add_argument("--start", choices=("steady", "empty_film"), default="steady",
                   help="initial state: the steady state at the first throttle, or the same "
                        "with an empty fuel film")
    s.add_argument("--inputs", help="CSV with time_s,throttle_deg[,fuel_kg_s] to replay "
                   "(equally spaced; its dt replaces --dt)")
    s.add_argument("--out", required=True, help="FILE.csv or FILE.npz")
    s.set_defaults(func=cmd_simulate)

    # commands registered by their own modules
    from . import bench, design, fit, robustness, sweep

    sweep.add_parser(sub)
    design.add_parser(sub)
    bench.add_parser(sub)
    fit.add_parser(sub)
    robustness.add_parser(sub)
    _fill_help(sub)
    return p


def _fill_help(sub) -> None:
    """Give every sub-command a description (its one-line help if it has none), and the
    common arguments their help text and a checked type where the registering module
    left them out."""
    helps = {a.dest: a.help for a in sub._choices_actions}
    for name, parser in sub.choices.items():
        if not parser.description and helps.get(name):
            text = helps[name]
            parser.description = text[0].upper() + text[1:] + ("" if text.endswith(".")
                                                               else ".")
        for action in parser._actions:
            if action.help is None and action.dest in COMMON_HELP:
                action.help = COMMON_HELP[action.dest]
            if action.type is int and action.dest in COMMON_TYPES:
                action.type = COMMON_TYPES[action.dest]


def main(argv=None) -> int:
    _x64()  # before anything creates an array (module-level constants included)
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(argv)
    args.argv = argv
    try:
        return args.func(args)
    except ValueError as e:
        print(f"mvem-fdi {args.command}: error: {e}", file=sys.stderr)
        return 2
    except RuntimeError as e:
        print(f"mvem-fdi {args.command}: failed: {e}", file=sys.stderr)
        return 1
