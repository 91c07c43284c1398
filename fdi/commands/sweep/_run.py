"""The sweep's run: the detector (a saved one, or trained as `reproduce` trains it and cached
in `DIR/detector/`), the spec (`resolve`) and the grid, the library's `fdi.sweep.run_sweep`
with the chunk store as its sink (in rounds over several processes, `_dist`), and the
outputs (`_out`). `fdi.commands.sweep.main` is the entry point."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from pathlib import Path

import jax

import fdi
import mvem_jax as mj
from fdi.sweep import ChunkStore, cast_floats, make_grid, padded_chunk_size, run_sweep

from . import _dist as dist
from ._config import SweepConfig, check_memory, load_config, resolve
from ._out import finish
from ._schema import EngineConfigError, SweepConfigError

# ------------------------------------------------------------------------------ detector


def _train_config(cfg: SweepConfig) -> fdi.TrainConfig:
    base = fdi.TrainConfig.quick() if cfg.detector["quick"] else fdi.TrainConfig()
    return dataclasses.replace(base, dt=cfg.dt, controller=cfg.controller)


def train_detector(cfg: SweepConfig) -> fdi.Detector:
    """The detector of `[detector] train = "reproduce"`: `fdi.train_detector` (as
    `mvem-fdi reproduce` trains it; its quick config for `quick`) at the sweep's dt, from
    `[detector] seed`."""
    return fdi.train_detector(_train_config(cfg), cfg.detector["seed"]).detector


def _train_meta(cfg: SweepConfig) -> dict:
    """What a trained detector is saved with (and reused for), as JSON data."""
    meta = {"train": "reproduce", "quick": cfg.detector["quick"], "seed": cfg.detector["seed"],
            "dt": cfg.dt, "config": dataclasses.asdict(_train_config(cfg)),
            "version": mj.__version__}
    return json.loads(json.dumps(meta))


def detector_meta(cfg: SweepConfig) -> dict:
    """The meta of the detector the sweep uses, known before it is loaded or trained."""
    if "model" in cfg.detector:
        return fdi.read_detector_meta(cfg.detector["model"])["meta"]
    return _train_meta(cfg)


def get_detector(cfg: SweepConfig, out: Path, *, verbose: bool = True):
    """The detector and where it lives: `(detector, info)`; trains and caches it in
    `out/detector/` for `train = "reproduce"` (reused when its metadata match)."""
    if "model" in cfg.detector:
        det, meta = fdi.load_detector(cfg.detector["model"])
        info = fdi.read_detector_meta(cfg.detector["model"])
        if "dt" in meta and float(meta["dt"]) != cfg.dt:
            raise SweepConfigError(f"[detector].model was trained at dt = {meta['dt']} s but "
                                   f"the sweep has dt = {cfg.dt} s")
        return det, {"path": str(cfg.detector["model"]), "meta": meta,
                     "sha256": info["leaves_sha256"], "cached": True}
    where = out / "detector"
    want = _train_meta(cfg)
    try:
        det, meta = fdi.load_detector(where)
    except (FileNotFoundError, ValueError):
        det, meta = None, None
    if meta == want:
        if verbose:
            print(f"detector: reusing {where}", flush=True)
        return det, {"path": str(where), "meta": meta,
                     "sha256": fdi.read_detector_meta(where)["leaves_sha256"], "cached": True}
    if verbose:
        print(f"detector: training as `reproduce` ({'quick' if want['quick'] else 'full'} "
              f"config, seed {want['seed']}) ...", flush=True)
    t = time.perf_counter()
    det = train_detector(cfg)
    fdi.save_detector(where, det, want)
    if verbose:
        print(f"detector: trained in {time.perf_counter() - t:.1f} s, saved to {where}",
              flush=True)
    return det, {"path": str(where), "meta": want, "cached": False,
                 "sha256": fdi.read_detector_meta(where)["leaves_sha256"]}


# ------------------------------------------------------------------------------ the run


def fingerprint(cfg: SweepConfig, det_sha: str) -> str:
    """The SHA-256 of the normalised config and the detector's leaves (the chunk store's)."""
    text = json.dumps({"config": cfg.as_dict(), "detector": det_sha}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _grid(cfg: SweepConfig, spec):
    """The grid; the plants are drawn from the nominal float64 engine (cast in the kernel)."""
    try:
        return make_grid(cfg.faults, cfg.schedules, cfg.seeds, spec, cfg.engine)
    except ValueError as e:
        if cfg.engine is None:
            raise
        key = "dispersion" if cfg.engine.dispersion else "plant"
        raise EngineConfigError(f"[engine].{key}: {e}") from None


def run(config_path, out_dir, *, num_processes: int = 1, process_id: int = 0,
        merge_only: bool = False, resume: bool = False, write_csv: bool | None = None,
        verbose: bool = True, t_start: float | None = None) -> dict:
    """The sweep after `jax.distributed` is up (`fdi.commands.sweep.main`)."""
    t_start = time.perf_counter() if t_start is None else t_start
    multi = num_processes > 1 and not merge_only
    lead = process_id == 0
    cfg = load_config(config_path, check_model=lead or not multi)
    out = mj.output_dir(out_dir)
    if multi:
        dist.check_same(json.dumps(cfg.as_dict(), sort_keys=True), "config")
    devices = jax.local_devices()
    # every process cuts the grid into the same chunks: a multiple of each one's devices
    per_process: dict[int, int] = {}
    for d in jax.devices():
        per_process[d.process_index] = per_process.get(d.process_index, 0) + 1
    multiple = math.lcm(*per_process.values())
    check_memory(cfg.chunk, cfg.samples, len(devices), multiple=multiple)
    t = time.perf_counter()
    meta = detector_meta(cfg) if lead else None  # before any training: a bad onset fails now
    if multi:
        sent = dist.broadcast_bytes(json.dumps(meta).encode() if lead else None,
                                    "the detector's metadata")
        meta = json.loads(sent)
    spec = resolve(cfg, meta)
    det, det_info = get_detector(cfg, out, verbose=verbose) if lead else (None, None)
    if multi:
        det, det_info = dist.share_detector(det, det_info, process_id)
    params = mj.EngineParams()
    table = mj.calibrate_feedforward(params)
    controller = mj.Controller(table, mj.controller_gains(cfg.controller, params, table))
    adapt = cfg.adapt
    if cfg.dtype != "float64":  # calibrated and trained in float64, then cast
        det, adapt, params, controller = cast_floats((det, adapt, params, controller),
                                                     cfg.dtype)
    grid = _grid(cfg, spec)
    setup_s = time.perf_counter() - t
    fp = fingerprint(cfg, det_info["sha256"])
    common = {"detector": det_info, "config_file": str(cfg.path), "fingerprint": fp}
    size = padded_chunk_size(cfg.chunk, len(devices), multiple)
    n_chunks = -(-grid.size // size)
    store = None
    if lead:
        store = ChunkStore(out, fingerprint=fp, config=cfg.as_dict(),
                           detector_sha256=det_info["sha256"], chunk=size, n_chunks=n_chunks,
                           n_scenarios=grid.size, resume=resume or merge_only)
    if merge_only:
        return finish(out, cfg, grid, spec, store, dict(common, timings={}),
                      write_csv=write_csv, verbose=verbose)
    todo = store.missing() if lead else None
    if multi:
        todo = dist.broadcast_todo(todo, n_chunks)
    n_reused = n_chunks - len(todo)
    n_todo = sum(min(size, grid.size - i * size) for i in todo)
    if verbose:
        print(f"sweep: {grid.size} scenarios x {cfg.samples} samples, {n_chunks} chunk(s) of "
              f"{size} on {len(devices)} device(s)"
              + (f", process {process_id} of {num_processes}" if num_processes > 1 else "")
              + (f"; resuming: {n_reused} chunk(s) done, {len(todo)} to run" if n_reused
                 else ""), flush=True)

    def gather(i, res):
        """One round: every process's chunk reaches process 0's store."""
        got = dist.gather_round(i, res, spec, size)
        for j, r in got if lead else ():
            store.write(j, r)
        return sum(len(r["ok"]) for _, r in got)

    sweep = run_sweep(det, params, controller, grid, spec, adapt=adapt, chunk=cfg.chunk,
                      devices=devices, chunks=todo, process_id=process_id if multi else 0,
                      num_processes=num_processes if multi else 1, chunk_multiple=multiple,
                      sink=gather if multi else store.write, ahead=not multi,
                      progress=verbose, before_run=(lambda: dist.barrier(
                          "mvem-fdi sweep: compiled")) if multi else None)
    if multi:  # the rounds in which this process has no chunk
        for _ in range(-(-len(todo) // num_processes) - len(sweep.chunks)):
            gather(-1, None)
    rate = n_todo / sweep.run_s if sweep.run_s > 0 and n_todo else None  # None: nothing run
    timings = {"setup_s": setup_s, "compile_s": sweep.compile_s, "run_s": sweep.run_s,
               "scenarios_per_s": rate,
               "scenario_samples_per_s": None if rate is None else rate * cfg.samples,
               "chunk_padded": size, "n_chunks": n_chunks, "chunks_reused": n_reused,
               "devices": sweep.n_devices, "device_kind": devices[0].device_kind,
               "process_id": process_id}
    if verbose and rate is not None:
        print(f"sweep: compile {sweep.compile_s:.1f} s, run {sweep.run_s:.1f} s ({rate:.1f} "
              f"scenarios/s, {rate * cfg.samples:.3g} scenario-samples/s)", flush=True)
    if not lead:
        return {"process_id": process_id, "n_run": sweep.n_run, "timings": timings,
                "fingerprint": fp}
    timings["total_s"] = time.perf_counter() - t_start
    return finish(out, cfg, grid, spec, store,
                  dict(common, timings=timings, num_processes=num_processes),
                  write_csv=write_csv, verbose=verbose)
