"""A multi-process sweep whose process 1 dies: process 0 stops with an error within a
bounded time (not after an hour), its finished chunks stay on disk, and a one-process
`--resume` finishes the sweep with the rows of an uninterrupted run.

Slow (two subprocesses compile the kernel, then the heartbeat timeout): run with
`python -m pytest -m slow tests/sweep/test_sweep_dist.py`.
"""

import json
import signal
import time

import pytest
from _harness import config_text, spawn_processes, stop

from fdi.commands import sweep

HEARTBEAT_S = 10


@pytest.mark.slow
def test_dead_process_stops_the_others_and_resume_finishes(tiny, tmp_path):
    cfg = tmp_path / "long.toml"  # 40 scenarios in ten chunks of 4
    cfg.write_text(config_text(tiny["det_dir"]).replace("seeds = 2", "seeds = 8"))
    procs = spawn_processes(cfg, [tmp_path / f"p{i}" for i in (0, 1)],
                            [tmp_path / f"p{i}.log" for i in (0, 1)],
                            extra=("--heartbeat-timeout", str(HEARTBEAT_S)))
    try:
        first = tmp_path / "p0" / "chunks" / "chunk-000000.npz"
        t0 = time.monotonic()
        while not first.is_file():
            assert time.monotonic() - t0 < 600 and procs[0][0].poll() is None
            time.sleep(0.02)
        procs[1][0].send_signal(signal.SIGKILL)
        t_kill = time.monotonic()
        rc = procs[0][0].wait(timeout=10 * HEARTBEAT_S)
        stopped_s = time.monotonic() - t_kill
    finally:
        stop(procs)
    log0 = (tmp_path / "p0.log").read_text()
    assert rc != 0 and stopped_s < 3 * HEARTBEAT_S, (rc, stopped_s, log0[-2000:])
    assert ("another process of the sweep has most likely died" in log0 or
            "another task died" in log0), log0[-2000:]
    assert not (tmp_path / "p0" / "summary.json").exists()
    done = len(list((tmp_path / "p0" / "chunks").glob("chunk-*.npz")))
    assert 1 <= done < 10
    resumed = sweep.main(cfg, tmp_path / "p0", resume=True, verbose=False)
    assert resumed["timings"]["chunks_reused"] == done
    ref = sweep.main(cfg, tmp_path / "ref", verbose=False)
    assert (tmp_path / "p0" / "scenarios.csv").read_bytes() == \
        (tmp_path / "ref" / "scenarios.csv").read_bytes()
    assert json.loads((tmp_path / "p0" / "summary.json").read_text())["per_fault"] == \
        ref["per_fault"]
    print(f"\nprocess 0 stopped {stopped_s:.1f} s after process 1 was killed (rc {rc})")
