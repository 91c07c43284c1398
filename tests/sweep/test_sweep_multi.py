"""Two processes on localhost equal one: process 0's folder holds the result (its two
host devices shard its chunks, process 1 has one), and a sweep of fewer chunks than
processes finishes cleanly. Slow: both multi-process runs start together when the first
test here runs."""

import json
from pathlib import Path

import numpy as np
import pytest
from _harness import comparable, config_text, num, rows, spawn_processes, stop, wait

from fdi.commands import sweep


@pytest.fixture(scope="module")
def multi(tiny):
    """- "two": two processes with separate --out folders; process 0 has two host devices
      (XLA_FLAGS set before jax is imported, so its chunks are sharded), process 1 one;
    - "few": two processes and a one-chunk sweep (fewer chunks than processes)."""
    base = tiny["base"]
    few = base / "few.toml"
    few.write_text(config_text(tiny["det_dir"]).split("[[fault]]\nname = \"injector\"")[0])
    procs = {}
    for name, cfg, devices in (("two", tiny["config"], (2, 1)), ("few", few, (1, 1))):
        procs[name] = spawn_processes(
            cfg, [base / f"{name}-{i}" for i in (0, 1)],
            [base / f"{name}-{i}.log" for i in (0, 1)], devices=devices,
            extra=("--wait-timeout", "300"))
    yield procs
    for group in procs.values():
        stop(group)


def _same_rows(got, ref, exact_peak):
    """Rows equal: every discrete field identical; `peak_score` exactly or to rounding
    (two devices vectorise the rollout blocks and the scoring differently, so its last
    bits may differ); the rates, ratios of counts, exactly."""
    assert len(got) == len(ref)
    for r, q in zip(got, ref):
        for k in sweep.CSV_COLUMNS:
            if k == "peak_score" and not exact_peak:
                np.testing.assert_allclose(num(r[k]), num(q[k]), rtol=1e-12)
            else:
                assert r[k] == q[k], (k, r["scenario"])


@pytest.mark.slow
def test_two_processes_equal_one(tiny, multi, single_run):
    """Two processes, separate --out folders: process 0's folder holds the result (equal
    to the one-process run's), process 1's none; results travelled by collectives."""
    wait(multi["two"], "two")
    out0, out1 = tiny["base"] / "two-0", tiny["base"] / "two-1"
    assert not (out1 / "scenarios.csv").exists() and not (out1 / "summary.json").exists()
    assert not (out1 / "chunks").exists() and not list(out0.glob("part-*"))
    ref = rows(single_run[0] / "scenarios.csv")
    got = rows(out0 / "scenarios.csv")
    # chunk i -> process i % 2: chunks 0 and 2 (scenarios 0-3, 8-9) ran on process 0's two
    # devices, chunk 1 (4-7) on process 1's one device, like the one-process run
    _same_rows(got, ref, exact_peak=False)
    ref_text = (single_run[0] / "scenarios.csv").read_text().splitlines()
    got_text = (out0 / "scenarios.csv").read_text().splitlines()
    assert got_text[0] == ref_text[0] and got_text[5:9] == ref_text[5:9]
    s1 = json.loads((out0 / "summary.json").read_text())
    s0 = json.loads((single_run[0] / "summary.json").read_text())
    assert comparable(s1) == comparable(s0)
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
    wait(multi["few"], "few")
    got = (tiny["base"] / "few-0" / "scenarios.csv").read_text().splitlines()
    ref = (single_run[0] / "scenarios.csv").read_text().splitlines()
    assert len(got) == 5 and got == ref[:5]
    s = json.loads((tiny["base"] / "few-0" / "summary.json").read_text())
    assert s["n_scenarios"] == 4 and s["timings"]["n_chunks"] == 1
    assert not (tiny["base"] / "few-1" / "summary.json").exists()
