"""The chunk store: a sweep's finished chunks committed to disk as they complete.

`DIR/chunks/manifest.json` names the sweep (a fingerprint of what it runs, the padded
chunk size, the number of chunks); each finished chunk is one `DIR/chunks/chunk-<i>.npz`
(columnar: the scenario `index` and one array per `ScenarioResult` field, rows in scenario
order), written to a temporary file and renamed (`mvem_jax.atomic_write`), so a chunk file
exists exactly when its chunk is complete, whenever the run is killed (SIGKILL included).
A store opened with `resume=True` keeps the chunks of the same sweep, so a run can go on
with the chunks still `missing`; another sweep's chunks are refused
(`ResumeMismatchError`). A `ChunkStore` is a sink of `run_sweep` (its `write`), and
`iter_results` reads a finished sweep back chunk by chunk.

NPZ rather than Parquet: the results hold fixed-shape 2-D fields (the ROC counts per band
scale, the 7 x 7 confusion counts) that NPZ keeps as plain arrays bit for bit, with NumPy
alone.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

import mvem_jax as mj

STORE_DIR = "chunks"
STORE_VERSION = 1
_CHUNK_RE = re.compile(r"^chunk-(\d+)\.npz$")


class ResumeMismatchError(ValueError):
    """A resumed store whose finished chunks belong to another sweep."""


def chunk_path(store: Path, i: int) -> Path:
    """The file of chunk `i` in the store folder `store`."""
    return store / f"chunk-{i:06d}.npz"


def _diff_keys(a: dict, b: dict, prefix: str = "") -> list[str]:
    keys = []
    for k in sorted(set(a) | set(b)):
        if a.get(k) != b.get(k):
            if isinstance(a.get(k), dict) and isinstance(b.get(k), dict):
                keys += _diff_keys(a[k], b[k], f"{prefix}{k}.")
            else:
                keys.append(prefix + k)
    return keys


class ChunkStore:
    """The chunk store of one sweep in `out/chunks/` (module docstring).

    **Arguments:**

    - `out`: the sweep's output folder.
    - `fingerprint`: a digest of everything that fixes the results (e.g. the SHA-256 of
      the sweep's settings and of the detector's leaves).
    - `config`: the sweep's settings as JSON data, to name what changed.
    - `detector_sha256`: the SHA-256 of the detector's leaves.
    - `chunk`: the padded chunk size; `n_chunks`, `n_scenarios`: of the whole grid.
    - `resume`: keep the finished chunks of the same sweep (else they are removed).
    """

    def __init__(self, out: Path, *, fingerprint: str, config: dict, detector_sha256: str,
                 chunk: int, n_chunks: int, n_scenarios: int, resume: bool):
        self.dir = Path(out) / STORE_DIR
        self.chunk, self.n_chunks, self.n_scenarios = chunk, n_chunks, n_scenarios
        self.manifest = {"store_version": STORE_VERSION, "fingerprint": fingerprint,
                         "chunk": chunk, "n_chunks": n_chunks, "n_scenarios": n_scenarios,
                         "detector_sha256": detector_sha256, "config": config,
                         "format": "npz"}
        man_path = self.dir / "manifest.json"
        old = None
        if man_path.is_file():
            try:
                old = json.loads(man_path.read_text())
            except (OSError, ValueError):
                old = None
        self.reused: set[int] = set()
        if resume and old is not None:
            self._check_same(old)
            self.reused = set(self._finished())
        else:
            self._clear()
        self.dir.mkdir(parents=True, exist_ok=True)
        for tmp in self.dir.glob(".*.tmp"):  # a write cut short by a kill
            tmp.unlink(missing_ok=True)
        mj.write_json(man_path, self.manifest)

    def _check_same(self, old: dict) -> None:
        where = self.dir / "manifest.json"
        if old.get("store_version") != STORE_VERSION:
            raise ResumeMismatchError(f"cannot resume: {where} has store version "
                                      f"{old.get('store_version')}, not {STORE_VERSION}")
        if old.get("detector_sha256") != self.manifest["detector_sha256"]:
            raise ResumeMismatchError(
                f"cannot resume: the detector changed since the interrupted run ({where}: "
                f"leaves SHA-256 {str(old.get('detector_sha256'))[:12]}..., now "
                f"{self.manifest['detector_sha256'][:12]}...); run afresh instead of "
                "resuming")
        changed = _diff_keys(old.get("config", {}), self.manifest["config"])
        if changed or old.get("fingerprint") != self.manifest["fingerprint"]:
            raise ResumeMismatchError(
                f"cannot resume: the config changed since the interrupted run ({where}); "
                f"changed: {', '.join(changed) or 'fingerprint'}; run afresh instead of "
                "resuming")
        for k in ("chunk", "n_chunks", "n_scenarios"):
            if old.get(k) != self.manifest[k]:
                raise ResumeMismatchError(
                    f"cannot resume: the interrupted run cut the grid into chunks of "
                    f"{old.get('chunk')} scenarios, this one into {self.manifest['chunk']} "
                    f"(another device count?); resume with the same devices, or run afresh")

    def _finished(self) -> list[int]:
        done = []
        for p in self.dir.glob("chunk-*.npz"):
            m = _CHUNK_RE.match(p.name)
            if m and int(m.group(1)) < self.n_chunks:
                done.append(int(m.group(1)))
        return sorted(done)

    def _clear(self) -> None:
        if not self.dir.is_dir():
            return
        for p in self.dir.iterdir():
            if _CHUNK_RE.match(p.name) or p.name == "manifest.json" or p.name.endswith(".tmp"):
                p.unlink(missing_ok=True)

    def done(self) -> list[int]:
        """The chunks whose files exist (sorted)."""
        return self._finished()

    def bounds(self, i: int) -> tuple[int, int]:
        """The scenarios [start, stop) of chunk `i`."""
        return i * self.chunk, min((i + 1) * self.chunk, self.n_scenarios)

    def write(self, i: int, results: dict[str, np.ndarray]) -> None:
        """Commit chunk `i` (its real rows only), atomically."""
        start, stop = self.bounds(i)
        n = stop - start
        arrays = {k: np.asarray(v)[:n] for k, v in results.items()}
        for k, v in arrays.items():
            if v.shape[:1] != (n,):
                raise ValueError(f"chunk {i}: field {k!r} has {v.shape[:1]} rows, not {n}")

        def write(tmp):
            with open(tmp, "wb") as f:
                np.savez(f, index=np.arange(start, stop, dtype=np.int64), **arrays)

        mj.atomic_write(chunk_path(self.dir, i), write)

    def read(self, i: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Chunk `i`'s `(index, {field: array})`, checked to hold its own scenarios."""
        start, stop = self.bounds(i)
        with np.load(chunk_path(self.dir, i)) as z:
            index = z["index"]
            res = {k: z[k] for k in z.files if k != "index"}
        if not np.array_equal(index, np.arange(start, stop)):
            raise ValueError(f"{chunk_path(self.dir, i)} holds scenarios other than "
                             f"{start}..{stop - 1}")
        return index, res

    def missing(self) -> list[int]:
        """The chunks still to run (sorted)."""
        have = set(self._finished())
        return [i for i in range(self.n_chunks) if i not in have]


def iter_results(out) -> Iterator[tuple[np.ndarray, dict[str, np.ndarray]]]:
    """The per-scenario results of a finished sweep in `out`, chunk by chunk in scenario
    order: `(index, {field: array})`, the fields of `ScenarioResult`."""
    store = Path(out) / STORE_DIR
    man = json.loads((store / "manifest.json").read_text())
    for i in range(man["n_chunks"]):
        with np.load(chunk_path(store, i)) as z:
            yield z["index"], {k: z[k] for k in z.files if k != "index"}
