"""A sweep over several processes: JAX's multi-host collectives, no shared folder.

Every process runs the same sequence of collectives, so none waits for a message that
never comes. They are all-gathers compiled by JAX (`allgather`: a jitted identity from a
sharded to a replicated array on a mesh of one device per process, which XLA lowers to a
cross-process all-gather, over Gloo on CPUs); `multihost_utils.process_allgather` would do,
but it assumes every process has as many devices as the others.

1. `check_same`: the processes' configs agree (the SHA-256 of the normalised config).
2. `share_detector`: process 0 loads or trains the detector; its two files
   (`fdi.save_detector`'s format) go to every process by `broadcast_one_to_all`, and each
   loads them from a temporary folder (the leaves' SHA-256 is checked). One training, not
   P: training is the slow part of a small sweep, and a bit-identical copy needs no
   argument about determinism across hosts.
3. `broadcast_todo`: process 0's chunk store says which chunks are still to run.
4. Rounds (`gather_round`): in round r, process p runs the chunk todo[r·P + p] (or
   nothing, when the chunks run out: fewer chunks than processes is fine), and the results
   of the round reach every process by `process_allgather` (fixed shapes: one padded chunk
   per process); process 0 commits them to its store and advances the global progress bar.

A process that dies ends the others' collectives with an error (a closed connection: within
seconds) or, when they are computing, through the distributed service's heartbeat
(`--heartbeat-timeout`, default 60 s); either way they stop with an error, not after an
hour. Process 0's finished chunks stay in its store: `--resume` continues.
"""

from __future__ import annotations

import hashlib
import json
import tempfile
from pathlib import Path

import numpy as np

DETECTOR_FILES = ("detector.json", "detector.eqx")  # fdi._detection._detector_io's two files


class ProcessLostError(RuntimeError):
    """A collective failed: another process of the sweep died or cannot be reached."""


_LOST = ("gloo", "connection", "unavailable", "deadline", "peer", "heartbeat", "barrier",
         "socket", "task")


def _collective(fn, what: str):
    import jax

    try:
        return fn()
    except (ValueError, RuntimeError) as e:
        text = str(e)
        if not (isinstance(e, jax.errors.JaxRuntimeError) or
                any(w in text.lower() for w in _LOST)):
            raise
        raise ProcessLostError(
            f"process {jax.process_index()}: {what} failed, another process of the sweep "
            f"has most likely died or cannot be reached ({text.splitlines()[0][:300]}); "
            "finished chunks are kept in process 0's DIR/chunks/: rerun every process with "
            "--resume") from e


def _process_mesh():
    """A 1-D mesh with one device per process (its first), in process order: the
    collectives below move host data, so every process counts once whatever its device
    count (`process_allgather` assumes equal counts)."""
    import jax

    first: dict = {}
    for d in sorted(jax.devices(), key=lambda d: d.id):
        first.setdefault(d.process_index, d)
    return jax.sharding.Mesh(np.array([first[p] for p in sorted(first)]), ("p",))


def allgather(tree):
    """Every process's `tree` (NumPy arrays of one shape per leaf on every process), on
    every process, stacked on a new leading process axis."""
    import jax

    mesh = _process_mesh()
    P = jax.sharding.PartitionSpec
    me = next(d for d in mesh.devices.flat if d.process_index == jax.process_index())
    n = mesh.devices.size

    def put(x):
        x = np.asarray(x)[None]
        return jax.make_array_from_single_device_arrays(
            (n, *x.shape[1:]), jax.sharding.NamedSharding(mesh, P("p")),
            [jax.device_put(x, me)])

    rep = jax.sharding.NamedSharding(mesh, P())
    out = jax.jit(lambda t: t, out_shardings=rep)(jax.tree.map(put, tree))
    return jax.tree.map(lambda a: np.asarray(a.addressable_data(0)), out)


def _broadcast(x):
    """Process 0's `x` on every process (an all-gather, then process 0's row)."""
    import jax

    return jax.tree.map(lambda a: a[0], allgather(x))


def initialize(coordinator: str, num_processes: int, process_id: int, *,
               init_timeout_s: float, heartbeat_timeout_s: float) -> None:
    """`jax.distributed.initialize` (before anything else touches JAX; the coordinator
    binds exactly the given address, not every interface)."""
    import jax

    jax.distributed.initialize(
        coordinator, num_processes, process_id, coordinator_bind_address=coordinator,
        initialization_timeout=int(max(30, init_timeout_s)),
        heartbeat_timeout_seconds=int(max(5, heartbeat_timeout_s)),
        shutdown_timeout_seconds=int(max(60, heartbeat_timeout_s * 2)))


def check_same(text: str, what: str) -> None:
    """Raise on every process unless all hold the same `text` (compared by SHA-256)."""
    mine = np.frombuffer(hashlib.sha256(text.encode()).digest(), np.uint8)
    every = np.asarray(_collective(lambda: allgather(mine), f"comparing {what}"))
    differ = [p for p in range(every.shape[0]) if not np.array_equal(every[p], every[0])]
    if differ:
        from ._sweep_config import SweepConfigError

        raise SweepConfigError(f"process(es) {differ} have another {what} than process 0: "
                               "give every process the same --config")


def broadcast_bytes(data: bytes | None, what: str) -> bytes:
    """Process 0's `data` on every process (others pass None)."""
    n = np.asarray([0 if data is None else len(data)], np.int64)
    n = int(np.asarray(_collective(lambda: _broadcast(n), f"sending {what}"))[0])
    buf = np.zeros(max(n, 1), np.uint8)
    if data is not None:
        buf[:n] = np.frombuffer(data, np.uint8)
    got = np.asarray(_collective(lambda: _broadcast(buf), f"sending {what}"))
    return got[:n].tobytes()


def share_detector(det, info: dict | None, process_id: int):
    """Process 0's detector on every process: `(detector, info)` (module docstring)."""
    from fdi._detection._detector_io import load_detector, read_detector_meta

    payload = None
    if process_id == 0:
        folder = Path(info["path"])
        files = [(folder / name).read_bytes() for name in DETECTOR_FILES]
        head = json.dumps({"sizes": [len(b) for b in files], "info": {
            k: v for k, v in info.items() if k != "meta"}}).encode()
        payload = len(head).to_bytes(8, "little") + head + b"".join(files)
    data = broadcast_bytes(payload, "the detector")
    if process_id == 0:
        return det, info
    n_head = int.from_bytes(data[:8], "little")
    head = json.loads(data[8:8 + n_head])
    pos = 8 + n_head
    with tempfile.TemporaryDirectory(prefix="mvem-fdi-detector-") as tmp:
        for name, size in zip(DETECTOR_FILES, head["sizes"]):
            (Path(tmp) / name).write_bytes(data[pos:pos + size])
            pos += size
        det, meta = load_detector(tmp)  # checks the leaves' SHA-256
        sha = read_detector_meta(tmp)["leaves_sha256"]
    if sha != head["info"]["sha256"]:
        raise ProcessLostError("the detector sent by process 0 arrived damaged")
    return det, dict(head["info"], meta=meta, path=f"(process 0) {head['info']['path']}")


def broadcast_todo(todo: list[int] | None, n_chunks: int) -> list[int]:
    """Process 0's list of chunks still to run, on every process."""
    mask = np.zeros(n_chunks, np.uint8)
    if todo is not None:
        mask[list(todo)] = 1
    got = np.asarray(_collective(lambda: _broadcast(mask), "sending the chunk list"))
    return np.flatnonzero(got).tolist()


def gather_round(chunk_id: int, results: dict | None, spec, size: int) -> list[tuple]:
    """Every process's `(chunk_id, results)` of this round, on every process, in process
    order; a process without a chunk passes `chunk_id = -1` (and is left out)."""
    from fdi._sweep import empty_results

    tree = empty_results(spec, size)
    n = 0
    if results is not None:
        n = len(results["ok"])
        for k, v in results.items():
            tree[k][:n] = v
    send = {k: (v.astype(np.uint8) if v.dtype == np.bool_ else v) for k, v in tree.items()}
    send["_meta"] = np.asarray([chunk_id, n], np.int64)
    got = _collective(lambda: allgather(send), "gathering results")
    out = []
    for p in range(np.asarray(got["_meta"]).shape[0]):
        cid, n = (int(x) for x in np.asarray(got["_meta"][p]))
        if cid < 0:
            continue
        out.append((cid, {k: np.asarray(got[k][p][:n]).astype(tree[k].dtype)
                          for k in tree}))
    return out


def barrier(name: str) -> None:
    """Wait until every process gets here."""
    tag = np.frombuffer(hashlib.sha256(name.encode()).digest()[:8], np.uint8)
    _collective(lambda: allgather(tag), f"the barrier {name!r}")
