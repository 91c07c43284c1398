"""Every script in examples/ runs at small size (MVEM_FDI_EXAMPLE_SIZE=small); each
checks its own result (against a finite difference, a single run, or the healthy loop)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted((ROOT / "examples").glob("*.py"))


def test_there_are_examples():
    assert len(SCRIPTS) >= 3


# every example runs in the slow set: the two that train a model take about a minute each
# on 2 busy cores, the others 10-20 s of compiles each (their APIs are tested by
# test_engine and test_closed_loop in the default run)
_SLOW = {"train_rbf.py", "small_sweep.py", "grad_parameter.py", "vmap_schedules.py",
         "closed_loop_fault.py"}


@pytest.mark.parametrize("script", [pytest.param(s, marks=pytest.mark.slow) if s.name in _SLOW
                                    else s for s in SCRIPTS], ids=[s.name for s in SCRIPTS])
def test_example_runs(script):
    env = dict(os.environ, MVEM_FDI_EXAMPLE_SIZE="small", PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, str(script)], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.strip()
