"""Sweeps: the CSV and JSON against single-scenario runs, determinism and the detector
cache, sharded = unsharded, two processes on localhost = one, bad input, and the
detector's save/load round trip.

Compilation dominates, so every sweep here shares one small shape (300 samples, chunk 4)
and one tiny detector built once per module; the killed-and-resumed run starts as a
subprocess when the module's fixture is built and runs while the in-process tests do; the
multi-process runs (sharded process 0, two processes = one, fewer chunks than processes)
are slow-marked and start together when the first of them runs.
"""

import argparse
import csv
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fdi
import mvem_jax as mj
from fdi._detection._detector_io import (
    DetectorFormatError,
    DetectorNotFoundError,
    load_detector,
    save_detector,
)
from fdi._scenarios import run_scenario
from fdi._sweep import ROC_SCALES, consecutive_score
from fdi.commands import sweep

ROOT = Path(__file__).resolve().parents[1]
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


def _tiny_detector(params, controller, sim):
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


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _spawn(args, out_log, devices=1):
    env = dict(os.environ, MVEM_FDI_CACHE="off", JAX_PLATFORMS="cpu")
    # an explicit count: the command line's default is one device per core
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    log = open(out_log, "w")
    return subprocess.Popen([sys.executable, "-m", "fdi.commands.sweep", *args], cwd=ROOT,
                            env=env, stdout=log, stderr=subprocess.STDOUT), log


def _chunk_killer(proc, chunk_file, timeout_s):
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


def _tiny_setup():
    """The nominal engine, its controller, the jitted single-scenario run of the sweep's
    shape, and the tiny detector on it."""
    params = mj.EngineParams()
    controller = mj.default_controller(params)
    sim = jax.jit(lambda key, faults: run_scenario(
        params, controller, key, faults, 5e-5, 0.002, n_samples=N, dt=DT,
        schedule=dict(low_deg=20.0, high_deg=60.0, hold_min_samples=10,
                      hold_max_samples=40)))
    return params, controller, sim, _tiny_detector(params, controller, sim)


def tiny_detector_dir(path) -> Path:
    """The tiny detector saved under `path` (for the sweep tests in other files)."""
    return save_detector(path, _tiny_setup()[3], {"dt": DT})


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    base = tmp_path_factory.mktemp("sweep")
    params, controller, sim, det = _tiny_setup()
    det_dir = save_detector(base / "det", det, {"dt": DT, "note": "tiny test detector"})
    config = base / "sweep.toml"
    config.write_text(CONFIG.format(detector=f'model = "{det_dir}"'))
    # The killed run starts now, so that it overlaps the in-process tests: one process
    # SIGKILLed as soon as its first chunk is on disk (`test_resume_after_kill` resumes
    # it), on a 40-scenario (ten-chunk) sweep. The multi-process runs start only when a
    # (slow) test asks for them (`multi` below).
    few = base / "few.toml"
    few.write_text(CONFIG.format(detector=f'model = "{det_dir}"')
                   .split("[[fault]]\nname = \"injector\"")[0])
    long = base / "long.toml"
    long.write_text(CONFIG.format(detector=f'model = "{det_dir}"').replace("seeds = 2",
                                                                           "seeds = 8"))
    procs = {"killed": [_spawn(["--config", str(long), "--out", str(base / "killed")],
                               base / "killed.log")]}
    killer = _chunk_killer(procs["killed"][0][0], base / "killed" / "chunks" /
                           "chunk-000000.npz", SUBPROCESS_TIMEOUT_S)
    yield dict(base=base, params=params, controller=controller, sim=sim, det=det,
               det_dir=det_dir, config=config, few=few, long=long, procs=procs,
               killer=killer)
    _stop(procs)


def _stop(procs):
    for group in procs.values():
        for p, log in group:
            if p.poll() is None:
                p.kill()
                p.wait()
            log.close()


@pytest.fixture(scope="module")
def multi(tiny):
    """Multi-process runs on localhost (both started at once, so they overlap):
    - "two": two processes with separate --out folders; process 0 has two host devices
      (XLA_FLAGS set before jax is imported, so its chunks are sharded), process 1 one;
    - "few": two processes and a one-chunk sweep (fewer chunks than processes)."""
    base = tiny["base"]
    procs = {}
    for name, cfg, devices in (("two", tiny["config"], (2, 1)), ("few", tiny["few"], (1, 1))):
        port = _free_port()
        procs[name] = [_spawn(["--config", str(cfg), "--out", str(base / f"{name}-{i}"),
                               "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
                               "--process-id", str(i), "--wait-timeout", "300"],
                              base / f"{name}-{i}.log", devices=devices[i]) for i in (0, 1)]
    yield procs
    _stop(procs)


def _wait(procs, name, expect_rc=0):
    logs = []
    for p, log in procs[name]:
        try:
            p.wait(timeout=SUBPROCESS_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
        log.flush()
        logs.append(Path(log.name).read_text()[-3000:])
        assert p.returncode == expect_rc, f"{name} run failed:\n" + "\n".join(logs)


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def single_run(tiny):
    out = tiny["base"] / "one"
    summary = sweep.main(tiny["config"], out, verbose=False)
    return out, summary


def _float(s):
    return math.nan if s == "" else float(s)


# ------------------------------------------------------------------------------ results


def test_rows_match_single_scenario_runs(tiny, single_run):
    out, summary = single_run
    rows = _rows(out / "scenarios.csv")
    assert list(rows[0]) == list(sweep.CSV_COLUMNS)
    assert len(rows) == N_SCENARIOS == summary["n_scenarios"]
    det, sim = tiny["det"], tiny["sim"]
    diagnose = jax.jit(fdi.diagnose)
    classes = ("no_fault", *mj.FAULT_NAMES)
    n_checked = 0
    for row in rows:
        mag, onset = float(row["magnitude"]), float(row["onset_s"])
        k_on = round(onset / DT)
        k_off = N if row["fault"] == "injector" else k_on + round(float(row["duration_s"]) / DT)
        faults = mj.make_faults({row["fault"]: (mag, (k_on - 0.5) * DT, (k_off - 0.5) * DT)})
        key = jax.random.fold_in(jax.random.key(7), int(row["seed"]))
        traj = sim(key, faults)
        u, y = fdi.inputs_of(traj), traj.y_meas
        sim_ok = bool(traj.ok) and bool(np.isfinite(u).all() and np.isfinite(y).all())
        # f = -0.99 on the injector stalls the engine: never a crash; a scenario fails
        # exactly when the rollout fails or is non-finite, or the diagnosis (the free-run
        # model fed a stalled engine's inputs can leave its range) is non-finite; the
        # detector sees zeros for non-finite values, as in the sweep.
        d = diagnose(det, jnp.where(jnp.isfinite(u), u, 0.0), jnp.where(jnp.isfinite(y), y,
                                                                         0.0))
        ok = sim_ok and all(bool(np.isfinite(np.asarray(x)).all())
                            for x in (d.y_hat, d.filtered, d.scores_filtered))
        assert row["status"] == ("ok" if ok else "failed"), row
        if not ok:
            assert row["detected"] == row["tdr"] == row["far"] == row["isolated_as"] == ""
            assert row["delay_s"] == row["peak_score"] == row["isolated"] == ""
            continue
        n_checked += 1
        labels = np.asarray(traj.label)
        s = fdi.summarise_scenario(np.asarray(d.alarm), labels, dt=DT, warmup=WARMUP,
                                   grace=GRACE, decision=np.asarray(d.decision))
        alarm = np.asarray(d.alarm) & (np.arange(N) >= WARMUP)
        np.testing.assert_allclose(_float(row["far"]), s["detection"]["false_alarm_rate"],
                                   rtol=1e-12)
        win = alarm[k_on:min(k_off + GRACE, N)]
        if mag == 0:  # no fault: a false detection in the nominal window
            assert row["detected"] == ("true" if win.any() else "false")
            assert row["tdr"] == row["isolated"] == ""
        else:
            pf = s["detection"]["per_fault"][row["fault"]]
            assert row["detected"] == ("true" if pf["detected"] else "false")
            np.testing.assert_allclose(_float(row["tdr"]), pf["tdr"], rtol=1e-12)
            if pf["delay_s"] is not None:
                np.testing.assert_allclose(float(row["delay_s"]), pf["delay_s"], atol=1e-9)
            iso = s["isolation"]["per_fault"][row["fault"]]
            assert row["isolated"] == ("true" if iso["isolated"] else "false")
            if iso["delay_s"] is None:
                assert row["isolation_delay_s"] == ""
            else:
                np.testing.assert_allclose(float(row["isolation_delay_s"]), iso["delay_s"],
                                           atol=1e-9)
        if win.any():
            assert np.isclose(float(row["delay_s"]), np.argmax(win) * DT, atol=1e-9)
        in_fault = alarm & (np.arange(N) >= k_on) & (np.arange(N) < k_off)
        dec = np.asarray(d.decision)[in_fault]
        expect = classes[np.bincount(dec, minlength=7).argmax()] if dec.size else "no_fault"
        assert row["isolated_as"] == expect
        score = consecutive_score(d.filtered, det.thresholds.lower, det.thresholds.upper, 3)
        peak = np.max(np.asarray(score)[max(k_on, WARMUP):min(k_off + GRACE, N)])
        np.testing.assert_allclose(float(row["peak_score"]), peak, rtol=1e-9)
    # every ok row was checked against its single run; the stalled injector fails in both
    assert n_checked == N_SCENARIOS - summary["n_failed"] == 8


def test_summary_from_rows(single_run):
    out, summary = single_run
    rows = _rows(out / "scenarios.csv")
    assert summary["n_failed"] == sum(r["status"] == "failed" for r in rows) == 2
    assert summary["version"] == mj.__version__
    assert summary["config"]["samples"] == N and summary["config"]["seed"] == 7
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["per_fault"].keys() == summary["per_fault"].keys()
    for name, table in summary["per_fault"].items():
        mine = [r for r in rows if r["fault"] == name]
        for m in table["magnitudes"]:
            cell = table[sweep.mag_key(m)]
            got = [r for r in mine if float(r["magnitude"]) == m]
            ok = [r for r in got if r["status"] == "ok"]
            assert cell["n"] == len(got) and cell["n_failed"] == len(got) - len(ok)
            if not ok:  # failed scenarios are never averaged
                assert cell["detection_probability"] is None and cell["tdr"] is None
                continue
            assert cell["detection_probability"] == np.mean([r["detected"] == "true"
                                                             for r in ok])
            delays = [float(r["delay_s"]) for r in ok if r["detected"] == "true"]
            if delays:
                np.testing.assert_allclose(cell["mean_delay_s"], np.mean(delays), atol=1e-9)
                np.testing.assert_allclose(cell["p90_delay_s"], np.percentile(delays, 90),
                                           atol=1e-9)
        faulty = [r for r in mine if r["status"] == "ok" and float(r["magnitude"]) != 0]
        if faulty:
            mdf = fdi.minimum_detectable_fault([float(r["magnitude"]) for r in faulty],
                                               [r["detected"] == "true" for r in faulty],
                                               [float(r["far"]) for r in faulty])
            assert table["mdf"] == sweep.mdf_value(mdf, [float(r["magnitude"]) for r in
                                                         faulty])
            if isinstance(table["mdf"], dict):  # an explicit bound, never a bare null
                assert table["mdf"]["bound"] in ("below", "above")
            assert 0.0 <= table["auc"] <= 1.0
            assert len(table["roc"]["far"]) == len(ROC_SCALES)
        else:
            assert table["auc"] is None and table["mdf"] == {"value": None,
                                                             "bound": "untested"}
    conf = np.asarray(summary["confusion"]["counts"])
    assert conf.shape == (7, 7) and conf.sum() > 0
    for fig in ("detectability.png", "delay.png", "roc.png", "confusion.png"):
        assert (out / fig).stat().st_size > 0 and fig in summary["figures"]


def test_rerun_is_bit_identical_and_detector_cache(tiny, single_run, monkeypatch, tmp_path):
    """Same config and seed -> the same bytes; `train = "reproduce"` trains once, caches
    the detector in DIR/detector/ and reuses it."""
    import fdi

    calls = []

    class Trained:
        detector = tiny["det"]

    def fake_train(cfg, seed=0, *, progress=None, n_test=0):
        calls.append((cfg.dt, seed))
        return Trained()

    monkeypatch.setattr(fdi, "train_detector", fake_train)
    config = tmp_path / "train.toml"
    config.write_text(CONFIG.format(detector='train = "reproduce"\nquick = true'))
    out = tmp_path / "out"
    first = sweep.main(config, out, verbose=False)
    assert calls == [(DT, 0)] and not first["detector"]["cached"]
    assert (out / "detector" / "detector.json").is_file()
    second = sweep.main(config, out, verbose=False)
    assert calls == [(DT, 0)] and second["detector"]["cached"]
    ref = (single_run[0] / "scenarios.csv").read_bytes()
    assert (out / "scenarios.csv").read_bytes() == ref


def _same_rows(got, ref, exact_peak):
    """Rows equal: every discrete field identical; `peak_score` exactly or to rounding
    (two devices vectorise the rollout blocks and the scoring differently, so its last
    bits may differ); the rates, ratios of counts, exactly."""
    assert len(got) == len(ref)
    for r, q in zip(got, ref):
        for k in sweep.CSV_COLUMNS:
            if k == "peak_score" and not exact_peak:
                np.testing.assert_allclose(_float(r[k]), _float(q[k]), rtol=1e-12)
            else:
                assert r[k] == q[k], (k, r["scenario"])


def _comparable(summary):
    """A summary without what may differ between equal runs: timings and provenance."""
    drop = {"timings", "detector", "num_processes", "config_file"}
    return {k: v for k, v in summary.items() if k not in drop}


@pytest.mark.slow
def test_two_processes_equal_one(tiny, multi, single_run):
    """Two processes, separate --out folders: process 0's folder holds the result (equal
    to the one-process run's), process 1's none; results travelled by collectives."""
    _wait(multi, "two")
    out0, out1 = tiny["base"] / "two-0", tiny["base"] / "two-1"
    assert not (out1 / "scenarios.csv").exists() and not (out1 / "summary.json").exists()
    assert not (out1 / "chunks").exists() and not list(out0.glob("part-*"))
    ref = _rows(single_run[0] / "scenarios.csv")
    got = _rows(out0 / "scenarios.csv")
    # chunk i -> process i % 2: chunks 0 and 2 (scenarios 0-3, 8-9) ran on process 0's two
    # devices, chunk 1 (4-7) on process 1's one device, like the one-process run
    _same_rows(got, ref, exact_peak=False)
    ref_text = (single_run[0] / "scenarios.csv").read_text().splitlines()
    got_text = (out0 / "scenarios.csv").read_text().splitlines()
    assert got_text[0] == ref_text[0] and got_text[5:9] == ref_text[5:9]
    s1 = json.loads((out0 / "summary.json").read_text())
    s0 = json.loads((single_run[0] / "summary.json").read_text())
    assert _comparable(s1) == _comparable(s0)
    assert s1["num_processes"] == 2 and s1["fingerprint"] == s0["fingerprint"]
    assert s1["timings"]["devices"] == 2 and s1["timings"]["chunk_padded"] == 4
    assert "process 1 of 2" in Path(multi["two"][1][1].name).read_text()
    # --merge rewrites the outputs from process 0's chunk store alone
    again = sweep.main(tiny["config"], out0, merge_only=True, verbose=False)
    assert again["per_fault"] == s1["per_fault"]
    assert (out0 / "scenarios.csv").read_text().splitlines() == got_text


@pytest.mark.slow
def test_fewer_chunks_than_processes(tiny, multi, single_run):
    """One chunk, two processes: process 1 runs nothing, both finish cleanly, and the
    rows are the one-process run's (the four air_leak scenarios come first in both)."""
    _wait(multi, "few")
    got = (tiny["base"] / "few-0" / "scenarios.csv").read_text().splitlines()
    ref = (single_run[0] / "scenarios.csv").read_text().splitlines()
    assert len(got) == 5 and got == ref[:5]
    s = json.loads((tiny["base"] / "few-0" / "summary.json").read_text())
    assert s["n_scenarios"] == 4 and s["timings"]["n_chunks"] == 1
    assert not (tiny["base"] / "few-1" / "summary.json").exists()


def test_resume_after_kill(tiny, tmp_path):
    """A sweep SIGKILLed after its first chunk, resumed: the finished chunks are not run
    again, and scenarios.csv and summary.json equal an uninterrupted run's (but for the
    timings)."""
    tiny["killer"].join(SUBPROCESS_TIMEOUT_S)
    p, log = tiny["procs"]["killed"][0]
    p.wait(timeout=SUBPROCESS_TIMEOUT_S)
    log.flush()
    assert p.returncode == -signal.SIGKILL, Path(log.name).read_text()[-3000:]
    out = tiny["base"] / "killed"
    assert not (out / "summary.json").exists()
    done = sorted((out / "chunks").glob("chunk-*.npz"))
    assert 1 <= len(done) < 10
    stamps = {f.name: f.stat().st_mtime_ns for f in done}
    resumed = sweep.main(tiny["long"], out, resume=True, verbose=False)
    assert resumed["timings"]["chunks_reused"] == len(done)
    assert {f.name: f.stat().st_mtime_ns for f in done} == stamps  # not recomputed
    ref = sweep.main(tiny["long"], tmp_path / "ref", verbose=False)
    assert ref["timings"]["chunks_reused"] == 0
    assert (out / "scenarios.csv").read_bytes() == (tmp_path / "ref" /
                                                     "scenarios.csv").read_bytes()
    assert _comparable(resumed) == _comparable(ref)
    assert resumed["n_scenarios"] == 40
    # a finished sweep resumed again runs nothing and writes the same
    again = sweep.main(tiny["long"], out, resume=True, verbose=False)
    assert again["timings"]["chunks_reused"] == 10 and _comparable(again) == _comparable(ref)


def test_resume_refuses_changed_config_or_detector(tiny, single_run, tmp_path):
    out = tmp_path / "out"
    sweep.main(tiny["config"], out, verbose=False)
    noisy = _config(tmp_path, tiny["config"].read_text().replace('noise = "default"',
                                                                 "noise = 0.003"))
    with pytest.raises(sweep.ResumeMismatchError, match="config changed.*noise"):
        sweep.main(noisy, out, resume=True, verbose=False)
    # the same config, another detector in the same folder
    det_dir = save_detector(tmp_path / "det", tiny["det"], {"dt": DT})
    cfg = _config(tmp_path, CONFIG.format(detector=f'model = "{det_dir}"'), "own.toml")
    sweep.main(cfg, tmp_path / "own", verbose=False)
    other = eqx.tree_at(lambda d: d.thresholds.upper, tiny["det"],
                        tiny["det"].thresholds.upper * 1.5)
    save_detector(det_dir, other, {"dt": DT})
    with pytest.raises(sweep.ResumeMismatchError, match="detector changed"):
        sweep.main(cfg, tmp_path / "own", resume=True, verbose=False)
    # without --resume the old chunks are dropped and the sweep runs afresh
    fresh = sweep.main(cfg, tmp_path / "own", verbose=False)
    assert fresh["timings"]["chunks_reused"] == 0


# ------------------------------------------------------------------------------ bad input


def _config(tmp_path, text, name="c.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize("edit, error, match", [
    (("samples = 300", "sampels = 300"), sweep.UnknownKeyError, "did you mean 'samples'"),
    (("kind = \"prbs\"", "kind = \"prbs\"\nhold_mni_samples = 3"), sweep.UnknownKeyError,
     "hold_min_samples"),
    (("duration_s = 5.0\n\n[[fault]]\nname = \"injector\"",
      "duration_s = 5.0\nonset_s = 1.0\n\n[[fault]]\nname = \"injector\""),
     sweep.UnknownKeyError, "onsets_s"),
    (("magnitudes = [0.0, 0.5]", "magnitudes = [0.0, 1.2]"), sweep.MagnitudeRangeError,
     "air_leak"),
    (("magnitudes = [0.0, 0.5]", "magnitudes = [-0.1]"), sweep.MagnitudeRangeError, "leak"),
    (("magnitudes = [-0.99]", "magnitudes = [-1.0]"), sweep.MagnitudeRangeError, "injector"),
    (("magnitudes = [0.0, 0.5]", "magnitudes = []"), sweep.EmptyGridError, "magnitudes"),
    (("seeds = 2", "seeds = 0"), sweep.EmptyGridError, "seeds"),
    (("onsets_s = [10.0]", "onsets_s = [1.0]"), sweep.SweepConfigError, "warm-up"),
    (("name = \"air_leak\"", "name = \"air_leek\""), sweep.SweepConfigError,
     "did you mean 'air_leak'"),
    (("noise = \"default\"", "noise = \"loud\""), sweep.SweepConfigError, "noise"),
    (("kind = \"prbs\"", "kind = \"stair\""), sweep.SweepConfigError, "staircase"),
    (("chunk = 4", "chunk = 4\ndtype = \"float16\""), sweep.SweepConfigError, "dtype"),
])
def test_bad_config_named_errors(tiny, tmp_path, edit, error, match):
    text = CONFIG.format(detector=f'model = "{tiny["det_dir"]}"')
    assert edit[0] in text
    with pytest.raises(error, match=match):
        sweep.load_config(_config(tmp_path, text.replace(edit[0], edit[1], 1)))


@pytest.mark.slow  # a second compile of the whole sweep kernel in float32 (~12 s)
def test_float32_sweep_agrees_with_float64(tiny, single_run, tmp_path):
    """dtype = "float32": every scenario runs; detection and the fault-window statistics
    agree with the float64 sweep (the noise realisations differ: `jax.random` draws other
    numbers in float32, so rows are compared loosely, not bit for bit)."""
    text = tiny["config"].read_text().replace("chunk = 4", "chunk = 4\ndtype = \"float32\"")
    summary = sweep.main(_config(tmp_path, text), tmp_path / "f32", verbose=False)
    assert summary["config"]["dtype"] == "float32" and summary["n_failed"] == \
        single_run[1]["n_failed"]
    a, b = _rows(single_run[0] / "scenarios.csv"), _rows(tmp_path / "f32" / "scenarios.csv")
    assert [r["status"] for r in a] == [r["status"] for r in b]
    ok = [i for i, r in enumerate(a) if r["status"] == "ok" and r["magnitude"] != "0.0"]
    assert np.mean([a[i]["detected"] == b[i]["detected"] for i in ok]) >= 0.75


def test_empty_grid_missing_model_and_memory(tiny, tmp_path):
    text = CONFIG.format(detector=f'model = "{tiny["det_dir"]}"')
    head = text[:text.index("[[fault]]")]
    with pytest.raises(sweep.EmptyGridError):
        sweep.load_config(_config(tmp_path, head))
    missing = CONFIG.format(detector=f'model = "{tmp_path / "nowhere"}"')
    with pytest.raises(sweep.ModelNotFoundError, match="nowhere") as e:
        sweep.load_config(_config(tmp_path, missing))
    assert isinstance(e.value, FileNotFoundError) and isinstance(e.value, ValueError)
    with pytest.raises(sweep.SweepConfigError, match="no such file"):
        sweep.load_config(tmp_path / "absent.toml")
    with pytest.raises(sweep.SweepConfigError, match="valid TOML"):
        sweep.load_config(_config(tmp_path, "samples = = 3"))
    # a chunk that cannot fit: estimated from samples x state x dtype against the RAM
    with pytest.raises(sweep.ChunkTooLargeError, match="chunk <="):
        sweep.check_memory(10**6, 2070, available=8 * 2**30)
    sweep.check_memory(1024, 2070, available=64 * 2**30)


def test_cli_parser(tiny, tmp_path):
    ap = argparse.ArgumentParser(prog="mvem-fdi")
    sub = ap.add_subparsers(dest="command", required=True)
    sweep.add_parser(sub)
    args = ap.parse_args(["sweep", "--config", "c.toml", "--out", "o", "--coordinator",
                          "127.0.0.1:1234", "--num-processes", "2", "--process-id", "1"])
    assert (args.config, args.out, args.coordinator, args.num_processes, args.process_id) == \
        ("c.toml", "o", "127.0.0.1:1234", 2, 1)
    assert args.func is sweep.cmd_sweep
    bad = _config(tmp_path, CONFIG.format(detector=f'model = "{tiny["det_dir"]}"')
                  .replace("chunk = 4", "chunkk = 4"))
    args = ap.parse_args(["sweep", "--config", str(bad), "--out", str(tmp_path / "o")])
    with pytest.raises(sweep.UnknownKeyError, match="did you mean 'chunk'"):
        args.func(args)
    with pytest.raises(sweep.SweepConfigError, match="--coordinator"):
        sweep.main(bad, tmp_path / "o", num_processes=2, process_id=1)


# ------------------------------------------------------------------------------ pieces


def test_consecutive_score_is_band_exceedance_held():
    rng = np.random.default_rng(3)
    e = jnp.asarray(rng.normal(size=(200, 4)))
    th = fdi.Thresholds(lower=[-1.5, -2.0, -1.0, -1.2], upper=[1.0, 2.5, 1.1, 1.4])
    score = jax.jit(consecutive_score, static_argnums=3)
    alarm = jax.jit(lambda e, th, n: fdi.detect(e, th, n).alarm, static_argnums=2)
    np.testing.assert_array_equal(score(e, th.lower, th.upper, 1), fdi.band_exceedance(e, th))
    centre = 0.5 * (th.lower + th.upper)
    scaled = fdi.Thresholds(centre + 2.0 * (th.lower - centre),
                            centre + 2.0 * (th.upper - centre))
    for n in (1, 3):  # score > alpha <=> the detector with the bands scaled by alpha alarms
        s = np.asarray(score(e, th.lower, th.upper, n))
        np.testing.assert_array_equal(s > 1.0, alarm(e, th, n))
        np.testing.assert_array_equal(s > 2.0, alarm(e, scaled, n))


def test_grid_order_padding_and_staircase():
    from fdi import _sweep

    spec = _sweep.SweepSpec(n_samples=100, dt=0.1, warmup=10)
    faults = [_sweep.FaultAxis("air_leak", (0.0, 0.1), (2.0, 3.0), 0.5),
              _sweep.FaultAxis("injector", (-0.2,), (4.0,), math.inf)]
    grid = _sweep.make_grid(faults, [_sweep.ScheduleAxis(), _sweep.ScheduleAxis(
        kind="prbs", amplitude_kg_s=5e-5)], 3, spec)
    assert grid.size == (2 * 2 + 1) * 2 * 3
    assert grid.seed[:6].tolist() == [0, 1, 2, 0, 1, 2]  # seed fastest, then schedule
    assert grid.schedule_id[:6].tolist() == [0, 0, 0, 1, 1, 1]
    assert grid.amplitude[:6].tolist() == [0.0] * 3 + [5e-5] * 3
    assert (grid.k_on[0], grid.k_off[0]) == (20, 25)
    assert (grid.k_on[-1], grid.k_off[-1]) == (40, 100)  # inf: to the end of the run
    chunk, n_real = _sweep.pad_chunk(grid, 24, 8)
    assert n_real == 6 and chunk.valid.tolist() == [True] * 6 + [False] * 2
    assert chunk.seed[-1] == grid.seed[-1]
    assert _sweep.padded_chunk_size(5, 2) == 6 and _sweep.padded_chunk_size(5, 2, 3) == 6
    assert _sweep.my_chunks(5, 1, 2) == [1, 3]
    st = np.asarray(_sweep._staircase(40, jnp.asarray(20.0), jnp.asarray(35.0), 5,
                                      jnp.float64))
    assert st[::5].tolist() == [20.0, 25.0, 30.0, 35.0, 30.0, 25.0, 20.0, 25.0]


# ------------------------------------------------------------------------------ detector io


def _synthetic_detector(classifier=True):
    rng = np.random.default_rng(5)
    spec = fdi.RegressorSpec.preset("paper_text")
    d = spec.n_regressors(2, 4)
    net = fdi.RBFNetwork(jnp.asarray(rng.uniform(size=(6, d))), jnp.asarray(0.731234567891),
                         jnp.asarray(rng.normal(size=(4, 6))), jnp.asarray(rng.normal(size=4)))
    model = fdi.NARXModel(net, fdi.MinMaxScaler(jnp.asarray([20.0, 1e-3]),
                                                jnp.asarray([60.0, 4e-3])),
                          fdi.MinMaxScaler(jnp.asarray([800.0, 0.3, 290.0, 13.0]),
                                           jnp.asarray([5000.0, 1.0, 310.0, 16.0])), spec)
    clf = None
    if classifier:
        cnet = fdi.RBFNetwork(jnp.asarray(rng.uniform(size=(5, 4))),
                              jnp.asarray(rng.uniform(0.5, 1.0, size=5)),
                              jnp.asarray(rng.normal(size=(7, 5))),
                              jnp.asarray(rng.normal(size=7)))
        clf = fdi.FaultClassifier(fdi.MinMaxScaler(jnp.asarray(-rng.uniform(size=4)),
                                                   jnp.asarray(rng.uniform(size=4))), cnet)
    th = fdi.Thresholds(lower=-rng.uniform(0.01, 0.1, 4), upper=rng.uniform(0.01, 0.1, 4))
    return fdi.Detector(model, th, clf, 0.9123456789, 0.1, n_consecutive=4, scaled=False)


def _assert_identical(a, b):
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    assert ta == tb and len(la) == len(lb)
    for x, y in zip(la, lb):
        assert x.dtype == y.dtype and x.shape == y.shape
        assert np.asarray(x).tobytes() == np.asarray(y).tobytes()


@pytest.mark.parametrize("classifier", [True, False])
def test_detector_round_trip_bit_for_bit(tmp_path, classifier):
    det = _synthetic_detector(classifier)
    meta = {"train": "reproduce", "seed": 3, "dt": 0.1}
    save_detector(tmp_path / "d", det, meta)
    back, meta2 = load_detector(tmp_path / "d")
    _assert_identical(det, back)
    assert meta2 == meta and back.n_consecutive == 4 and back.scaled is False
    assert (back.classifier is None) == (not classifier)
    assert not any(p.name.endswith(".tmp") for p in (tmp_path / "d").iterdir())
    assert eqx.tree_equal(det, back)  # same treedef (static fields) and equal leaves


def test_detector_load_errors(tmp_path):
    with pytest.raises(DetectorNotFoundError, match="does not exist"):
        load_detector(tmp_path / "none")
    d = save_detector(tmp_path / "d", _synthetic_detector(), {})
    side = json.loads((d / "detector.json").read_text())
    (d / "detector.json").write_text(json.dumps(dict(side, format_version=99)))
    with pytest.raises(DetectorFormatError, match="version 99"):
        load_detector(d)
    (d / "detector.json").write_text(json.dumps(side))
    leaves = (d / "detector.eqx").read_bytes()
    (d / "detector.eqx").write_bytes(leaves[:-8] + b"\0" * 8)
    with pytest.raises(DetectorFormatError, match="SHA-256"):
        load_detector(d)
    (d / "detector.eqx").unlink()
    with pytest.raises(DetectorNotFoundError, match="leaf file"):
        load_detector(d)
    with pytest.raises(ValueError, match="JSON-serialisable"):
        save_detector(tmp_path / "e", _synthetic_detector(), {"x": object()})


def test_mdf_value_is_a_number_or_an_explicit_bound():
    assert sweep.mdf_value(0.05, [0.0, 0.02, -0.05, 0.1]) == 0.05  # 0.02 tried and missed
    assert sweep.mdf_value(0.02, [0.02, 0.1]) == {"value": None, "bound": "below",
                                                  "smallest_tried": 0.02}
    assert sweep.mdf_value(None, [-0.1, 0.02]) == {"value": None, "bound": "above",
                                                   "largest_tried": 0.1}
    assert sweep.mdf_value(None, [0.0]) == {"value": None, "bound": "untested"}


def test_streaming_summary_is_chunking_invariant(tiny, single_run):
    """The summary from streaming aggregates does not depend on how the results are cut
    into chunks (one call with every scenario, or chunks of 1 and of 3)."""
    from fdi.commands._sweep_out import SummaryAccumulator

    out, summary = single_run
    parts = list(sweep.iter_results(out))
    index = np.concatenate([i for i, _ in parts])
    res = {k: np.concatenate([r[k] for _, r in parts]) for k in parts[0][1]}
    assert index.tolist() == list(range(N_SCENARIOS))
    cfg = sweep.load_config(tiny["config"])
    grid_spec = (sweep.get_detector(cfg, out, verbose=False), cfg)
    from fdi.commands._sweep_run import _setup

    _, _, _, spec, grid = _setup(cfg, *grid_spec[0])
    from fdi._sweep import result_schema

    for k, (shape, dtype) in result_schema(spec).items():  # the chunks' columns, as declared
        assert res[k].shape == (N_SCENARIOS, *shape) and res[k].dtype == dtype, k
    whole = sweep.summarise(grid, res, spec, cfg)
    for step in (1, 3):
        acc = SummaryAccumulator(grid, spec)
        for a in range(0, N_SCENARIOS, step):
            acc.add(index[a:a + step], {k: v[a:a + step] for k, v in res.items()})
        assert acc.summary(cfg) == whole
    assert whole["per_fault"] == summary["per_fault"]


def test_chunk_store_commits_resumes_and_refuses(tmp_path):
    from fdi.commands._sweep_store import ChunkStore, chunk_path

    kw = dict(fingerprint="f" * 64, config={"samples": 300, "detector": {"model": "d"}},
              detector_sha256="a" * 64, chunk=4, n_chunks=3, n_scenarios=10)
    store = ChunkStore(tmp_path, resume=False, **kw)
    assert store.missing() == [0, 1, 2] and store.bounds(2) == (8, 10)
    rng = np.random.default_rng(0)
    res = {"ok": rng.random(2) > 0.5, "far": rng.random(2),
           "roc_detected": rng.integers(0, 9, (2, 5))}
    store.write(2, res)
    with pytest.raises(ValueError, match="rows"):
        store.write(0, res)  # chunk 0 has four scenarios, not two
    (store.dir / ".chunk-000001.npz.abc.tmp").write_bytes(b"half a chunk")  # a kill
    again = ChunkStore(tmp_path, resume=True, **kw)
    assert again.reused == {2} and again.missing() == [0, 1]
    assert not list(store.dir.glob("*.tmp"))
    index, back = again.read(2)
    assert index.tolist() == [8, 9] and back.keys() == res.keys()
    for k in res:
        np.testing.assert_array_equal(back[k], res[k])
        assert back[k].dtype == res[k].dtype
    with pytest.raises(sweep.ResumeMismatchError, match="chunks of 4 scenarios"):
        ChunkStore(tmp_path, resume=True, **dict(kw, chunk=8, n_chunks=2, fingerprint="f" * 64))
    with pytest.raises(sweep.ResumeMismatchError, match="changed: detector.model"):
        ChunkStore(tmp_path, resume=True, **dict(kw, config={"samples": 300,
                                                             "detector": {"model": "e"}}))
    fresh = ChunkStore(tmp_path, resume=False, **kw)  # without --resume: start afresh
    assert fresh.missing() == [0, 1, 2] and not chunk_path(fresh.dir, 2).exists()


def test_cast_floats_casts_float_jax_arrays_only():
    from fdi._sweep import cast_floats

    tree = {"x": jnp.ones(3, jnp.float64), "k": jnp.arange(3), "b": jnp.ones(2, bool),
            "np": np.ones(2), "n": 1.5}
    out = cast_floats(tree, "float32")
    assert out["x"].dtype == jnp.float32 and out["k"].dtype == tree["k"].dtype
    assert out["b"].dtype == jnp.bool_ and out["np"].dtype == np.float64 and out["n"] == 1.5
    np.testing.assert_array_equal(out["x"], np.ones(3, np.float32))
