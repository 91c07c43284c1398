"""The sweep driver: `sweep_kernel` compiled once per chunk shape (`SweepKernel`), run chunk
by chunk over a grid (`iter_chunks`), and `run_sweep`, which hands each finished chunk to
a sink.

Chunks are padded to a fixed size (a multiple of the local device count), so one compiled
executable serves every chunk; they bound memory too. The scenario axis of a chunk is
placed over the local devices with a `NamedSharding` on a 1-D mesh (`local_mesh`); on a
CPU, `XLA_FLAGS=--xla_force_host_platform_device_count=2` (set before importing jax) makes
two host devices. Results leave the device as NumPy arrays of fixed dtypes
(`result_schema`, `to_host`), so a sink can commit each chunk to disk and keep none in
memory (`ChunkStore`). Several processes each run their share of the chunks on their own
local devices: the chunks to run, `chunks`, are dealt out as `chunks[process_id::P]`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable, Sequence

import jax
import numpy as np
from tqdm.auto import tqdm

from .._detection._detector import Detector
from .._diagnosis._adapt import Adaptation
from ._grid import ScenarioGrid, SweepSpec, pad_chunk
from ._host import local_mesh, padded_chunk_size
from ._kernel import ScenarioResult, sweep_kernel, to_host

_COMPILED: dict = {}  # (spec, devices, chunk, constants' and chunk's shapes) -> executable


class SweepKernel:
    """`sweep_kernel` for one chunk size on one mesh, with its constants (the detector,
    the adaptation, the engine and its ECU) placed on the devices; compiled once per chunk
    shape and kept per process (a second sweep of the same shapes does not compile
    again).

    **Arguments:** `det`, `params`, `controller`; `spec`; `chunk` (scenarios per call,
    rounded up to a multiple of the devices and of `multiple`); `devices` (default: the
    local devices); `adapt` (an `fdi.Adaptation`, or None: the fixed detector).
    """

    def __init__(self, det: Detector, params, controller, spec: SweepSpec, chunk: int,
                 devices=None, multiple: int = 1, adapt: Adaptation | None = None):
        self.mesh = local_mesh(devices)
        self.n_devices = self.mesh.devices.size
        self.chunk = padded_chunk_size(chunk, self.n_devices, multiple)
        P = jax.sharding.PartitionSpec
        self.sharded = jax.sharding.NamedSharding(self.mesh, P("scenario"))
        rep = jax.sharding.NamedSharding(self.mesh, P())
        self.consts = jax.device_put((det, adapt, params, controller), rep)
        self.spec = spec
        fn = functools.partial(sweep_kernel, spec=spec,
                               mesh=self.mesh if self.n_devices > 1 else None)
        self._fn = jax.jit(fn, in_shardings=(rep, rep, rep, rep, self.sharded),
                           out_shardings=self.sharded)
        leaves, treedef = jax.tree_util.tree_flatten(self.consts)
        self._key = (spec, tuple(self.mesh.devices.flat), self.chunk, treedef,
                     tuple((x.shape, str(x.dtype)) for x in leaves))
        self._compiled, self._compiled_key = None, None
        self.compile_s, self.cached = math.nan, False  # set by `compile`

    def put(self, chunk: ScenarioGrid) -> ScenarioGrid:
        return jax.device_put(chunk, self.sharded)

    def compile(self, example: ScenarioGrid):
        """The executable for chunks shaped like `example` (its fields, and the plants'
        dispersed fields when it carries them), compiled once per process."""
        leaves, treedef = jax.tree_util.tree_flatten(example)
        key = (*self._key, treedef, tuple((np.shape(x), str(np.asarray(x).dtype))
                                          for x in leaves))
        if key != self._compiled_key:
            hit = _COMPILED.get(key)
            self.cached = hit is not None
            if hit is None:
                t = time.perf_counter()
                hit = self._fn.lower(*self.consts, self.put(example)).compile()
                self.compile_s = time.perf_counter() - t
                _COMPILED[key] = hit
            else:
                self.compile_s = 0.0
            self._compiled, self._compiled_key = hit, key
        return self._compiled

    def __call__(self, chunk: ScenarioGrid) -> ScenarioResult:
        return self.compile(chunk)(*self.consts, self.put(chunk))


def iter_chunks(kern: SweepKernel, grid: ScenarioGrid, chunks: Sequence[int],
                ahead: bool = True):
    """Run the chunks `chunks` of `grid` (chunk i = scenarios [i·C, (i+1)·C)) and yield
    `(i, results)` as each finishes, `results` a `to_host` dict of its real rows. With
    `ahead`, chunk i+1 is dispatched before chunk i's results are fetched (the device is
    never idle between chunks)."""
    size, spec = kern.chunk, kern.spec
    pending = None
    for i in chunks:
        c, n_real = pad_chunk(grid, i * size, size)
        res = kern(c)
        if not ahead:
            yield i, to_host(res, spec, n_real)
            continue
        if pending is not None:
            yield pending[0], to_host(pending[2], spec, pending[1])
        pending = (i, n_real, res)
    if pending is not None:
        yield pending[0], to_host(pending[2], spec, pending[1])


@dataclasses.dataclass
class SweepRun:
    """What `run_sweep` returns.

    **Fields:** `index` (R,) and `results` ({`ScenarioResult` field: (R, ...)}): the
    scenarios this process ran, ascending, when no sink took them (else empty);
    `chunk` (padded size), `n_chunks` (of the whole grid), `chunks` (this process's),
    `n_devices`, `compile_s` [s] (0 when the executable was already compiled or this
    process ran nothing), `run_s` [s] (wall time of the chunk loop, after the compile),
    `n_run` (scenarios run here).
    """

    index: np.ndarray
    results: dict[str, np.ndarray]
    chunk: int
    n_chunks: int
    chunks: list[int]
    n_devices: int
    compile_s: float
    run_s: float
    n_run: int = 0

    @property
    def scenarios_per_s(self) -> float:
        return self.n_run / self.run_s if self.run_s > 0 else math.nan


def run_sweep(det: Detector, params, controller, grid: ScenarioGrid, spec: SweepSpec, *,
              adapt: Adaptation | None = None, chunk: int = 1024, devices=None,
              chunks: Sequence[int] | None = None, process_id: int = 0,
              num_processes: int = 1, chunk_multiple: int = 1,
              kernel: SweepKernel | None = None,
              sink: Callable[[int, dict], int | None] | None = None, ahead: bool = True,
              progress: bool = True, before_run: Callable[[], None] | None = None
              ) -> SweepRun:
    """Run this process's share of `grid` chunk by chunk.

    **Arguments:**

    - `det`, `params`, `controller`: the detector, the engine and its ECU.
    - `grid`: a NumPy `ScenarioGrid` (`make_grid`); `spec`: its `SweepSpec`.
    - `adapt`: an `fdi.Adaptation` (the detector adapts online on each plant), or None.
    - `chunk`: scenarios per compiled call (rounded up to a multiple of the devices and of
      `chunk_multiple`: with several processes, of every process's device count).
    - `devices`: the devices to shard over (default: all local devices).
    - `chunks`: the chunk indices still to run (default: all); with `num_processes` > 1
      this process runs `chunks[process_id::num_processes]`.
    - `kernel`: a `SweepKernel` to reuse (else one is built).
    - `sink`: `sink(i, results)` takes chunk i's `to_host` results as it finishes (they
      are then not kept: `SweepRun.index` and `.results` stay empty); it may return the
      number of scenarios it committed (by default the chunk's), which the progress bar
      counts, e.g. a sink that gathers every process's chunk of a round.
    - `ahead`: dispatch chunk i+1 before fetching chunk i (`iter_chunks`); off for a sink
      that runs collectives between chunks.
    - `progress`: a tqdm bar on process 0 over the whole grid (the chunks not in `chunks`
      count as done), with the rate and an ETA.
    - `before_run`: called after the compile, before the clock starts (a barrier of a
      multi-process run), also by a process without a chunk.

    **Returns:** a `SweepRun`.
    """
    kern = kernel or SweepKernel(det, params, controller, spec, chunk, devices,
                                 chunk_multiple, adapt)
    size = kern.chunk
    n_chunks = -(-grid.size // size)
    todo = list(range(n_chunks) if chunks is None else chunks)
    mine = todo[process_id::num_processes]
    compile_s = 0.0
    if mine:  # compiled before the clock starts (a process without a chunk never compiles)
        kern.compile(pad_chunk(grid, mine[0] * size, size)[0])
        compile_s = kern.compile_s
    if before_run is not None:
        before_run()
    bar = None
    if progress and process_id == 0:
        n_todo = sum(min(size, grid.size - i * size) for i in todo)
        bar = tqdm(total=grid.size, initial=grid.size - n_todo, unit="scen", desc="sweep",
                   dynamic_ncols=True, smoothing=0.1)
    index, parts = [], []
    n_run = 0
    t0 = time.perf_counter()
    for i, res in iter_chunks(kern, grid, mine, ahead):
        n_real = len(res["ok"])
        n_run += n_real
        counted = n_real
        if sink is not None:
            got = sink(i, res)
            counted = n_real if got is None else got
        else:
            parts.append(res)
            index.append(np.arange(i * size, i * size + n_real))
        if bar is not None:
            bar.update(counted)
    run_s = time.perf_counter() - t0
    if bar is not None:
        bar.close()
    if parts:
        results = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        idx = np.concatenate(index)
    else:
        results, idx = {}, np.zeros(0, np.int64)
    return SweepRun(idx, results, size, n_chunks, mine, kern.n_devices, compile_s, run_s,
                    n_run)
