"""Host-side helpers of the sweeps (no kernel): how chunks are cut and shared between
processes, the memory estimate of a chunk, the dtype cast of a float64-calibrated pytree,
and the scenario mesh (`local_mesh`, `per_device`)."""

from __future__ import annotations

import math
import os

import jax
import jax.numpy as jnp
import numpy as np

from ._grid import ROC_SCALES


def padded_chunk_size(chunk: int, n_devices: int, multiple: int = 1) -> int:
    """`chunk` rounded up to a multiple of the device count (and of `multiple`: in a
    multi-process run, of every process's device count, so that all processes cut the
    grid into the same chunks)."""
    m = math.lcm(int(n_devices), int(multiple))
    return -(-int(chunk) // m) * m


def my_chunks(n_chunks: int, process_id: int = 0, num_processes: int = 1) -> list[int]:
    """The chunks of one process: chunk i goes to process i % num_processes."""
    return [i for i in range(n_chunks) if i % num_processes == process_id]


def cast_floats(tree, dtype):
    """`tree` with every floating-point JAX array cast to `dtype` (integers, booleans,
    NumPy arrays and non-array leaves unchanged): a detector, engine parameters or a
    controller calibrated in float64, run in float32."""
    return jax.tree.map(lambda a: a.astype(dtype) if isinstance(a, jax.Array) and
                        jnp.issubdtype(a.dtype, jnp.floating) else a, tree)


def bytes_per_scenario(n_samples: int, itemsize: int = 8, n_roc: int = len(ROC_SCALES)) -> int:
    """A conservative estimate of the device memory one scenario of a chunk needs: the
    rollout (state, inputs, outputs, faults, controller terms: ~32 values per sample), the
    diagnosis (~36), the metrics' one-hot and window masks (~16), all at `itemsize`, plus
    the ROC's (thresholds × samples) booleans; times 2 for temporaries."""
    per_sample = (32 + 36 + 16) * itemsize + 2 * n_roc
    return 2 * int(n_samples) * per_sample


def available_memory_bytes() -> int | None:
    """MemAvailable from /proc/meminfo (None where unknown)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def local_mesh(devices=None) -> jax.sharding.Mesh:
    """A 1-D mesh named `"scenario"` over `devices` (default: this process's devices)."""
    devices = list(jax.local_devices() if devices is None else devices)
    return jax.sharding.Mesh(np.array(devices), ("scenario",),
                             axis_types=(jax.sharding.AxisType.Auto,))


def per_device(fn, mesh, in_specs):
    """`fn` on each device's slice of the scenario axis (`shard_map`), or `fn` itself
    without a mesh."""
    if mesh is None:
        return fn
    P = jax.sharding.PartitionSpec
    return jax.shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=P("scenario"),
                         check_vma=False)
