"""Bounded memory: the peak RSS of a 1e5-scenario sweep is within 1.5x of a 1e4 one
(results stream to disk chunk by chunk; `summary.json` comes from streaming aggregates).

Slow (two subprocess sweeps of 40-sample scenarios, a minute or more). Run it with
`python -m pytest -m slow -s tests/test_sweep_memory.py` to see the figures.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
FAULTS = ("speed_sensor", "pressure_sensor", "temperature_sensor", "afr_sensor", "injector")
CONFIG = """
samples = 40
dt = 0.1
seeds = {seeds}
chunk = 1024
warmup_samples = 10
grace_samples = 5

[detector]
model = "{det}"

[schedule]
kind = "ras"
""" + "".join(f"""
[[fault]]
name = "{name}"
magnitudes = [-0.2, -0.1, -0.05, -0.02, -0.01, 0.01, 0.02, 0.05, 0.1, 0.2]
onsets_s = [2.0]
duration_s = 1.0
""" for name in FAULTS)  # 5 faults x 10 magnitudes x seeds

RUN = """
import json, resource, sys
from fdi.commands import cli
rc = cli.main(sys.argv[1:])
print(json.dumps({"rc": rc, "max_rss_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}))
"""


def _peak_rss(config: Path, out: Path) -> dict:
    env = dict(os.environ, MVEM_FDI_CACHE="off", JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)
    p = subprocess.run([sys.executable, "-c", RUN, "sweep", "--config", str(config), "--out",
                        str(out)], cwd=ROOT, env=env, capture_output=True, text=True,
                       timeout=1800)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_peak_rss_does_not_grow_with_scenarios(tiny, tmp_path):
    det = tiny["det_dir"]
    rss, run_s = {}, {}
    for n in (10_000, 100_000):
        cfg = tmp_path / f"s{n}.toml"
        cfg.write_text(CONFIG.format(seeds=n // (len(FAULTS) * 10), det=det))
        rss[n] = _peak_rss(cfg, tmp_path / f"out{n}")["max_rss_kib"] / 1024
        summary = json.loads((tmp_path / f"out{n}" / "summary.json").read_text())
        assert summary["n_scenarios"] == n
        run_s[n] = summary["timings"]["run_s"]
        rows = (tmp_path / f"out{n}" / "scenarios.csv").read_text().count("\n")
        assert rows == n + 1
    print(f"\npeak RSS: 1e4 scenarios {rss[10_000]:.0f} MiB, 1e5 scenarios "
          f"{rss[100_000]:.0f} MiB (ratio {rss[100_000] / rss[10_000]:.2f}; 40 samples "
          f"each; chunk loops {run_s[10_000]:.1f} s and {run_s[100_000]:.1f} s)")
    assert rss[100_000] <= 1.5 * rss[10_000]
