"""Resuming a sweep: the chunk store commits, resumes and refuses another sweep's chunks;
a resume refuses a changed config or detector; a run SIGKILLed after its first chunk,
resumed, equals an uninterrupted run.

The killed run starts as a subprocess when this module starts and runs while the other
tests here do; `test_resume_after_kill` (the last) resumes it.
"""

import signal
from pathlib import Path

import equinox as eqx
import numpy as np
import pytest
from _harness import (
    DT,
    SUBPROCESS_TIMEOUT_S,
    chunk_killer,
    comparable,
    config_text,
    spawn,
    stop,
    write,
)

import fdi
from fdi.commands import sweep
from fdi.sweep import ChunkStore, ResumeMismatchError
from fdi.sweep._store import chunk_path


@pytest.fixture(scope="module", autouse=True)
def killed(tiny):
    """One process SIGKILLed as soon as its first chunk is on disk, on a 40-scenario
    (ten-chunk) sweep."""
    long = tiny["base"] / "long.toml"
    long.write_text(config_text(tiny["det_dir"]).replace("seeds = 2", "seeds = 8"))
    out = tiny["base"] / "killed"
    group = [spawn(["--config", str(long), "--out", str(out)], tiny["base"] / "killed.log")]
    watcher = chunk_killer(group[0][0], out / "chunks" / "chunk-000000.npz")
    yield dict(group=group, watcher=watcher, config=long, out=out)
    stop(group)


def test_chunk_store_commits_resumes_and_refuses(tmp_path):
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
    with pytest.raises(ResumeMismatchError, match="chunks of 4 scenarios"):
        ChunkStore(tmp_path, resume=True, **dict(kw, chunk=8, n_chunks=2, fingerprint="f" * 64))
    with pytest.raises(ResumeMismatchError, match="changed: detector.model"):
        ChunkStore(tmp_path, resume=True, **dict(kw, config={"samples": 300,
                                                             "detector": {"model": "e"}}))
    fresh = ChunkStore(tmp_path, resume=False, **kw)  # without --resume: start afresh
    assert fresh.missing() == [0, 1, 2] and not chunk_path(fresh.dir, 2).exists()


@pytest.mark.slow  # two more runs of the tiny sweep (~25 s)
def test_resume_refuses_changed_config_or_detector(tiny, tmp_path):
    out = tmp_path / "out"
    sweep.main(tiny["config"], out, verbose=False)
    noisy = write(tmp_path, tiny["config"].read_text().replace('noise = "default"',
                                                                 "noise = 0.003"))
    with pytest.raises(sweep.ResumeMismatchError, match="config changed.*noise"):
        sweep.main(noisy, out, resume=True, verbose=False)
    # the same config, another detector in the same folder
    det_dir = fdi.save_detector(tmp_path / "det", tiny["det"], {"dt": DT})
    cfg = write(tmp_path, config_text(det_dir), "own.toml")
    sweep.main(cfg, tmp_path / "own", verbose=False)
    other = eqx.tree_at(lambda d: d.thresholds.upper, tiny["det"],
                        tiny["det"].thresholds.upper * 1.5)
    fdi.save_detector(det_dir, other, {"dt": DT})
    with pytest.raises(sweep.ResumeMismatchError, match="detector changed"):
        sweep.main(cfg, tmp_path / "own", resume=True, verbose=False)
    # without --resume the old chunks are dropped and the sweep runs afresh
    fresh = sweep.main(cfg, tmp_path / "own", verbose=False)
    assert fresh["timings"]["chunks_reused"] == 0


@pytest.mark.slow  # a command-line run killed after its first chunk
def test_resume_after_kill(killed, tmp_path):
    """A sweep SIGKILLed after its first chunk, resumed: the finished chunks are not run
    again, and scenarios.csv and summary.json equal an uninterrupted run's (but for the
    timings)."""
    killed["watcher"].join(SUBPROCESS_TIMEOUT_S)
    p, log = killed["group"][0]
    p.wait(timeout=SUBPROCESS_TIMEOUT_S)
    log.flush()
    assert p.returncode == -signal.SIGKILL, Path(log.name).read_text()[-3000:]
    out = killed["out"]
    assert not (out / "summary.json").exists()
    done = sorted((out / "chunks").glob("chunk-*.npz"))
    assert 1 <= len(done) < 10
    stamps = {f.name: f.stat().st_mtime_ns for f in done}
    resumed = sweep.main(killed["config"], out, resume=True, verbose=False)
    assert resumed["timings"]["chunks_reused"] == len(done)
    assert {f.name: f.stat().st_mtime_ns for f in done} == stamps  # not recomputed
    ref = sweep.main(killed["config"], tmp_path / "ref", verbose=False)
    assert ref["timings"]["chunks_reused"] == 0
    assert (out / "scenarios.csv").read_bytes() == (tmp_path / "ref" /
                                                     "scenarios.csv").read_bytes()
    assert comparable(resumed) == comparable(ref)
    assert resumed["n_scenarios"] == 40
    # a finished sweep resumed again runs nothing and writes the same
    again = sweep.main(killed["config"], out, resume=True, verbose=False)
    assert again["timings"]["chunks_reused"] == 10 and comparable(again) == comparable(ref)
