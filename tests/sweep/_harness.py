"""What the sweep tests share: the tiny sweep (300 samples, chunk 4, ten scenarios) and its
tiny detector, and the harness of the command-line runs (a free port, a subprocess with
an explicit host-device count, a watcher that SIGKILLs a run once its first chunk is on
disk, waiting for and stopping the runs); `conftest.py` builds the fixtures from it.

Compilation dominates, so every sweep here shares one small shape and one tiny detector.
"""

import csv
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import fdi
import mvem_jax as mj
from fdi._scenarios import run_scenario

ROOT = Path(__file__).resolve().parents[2]
N, DT, WARMUP, GRACE = 300, 0.1, 30, 20
SUBPROCESS_TIMEOUT_S = 420

CONFIG = """
samples = 300
dt = 0.1
seeds = 2
noise = "default"
chunk = 4
seed = 7
warmup_samples = 30
grace_samples = 20

[detector]
{detector}

[schedule]
kind = "prbs"
low_deg = 20.0
high_deg = 60.0
hold_min_samples = 10
hold_max_samples = 40
amplitude_kg_s = 5e-5

[[fault]]
name = "air_leak"
magnitudes = [0.0, 0.5]
onsets_s = [10.0]
duration_s = 5.0

[[fault]]
name = "injector"
magnitudes = [-0.99]
onsets_s = [10.0]
duration_s = inf

[[fault]]
name = "speed_sensor"
magnitudes = {{start = -0.5, stop = 0.5, num = 2}}
onsets_s = [12.0]
duration_s = 5.0
"""
N_SCENARIOS = (2 + 1 + 2) * 2  # 10: three chunks of 4, the last one padded


# The top of the configs the parse-only tests build on (no detector is loaded).
PARSE_HEAD = """
samples = 300
dt = 0.1
seeds = 3
chunk = 4
seed = 7
warmup_samples = 30
grace_samples = 20

[detector]
model = "unused"

[schedule]
kind = "prbs"

[[fault]]
name = "air_leak"
magnitudes = [0.0, 0.5]
onsets_s = [10.0]
duration_s = 5.0
"""


def parse(text: str):
    """A sweep config from TOML text, checked without loading its detector."""
    from fdi.commands import sweep

    return sweep.parse_config(tomllib.loads(text), check_model=False)


def config_text(det_dir) -> str:
    """The tiny sweep's config with the saved detector `det_dir`."""
    return CONFIG.format(detector=f'model = "{det_dir}"')


def tiny_detector(sim):
    """An RLS model (8 units) on one healthy run, bands from another, and a small
    classifier on arbitrary labels: realistic residuals, cheap to build."""
    runs = [sim(jax.random.key(s), mj.no_faults()) for s in (101, 102)]
    u = [fdi.inputs_of(r) for r in runs]
    model = fdi.fit_narx_rls(u[0], runs[0].y_meas, 8, "paper_text", key=jax.random.key(0),
                             n_init=1)
    det0 = fdi.Detector(model, fdi.Thresholds.symmetric(jnp.ones(4)), None, 0.9, 0.1, 3)
    d = fdi.diagnose(det0, u[1], runs[1].y_meas)
    bands = fdi.thresholds_from_fault_free(d.filtered[WARMUP:], quantile=0.999, margin=0.1)
    labels = np.random.default_rng(0).integers(0, fdi.N_CLASSES, N - WARMUP)
    clf = fdi.fit_classifier(np.asarray(d.raw[WARMUP:]), labels, 5, key=jax.random.key(1),
                             n_init=1)
    return fdi.Detector(model, bands, clf, 0.9, 0.1, 3)


def tiny_engine():
    """The nominal engine, its controller and the jitted single-scenario run of the
    sweep's shape."""
    params = mj.EngineParams()
    controller = mj.default_controller(params)
    sim = jax.jit(lambda key, faults: run_scenario(
        params, controller, key, faults, 5e-5, 0.002, n_samples=N, dt=DT,
        schedule=dict(low_deg=20.0, high_deg=60.0, hold_min_samples=10,
                      hold_max_samples=40)))
    return params, controller, sim


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def spawn(args, out_log, devices=1):
    """`mvem-fdi sweep ARGS` in a subprocess with `devices` host devices, its output in
    the file `out_log`: `(process, log)`."""
    env = dict(os.environ, MVEM_FDI_CACHE="off", JAX_PLATFORMS="cpu")
    # an explicit count: the command line's default is one device per core
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") +
                        f" --xla_force_host_platform_device_count={devices}").strip()
    log = open(out_log, "w")
    return subprocess.Popen([sys.executable, "-m", "fdi.commands", "sweep", *args], cwd=ROOT,
                            env=env, stdout=log, stderr=subprocess.STDOUT), log


def spawn_processes(config, outs, logs, *, devices=(1, 1), extra=()):
    """A two-process run of `config` on localhost: `[(process, log), ...]`."""
    port = free_port()
    return [spawn(["--config", str(config), "--out", str(outs[i]), "--coordinator",
                   f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", str(i),
                   *extra], logs[i], devices=devices[i]) for i in (0, 1)]


def chunk_killer(proc, chunk_file, timeout_s=SUBPROCESS_TIMEOUT_S):
    """SIGKILL `proc` as soon as `chunk_file` exists (the first chunk is committed and
    the run is still going): a crash in the middle of a sweep."""
    def watch():
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s and proc.poll() is None:
            if chunk_file.is_file():
                proc.send_signal(signal.SIGKILL)
                return
            time.sleep(0.02)

    th = threading.Thread(target=watch, daemon=True)
    th.start()
    return th


def stop(group):
    """Kill whatever of `[(process, log), ...]` still runs and close the logs."""
    for p, log in group:
        if p.poll() is None:
            p.kill()
            p.wait()
        log.close()


def wait(group, name, expect_rc=0):
    """Wait for every process of `group`; each must exit with `expect_rc`."""
    logs = []
    for p, log in group:
        try:
            p.wait(timeout=SUBPROCESS_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
        log.flush()
        logs.append(Path(log.name).read_text()[-3000:])
        assert p.returncode == expect_rc, f"{name} run failed:\n" + "\n".join(logs)


def rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def num(s):
    return math.nan if s == "" else float(s)


def comparable(summary):
    """A summary without what may differ between equal runs: timings and provenance."""
    drop = {"timings", "detector", "num_processes", "config_file"}
    return {k: v for k, v in summary.items() if k not in drop}


def write(tmp_path, text, name="c.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p
