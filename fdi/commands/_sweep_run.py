"""The sweep's driver: the detector, the set-up, the chunk loop (one process or rounds
over several, `_sweep_dist`), the chunk store (`_sweep_store`) and the streamed outputs
(`_sweep_out`). `fdi.commands.sweep.main` is the entry point."""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import math
import time
from pathlib import Path

import fdi
import mvem_jax as mj

from ._sweep_config import SweepConfig, SweepConfigError, check_memory, load_config
from ._sweep_out import SummaryAccumulator, csv_columns, csv_rows

FORMAT_VERSION = 2  # of summary.json (2: mdf is a number or an explicit bound; chunks/)
CSV_AUTO_MAX = 200_000  # --csv auto: scenarios.csv up to this many scenarios


class PartsIncompleteError(RuntimeError):
    """The chunk store of a sweep is missing chunks (`--merge` before the run finished)."""


# ------------------------------------------------------------------------------ detector


def _train_meta(cfg: SweepConfig) -> dict:
    import mvem_jax as mj
    rc = _reproduce_config(cfg)
    return {"train": "reproduce", "quick": cfg.detector["quick"], "seed": cfg.detector["seed"],
            "dt": cfg.dt, "config": dataclasses.asdict(rc), "version": mj.__version__}


def _reproduce_config(cfg: SweepConfig):
    base = fdi.TrainConfig.quick() if cfg.detector["quick"] else fdi.TrainConfig()
    return dataclasses.replace(base, dt=cfg.dt)


def _json_roundtrip(x):
    return json.loads(json.dumps(x))


def get_detector(cfg: SweepConfig, out: Path, *, verbose: bool = True):
    """The detector and where it lives: `(detector, info)`; trains and caches it in
    `out/detector/` for `train = "reproduce"` (reused when its metadata match)."""
    from fdi._detection._detector_io import load_detector, read_detector_meta, save_detector

    if "model" in cfg.detector:
        det, meta = load_detector(cfg.detector["model"])
        info = read_detector_meta(cfg.detector["model"])
        if "dt" in meta and float(meta["dt"]) != cfg.dt:
            raise SweepConfigError(f"[detector].model was trained at dt = {meta['dt']} s but "
                                   f"the sweep has dt = {cfg.dt} s")
        return det, {"path": str(cfg.detector["model"]), "meta": meta,
                     "sha256": info["leaves_sha256"], "cached": True}
    where = out / "detector"
    want = _json_roundtrip(_train_meta(cfg))

    def cached():
        try:
            det, meta = load_detector(where)
        except (FileNotFoundError, ValueError):
            return None
        if meta != want:
            return None
        return det, {"path": str(where), "meta": meta,
                     "sha256": read_detector_meta(where)["leaves_sha256"]}

    hit = cached()
    if hit is not None:
        if verbose:
            print(f"detector: reusing {where}", flush=True)
        return hit[0], dict(hit[1], cached=True)

    if verbose:
        print(f"detector: training as `reproduce` ({'quick' if want['quick'] else 'full'} "
              f"config, seed {want['seed']}) ...", flush=True)
    t = time.perf_counter()
    tr = fdi.train_detector(_reproduce_config(cfg), cfg.detector["seed"])
    save_detector(where, tr.detector, want)
    if verbose:
        print(f"detector: trained in {time.perf_counter() - t:.1f} s, saved to {where}",
              flush=True)
    return tr.detector, {"path": str(where), "meta": want, "cached": False,
                         "sha256": read_detector_meta(where)["leaves_sha256"]}



# ------------------------------------------------------------------------------ set-up


def _fingerprint(cfg: SweepConfig, det_sha: str) -> str:
    text = json.dumps({"config": cfg.as_dict(), "detector": det_sha}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _spec(cfg: SweepConfig, det_meta: dict):
    from fdi._sweep import SweepSpec

    trained = det_meta.get("config", {}) if isinstance(det_meta, dict) else {}
    warmup = cfg.warmup if cfg.warmup is not None else int(trained.get("warmup", 50))
    grace = cfg.grace if cfg.grace is not None else int(trained.get("grace", 50))
    extra = ({} if cfg.engine is None else
             {"options": cfg.engine.options, "sensors": cfg.engine.sensors})
    if cfg.adapt is not None:
        extra["adapt"] = cfg.adapt
    return SweepSpec(n_samples=cfg.samples, dt=cfg.dt, warmup=warmup, grace=grace,
                     seed=cfg.seed, noise=cfg.noise,
                     staircase=cfg.schedules[0].kind == "staircase", **extra)


def _setup(cfg, det, det_info):
    import mvem_jax as mj
    from fdi import _sweep

    params = mj.EngineParams()
    controller = mj.default_controller(params)
    if cfg.dtype != "float64":  # calibrated and trained in float64, then cast
        det, params, controller = _sweep.cast_floats((det, params, controller), cfg.dtype)
    spec = _spec(cfg, det_info["meta"])
    for f in cfg.faults:  # now that the warm-up is known
        for on in f.onsets_s:
            if round(on / cfg.dt) < spec.warmup:
                raise SweepConfigError(f"fault {f.name!r}: onset {on} s lies in the warm-up "
                                       f"({spec.warmup} samples of {cfg.dt} s)")
    try:  # the plants: drawn from the nominal engine, in float64 (cast in the kernel)
        grid = _sweep.make_grid(cfg.faults, cfg.schedules, cfg.seeds, spec, cfg.engine)
    except ValueError as e:
        if cfg.engine is None or isinstance(e, SweepConfigError):
            raise
        from ._sweep_config import EngineConfigError

        raise EngineConfigError(f"[engine].dispersion: {e}") from None
    return det, params, controller, spec, grid


# ------------------------------------------------------------------------------ outputs


def finish(out: Path, cfg: SweepConfig, grid, spec, store, extra: dict, *,
           write_csv: bool | None = None, verbose: bool = True) -> dict:
    """`scenarios.csv` (streamed, when `write_csv` or, for None, up to `CSV_AUTO_MAX`
    scenarios), `summary.json` (streaming aggregates) and the figures, from the chunk
    store, one chunk in memory at a time."""
    import mvem_jax as mj

    from ._sweep_figures import write_figures

    missing = store.missing()
    if missing:
        raise PartsIncompleteError(
            f"{store.dir}: {len(missing)} of {store.n_chunks} chunks are missing (first: "
            f"{missing[:5]}); finish the sweep with --resume")
    write_csv = grid.size <= CSV_AUTO_MAX if write_csv is None else bool(write_csv)
    acc = SummaryAccumulator(grid, spec)

    def each_chunk(w=None):
        for i in range(store.n_chunks):
            index, res = store.read(i)
            acc.add(index, res)
            if w is not None:
                w.writerows(csv_rows(grid, index, res, spec))

    csv_path = out / "scenarios.csv"
    if write_csv:
        def write(tmp):
            with open(tmp, "w", newline="") as f:
                w = csv.writer(f, lineterminator="\n")
                w.writerow(csv_columns(grid))
                each_chunk(w)

        mj.atomic_write(csv_path, write)
    else:
        csv_path.unlink(missing_ok=True)  # never a stale one from another run
        each_chunk()
    summary = acc.summary(cfg)
    summary.update(extra)
    summary["version"] = mj.__version__
    summary["format_version"] = FORMAT_VERSION
    summary["results"] = {"chunks": f"{store.dir.name}/", "format": "npz",
                          "n_chunks": store.n_chunks, "chunk": store.chunk,
                          "scenarios_csv": write_csv}
    summary["figures"] = write_figures(out, summary)
    mj.write_json(out / "summary.json", summary)  # last: its presence marks a complete run
    if verbose:
        print(f"wrote {csv_path if write_csv else store.dir} ({summary['n_scenarios']} "
              f"scenarios, {summary['n_failed']} failed), {out / 'summary.json'} and "
              f"{len(summary['figures'])} figures", flush=True)
    return summary


# ------------------------------------------------------------------------------ driver


def _bar(total: int, initial: int, desc: str):
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, unit="scen", desc=desc, dynamic_ncols=True,
                smoothing=0.1)


def run(config_path, out_dir, *, num_processes: int = 1, process_id: int = 0,
        merge_only: bool = False, resume: bool = False, write_csv: bool | None = None,
        verbose: bool = True, t_start: float | None = None) -> dict:
    """The sweep after `jax.distributed` is up (`fdi.commands.sweep.main`)."""
    import jax

    from fdi import _sweep

    from . import _sweep_dist as dist
    from ._sweep_store import ChunkStore

    t_start = time.perf_counter() if t_start is None else t_start
    multi = num_processes > 1 and not merge_only
    lead = process_id == 0
    cfg = load_config(config_path, check_model=lead or not multi)
    out = mj.output_dir(out_dir)
    if multi:
        dist.check_same(json.dumps(cfg.as_dict(), sort_keys=True), "config")
    devices = jax.local_devices()
    # every process cuts the grid into the same chunks: pad to a multiple of each
    # process's device count
    per_process: dict[int, int] = {}
    for d in jax.devices():
        per_process[d.process_index] = per_process.get(d.process_index, 0) + 1
    multiple = math.lcm(*per_process.values())
    check_memory(cfg.chunk, cfg.samples, len(devices), multiple=multiple)
    t = time.perf_counter()
    det, det_info = get_detector(cfg, out, verbose=verbose) if lead else (None, None)
    if multi:
        det, det_info = dist.share_detector(det, det_info, process_id)
    det, params, controller, spec, grid = _setup(cfg, det, det_info)
    setup_s = time.perf_counter() - t
    fingerprint = _fingerprint(cfg, det_info["sha256"])
    common = {"detector": det_info, "config_file": str(cfg.path), "fingerprint": fingerprint}
    size = _sweep.padded_chunk_size(cfg.chunk, len(devices), multiple)
    n_chunks = -(-grid.size // size)
    store = None
    if lead:
        store = ChunkStore(out, fingerprint=fingerprint, config=cfg.as_dict(),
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
    kern = _sweep.SweepKernel(det, params, controller, spec, cfg.chunk, devices, multiple)
    mine = todo if not multi else todo[process_id::num_processes]
    if mine:  # compiled before the clock starts (a process without a chunk never compiles)
        kern.compile(_sweep.pad_chunk(grid, mine[0] * size, size)[0])
    if multi:  # every process starts the clock when all have compiled
        dist.barrier("mvem-fdi sweep: compiled")
    bar = _bar(grid.size, grid.size - n_todo, "sweep") if verbose and lead else None
    t0 = time.perf_counter()
    n_mine = 0

    def commit(i, res):
        store.write(i, res)
        if bar is not None:
            bar.update(len(res["ok"]))

    if not multi:
        for i, res in _sweep.iter_chunks(kern, grid, todo, spec):
            commit(i, res)
            n_mine += len(res["ok"])
    else:
        rounds = -(-len(todo) // num_processes)
        for r in range(rounds):
            res, cid = None, -1
            if r < len(mine):
                cid = mine[r]
                (_, res), = _sweep.iter_chunks(kern, grid, [cid], spec, ahead=False)
                n_mine += len(res["ok"])
            for i, got in dist.gather_round(cid, res, spec, size):
                if lead:
                    commit(i, got)
    run_s = time.perf_counter() - t0
    if bar is not None:
        bar.close()
    compile_s = kern.compile_s if mine else 0.0
    rate = n_todo / run_s if run_s > 0 and n_todo else None  # None: nothing left to run
    timings = {"setup_s": setup_s, "compile_s": compile_s, "run_s": run_s,
               "scenarios_per_s": rate,
               "scenario_samples_per_s": None if rate is None else rate * cfg.samples,
               "chunk_padded": size, "n_chunks": n_chunks, "chunks_reused": n_reused,
               "devices": kern.n_devices, "device_kind": devices[0].device_kind,
               "process_id": process_id}
    if verbose and rate is not None:
        print(f"sweep: compile {compile_s:.1f} s, run {run_s:.1f} s ({rate:.1f} scenarios/s, "
              f"{rate * cfg.samples:.3g} scenario-samples/s)", flush=True)
    if not lead:
        return {"process_id": process_id, "n_run": n_mine, "timings": timings,
                "fingerprint": fingerprint}
    timings["total_s"] = time.perf_counter() - t_start
    return finish(out, cfg, grid, spec, store,
                  dict(common, timings=timings, num_processes=num_processes),
                  write_csv=write_csv, verbose=verbose)
