"""`mvem-fdi sweep --config FILE.toml --out DIR`: a batch fault-scenario sweep.

The config (TOML) names the detector, the throttle schedule, the faults with their signed
magnitudes, onsets and duration, the seeds, the noise, dt, samples and the chunk size. The
grid (fault × magnitude × onset × schedule × seed) runs in compiled, sharded chunks
(`fdi.sweep.run_sweep`, with the chunk store `fdi.sweep.ChunkStore` as its sink), and
this writes:

- `DIR/scenarios.csv`: one row per scenario (fault, magnitude, onset_s, seed,
  schedule_id, status, detected, delay_s, tdr, far, isolated_as, isolated,
  isolation_delay_s; then duration_s, noise, peak_score, scenario; with an `[engine]`
  table that disperses parameters (its `dispersion` or its `plant`'s), then one
  `param_<name>` column per dispersed parameter, the value the scenario's plant used:
  `param_V_i`, or `param_<name>_<i>` per component of a coefficient vector, e.g.
  `param_eta_lam_0`);
- `DIR/summary.json`: per fault and magnitude the detection probability, mean and 90th
  percentile delay, TDR, FAR, isolation accuracy; per fault the minimum detectable fault
  (docs/scoring.md) and the ROC and its AUC; the confusion matrix; `n_scenarios`, `n_failed`,
  `config`, `version`; with an `[engine]` table, a `fleet` block: `far_fault_free` (false
  alarms over the scored fault-free samples of every ok scenario, pooled: the fleet's
  FAR), `far_fault_free_worst` and `far_fault_free_worst_scenario` (the largest
  per-scenario FAR and its scenario index), `n_engines`, `n_fault_free_samples`,
  `n_false_alarms` and the normalised `engine` table (also in `config.engine`);
- figures: `detectability.png`, `delay.png`, `roc.png`, `confusion.png` (each with an
  `.npz` of the plotted arrays);
- `DIR/detector/`: the detector (`fdi.save_detector`), when it was trained here: a rerun
  with the same `[detector]` table reuses it.

Config keys (unknown keys are an error, with a did-you-mean):

```toml
samples = 2070          # per scenario
dt = 0.1                # s
seeds = 4               # throttle/noise realisations per grid point
noise = "default"       # or a number: the relative sensor-noise std ("default" = 0.002)
chunk = 1024            # scenarios per compiled call
seed = 0                # optional: base seed of the realisations
warmup_samples = 50     # optional: not scored at the start (default: [adapt]
                        # learn_samples, else the detector's training warm-up, else 50)
grace_samples = 50      # optional: after a fault, not scored as false alarms
dtype = "float64"       # optional: or "float32" (engine, detector and scoring; about
                        # twice as fast on a CPU, within the accuracy contract)
controller = "paper"    # optional: the ECU's PID, "paper" (eq. 11, the default) or
                        # "tuned" (the SIMC lambda loop of mvem_jax.tune_pid); a detector
                        # trained here is trained under the same controller

[detector]
train = "reproduce"     # train as `reproduce` does (cached in DIR/detector/) ...
quick = false           # ... optionally with reproduce's quick config; seed = 0
# model = "DIR"         # ... or a saved detector (relative to the config file's folder)

[schedule]              # or [[schedule]] repeated: schedule_id is its index
kind = "ras"            # staircase | ras | prbs
low_deg = 20.0
high_deg = 60.0
hold_min_samples = 10
hold_max_samples = 40
# amplitude_kg_s = 5e-5 # kind "prbs": the fuel PRBS half-height (default 5e-5)

[[fault]]               # repeat per fault type
name = "air_leak"
magnitudes = [0.02, 0.05, 0.10]   # or {start = 0.0, stop = 0.2, num = 9}
onsets_s = [50.0, 120.0]
duration_s = 5.0                  # inf = to the end of the run

[engine]                # optional: the plant of each scenario (absent: the nominal
                        # engine and model)
dispersion = { V_i = 0.03, I_ac = 0.05 }  # relative std per EngineParams field
                        # (mvem_jax.PARAM_NAMES; default {}: no dispersion)
distribution = "normal" # or "uniform" (the same std)
pressure_form = "isothermal"  # or "adiabatic": the plant's manifold model
delay_mode = "lag"      # or "none": the plant's transport delays
sensor_lag_s = { temperature = 1.0 }  # first-order lags [s] in [0, 10] of the
                        # sensors speed, pressure, temperature, afr (default 0: none)
sensor_resolution = { speed = 1.0 }   # quantisation steps [rpm, bar, K, -] (default 0)
plant = "nominal"       # or plant variants, mvem_jax.PLANT_PRESETS combined with commas
                        # ("mismatched", "fuel_film_map,slow_ego", ...; mvem_jax.make_plant)

[adapt]                 # optional: the detector adapts online on each engine
                        # (`fdi.diagnose_adaptive`; absent: the fixed detector)
forgetting = 0.999      # RLS forgetting factor in (0, 1]
hold_off_samples = 50   # frozen this long after an alarm clears (and while it is up)
learn_samples = 300     # commissioning: adapts, raises no alarm; warmup_samples
                        # defaults to it and may not be less (onsets after it)
p0 = 10.0               # initial covariance (> 0; small: stay near the trained model)
features = "output_layer"  # or "offset"
```

The `[engine]` table: scenario i's plant is the nominal engine with each named parameter
drawn as base·(1 + rel·z) (`mvem_jax.sample_fleet`; z ~ N(0, 1), or uniform of unit
variance), clipped to its physical range (a dispersion that would clip more than 0.1 %
of the draws is an error), from a key of its own: `fold_in(fold_in(key(seed),
0x656E67), i)`, `seed` the config's. A scenario's engine so depends only on `seed`, its
index i in the grid and the dispersion, never on `chunk`, the devices or the processes;
the engines are drawn once, when the grid is built, and travel with it (chunks,
`--resume`, every process). The plant runs `pressure_form`, `delay_mode` and the sensor
lags and quantisation (`mvem_jax.ModelOptions`, `mvem_jax.SensorOptions`); the
detector keeps the nominal model it was trained on and the ECU the nominal engine's
calibration. `plant` runs every scenario on those plant variants (the kernel passes the
`mvem_jax.Plant` to the rollout; `"nominal"` is the model's code, bit for bit); a
preset's dispersion (`"dispersion"`, part of `"mismatched"`) is the fleet's, drawn as
the `dispersion` key is, and may not be combined with that key; the `"adiabatic"` preset
refuses an explicit `pressure_form = "isothermal"`. Unknown keys, parameter, sensor or
preset names are an error with a did-you-mean; a std must be finite and >= 0. Adding a
`[[fault]]` entry renumbers the scenarios after it and so redraws their engines.

Outputs stream to disk: each finished chunk is committed at once to
`DIR/chunks/chunk-<i>.npz` (with `DIR/chunks/manifest.json`; `fdi.sweep.ChunkStore`),
and `scenarios.csv` and `summary.json` are written from those files one chunk at a time
(`fdi.sweep.SummaryAccumulator`), so memory does not grow with the number of scenarios.
`scenarios.csv` is written up to 200 000 scenarios (`--csv always|never` overrides);
`fdi.sweep.iter_results(DIR)` reads the chunks back. A sweep killed at any point (SIGKILL
included) continues with `--resume`, which runs only the missing chunks and refuses a
changed config or detector; the result equals an uninterrupted run's but for `timings`
(and the detector's `cached` flag) when it resumes on as many devices. Another device
count that pads the chunks to the same size is accepted, but it vectorises the scoring
differently, so `peak_score` may then differ in its last bits. A changed `[engine]`
table counts as a changed config.

Several processes (one machine or several; nothing needs a shared folder):

    mvem-fdi sweep --config C.toml --out DIR0 --coordinator 127.0.0.1:12355 \
        --num-processes 2 --process-id 0 &
    mvem-fdi sweep --config C.toml --out DIR1 --coordinator 127.0.0.1:12355 \
        --num-processes 2 --process-id 1

Each process calls `jax.distributed.initialize`, and the processes meet only in JAX's
multi-host collectives (`_dist`): process 0 loads or trains the detector and
broadcasts it; in each round every process runs one chunk on its local devices and the
results reach process 0 by `process_allgather`; process 0 alone keeps the chunk store,
shows the global progress (with an ETA) and writes the outputs into its `--out`. Any
number of processes works with any number of chunks; a process that dies makes the others
stop with an error within seconds, or `--heartbeat-timeout` seconds while they compute.
`--merge` rewrites the outputs from an existing chunk store only.
"""

from __future__ import annotations

import os
import sys
import time

import jax

from fdi.sweep import ResumeMismatchError, iter_results, mag_key, mdf_value, summarise

from .._argtypes import integer, real
from .._runtime import configure
from . import _dist, _run
from ._config import (
    DEFAULT_GRACE,
    DEFAULT_NOISE,
    DEFAULT_WARMUP,
    MEMORY_FRACTION,
    SweepConfig,
    check_memory,
    load_config,
    parse_config,
    resolve,
)
from ._dist import ProcessLostError
from ._out import (
    CSV_AUTO_MAX,
    CSV_COLUMNS,
    FORMAT_VERSION,
    PartsIncompleteError,
    csv_columns,
    csv_rows,
    finish,
)
from ._run import get_detector
from ._schema import (
    DEFAULT_PRBS_AMPLITUDE,
    LEAK_RANGE,
    MAG_RANGE,
    ChunkTooLargeError,
    EmptyGridError,
    EngineConfigError,
    MagnitudeRangeError,
    ModelNotFoundError,
    SweepConfigError,
    UnknownKeyError,
)

__all__ = [
    "CSV_AUTO_MAX", "CSV_CHOICES", "CSV_COLUMNS", "DEFAULT_GRACE", "DEFAULT_NOISE",
    "DEFAULT_PRBS_AMPLITUDE", "DEFAULT_WARMUP", "FORMAT_VERSION", "LEAK_RANGE", "MAG_RANGE",
    "MEMORY_FRACTION", "ChunkTooLargeError", "EmptyGridError", "EngineConfigError",
    "MagnitudeRangeError", "ModelNotFoundError", "PartsIncompleteError", "ProcessLostError",
    "ResumeMismatchError", "SweepConfig", "SweepConfigError", "UnknownKeyError",
    "add_parser", "check_memory", "cmd_sweep", "csv_columns", "csv_rows", "finish",
    "get_detector", "iter_results", "load_config", "mag_key", "main", "mdf_value",
    "parse_config", "resolve", "summarise",
]

CSV_CHOICES = {"auto": None, "always": True, "never": False}


def main(config_path, out_dir, *, coordinator: str | None = None, num_processes: int = 1,
         process_id: int = 0, merge_only: bool = False, resume: bool = False,
         csv: str = "auto", verbose: bool = True, wait_timeout_s: float = 600.0,
         heartbeat_timeout_s: float = 60.0) -> dict:
    """Run the sweep of `config_path` into `out_dir` (see the module docstring).

    **Arguments:**

    - `config_path`: the TOML config.
    - `out_dir`: the output folder (created); in a multi-process run each process may
      have its own, and process 0's holds the result.
    - `coordinator`, `num_processes`, `process_id`: a multi-process run
      (`jax.distributed.initialize(coordinator, num_processes, process_id)`).
    - `merge_only`: only rewrite `scenarios.csv`, `summary.json` and the figures from the
      chunk store of an earlier run.
    - `resume`: keep the finished chunks of an interrupted run of the same sweep.
    - `csv`: `"auto"` (`scenarios.csv` up to `CSV_AUTO_MAX` scenarios), `"always"`,
      `"never"`.
    - `verbose`: stage lines and a progress bar (process 0: the global count and an ETA).
    - `wait_timeout_s`: how long the processes wait for each other to connect.
    - `heartbeat_timeout_s`: after this long without a heartbeat, a process counts as dead
      and the others stop.

    **Returns:** the summary (process 0), or a short record of the process's share.
    """
    jax.config.update("jax_enable_x64", True)
    t_start = time.perf_counter()
    if not isinstance(num_processes, int) or num_processes < 1:
        raise SweepConfigError(f"--num-processes must be an integer >= 1, got {num_processes!r}")
    if not isinstance(process_id, int) or not 0 <= process_id < num_processes:
        raise SweepConfigError(f"--process-id must be in 0..{num_processes - 1}, got "
                               f"{process_id!r}")
    if csv not in CSV_CHOICES:
        raise SweepConfigError(f"--csv must be one of {tuple(CSV_CHOICES)}, got {csv!r}")
    if merge_only and process_id != 0:
        raise SweepConfigError("--merge runs on process 0 alone (it reads DIR/chunks/)")
    multi = num_processes > 1 and not merge_only
    if multi:
        if not coordinator or ":" not in coordinator:
            raise SweepConfigError("--coordinator HOST:PORT is required with --num-processes "
                                   "> 1")
        # before anything starts the JAX backend
        _dist.initialize(coordinator, num_processes, process_id,
                               init_timeout_s=wait_timeout_s,
                               heartbeat_timeout_s=heartbeat_timeout_s)
    result = _run.run(config_path, out_dir, num_processes=num_processes,
                            process_id=process_id, merge_only=merge_only, resume=resume,
                            write_csv=CSV_CHOICES[csv], verbose=verbose, t_start=t_start)
    if multi:  # every process got here: the last collective succeeded
        _dist.barrier("mvem-fdi sweep: outputs written")
        jax.distributed.shutdown()
    return result


def add_parser(subparsers):
    """Register `mvem-fdi sweep` on an argparse sub-parser collection."""
    s = subparsers.add_parser(
        "sweep", help="a batch fault-scenario sweep: scenarios.csv, summary.json, figures",
        description="A batch fault-scenario sweep (fault x magnitude x onset x schedule x "
                    "seed) in compiled, sharded chunks, committed to DIR/chunks/ as they "
                    "finish.")
    s.add_argument("--config", required=True, help="the sweep config (TOML)")
    s.add_argument("--out", required=True, help="output directory (multi-process: each "
                   "process may have its own; process 0's holds the result)")
    s.add_argument("--resume", action="store_true",
                   help="continue an interrupted sweep in DIR: run only the chunks missing "
                        "from DIR/chunks/ (refused if the config or the detector changed)")
    s.add_argument("--csv", choices=tuple(CSV_CHOICES), default="auto",
                   help=f"write scenarios.csv: auto (up to {CSV_AUTO_MAX} scenarios), "
                        "always, never (the results are in DIR/chunks/ in any case)")
    s.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="multi-process run: the address of process 0's coordinator, "
                        "e.g. 127.0.0.1:12355")
    s.add_argument("--num-processes", type=integer(1), default=1,
                   help="number of processes of a multi-process run")
    s.add_argument("--process-id", type=integer(0), default=0,
                   help="this process's index in [0, --num-processes)")
    s.add_argument("--merge", action="store_true",
                   help="only rewrite scenarios.csv, summary.json and the figures from "
                        "DIR/chunks/")
    s.add_argument("--wait-timeout", type=real(0.0, lo_open=True), default=600.0, metavar="S",
                   help="seconds the processes wait for each other to connect (default 600)")
    s.add_argument("--heartbeat-timeout", type=real(0.0, lo_open=True), default=60.0,
                   metavar="S",
                   help="seconds without a heartbeat after which a process counts as dead "
                        "and the others stop (default 60)")
    s.set_defaults(func=cmd_sweep)
    return s


def cmd_sweep(args) -> int:
    configure()  # float64, the persistent compilation cache, the host devices
    multi = args.num_processes > 1 and not args.merge
    try:
        main(args.config, args.out, coordinator=args.coordinator,
             num_processes=args.num_processes, process_id=args.process_id,
             merge_only=args.merge, resume=args.resume, csv=args.csv,
             wait_timeout_s=args.wait_timeout, heartbeat_timeout_s=args.heartbeat_timeout)
    except (ValueError, ProcessLostError) as e:
        if not multi:
            raise
        # Leave at once: JAX's exit hook would wait for the other processes at the
        # shutdown barrier (they stop on their own when this one's connections close).
        print(f"mvem-fdi sweep: error: {e}", file=sys.stderr, flush=True)
        sys.stdout.flush()
        os._exit(2 if isinstance(e, ValueError) else 3)
    return 0

