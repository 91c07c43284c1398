"""Shared test set-up.

- float64 everywhere (the library itself never flips this);
- JAX's backend started here, with JAX's default of one CPU device (or what the user's
  `XLA_FLAGS` ask for), so that a test calling the command line in-process
  (`fdi.commands._runtime.configure`, which asks for one host device per core when the
  backend has not started) cannot change the device count of the tests after it: the
  sweep tests compare in-process runs with one-device subprocess runs byte for byte, and
  another device count vectorises the scoring differently (`peak_score`'s last bits);
- JAX's persistent compilation cache in a temporary folder that lives for this test run
  only, shared through `MVEM_FDI_CACHE` by the pytest-xdist workers (they inherit the
  variable from the controller) and by the command-line subprocesses the tests start.
  A program compiled by one test is then not compiled again by another, and a fresh run
  never reuses an earlier run's cache. Set `MVEM_FDI_CACHE` yourself to keep one (or
  to `off`).
- XLA's quick compile for the run (`MVEM_FDI_TEST_COMPILE=quick`, the default): LLVM at
  optimisation level 0, XLA's older loop emitters for fused CPU kernels, none of LLVM's
  expensive passes, added to `XLA_FLAGS` (where the user's own flags name none of them)
  and so inherited by the workers and the command-line subprocesses. Compiling is most of
  the default run's time, and these programs compile in half the time; they compute the
  same operations, rounded alike to within an ulp where XLA fuses them otherwise. The
  slow set in `.ci/run` runs with `MVEM_FDI_TEST_COMPILE=optimised`, XLA's own defaults,
  which is what users run;
- with `MVEM_FDI_CRASH_REPORT=FILE`, the run writes to FILE which tests took their
  pytest-xdist worker down with them (a native crash) and which failed otherwise, so that
  `.ci/rerun_crashed.py` can run the crashed ones again, each in a fresh interpreter.
"""

import gc
import json
import os
import shutil
import tempfile

import jax
import pytest

_QUICK_COMPILE = ("--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false",
                  "--xla_llvm_disable_expensive_passes=true")
_COMPILE = os.environ.get("MVEM_FDI_TEST_COMPILE", "quick")
if _COMPILE not in ("quick", "optimised"):
    raise ValueError(f"MVEM_FDI_TEST_COMPILE must be 'quick' or 'optimised', got {_COMPILE!r}")
if _COMPILE == "quick":
    _flags = os.environ.get("XLA_FLAGS", "")
    os.environ["XLA_FLAGS"] = " ".join(
        [_flags] + [f for f in _QUICK_COMPILE if f.split("=")[0] not in _flags]).strip()
# (XLA reads XLA_FLAGS when the backend starts, at `jax.devices()` below)


jax.config.update("jax_enable_x64", True)

_OWNED = "MVEM_FDI_CACHE" not in os.environ
if _OWNED:
    os.environ["MVEM_FDI_CACHE"] = tempfile.mkdtemp(prefix="mvem-fdi-test-jax-cache-")
_CACHE = os.environ["MVEM_FDI_CACHE"]
if _CACHE.lower() not in ("off", "0", "none", ""):
    os.makedirs(_CACHE, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", _CACHE)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.devices()  # the backend starts now (module docstring)


def _map_count() -> tuple[int, int] | None:
    """This process's memory mappings, and the kernel's limit on them (None off Linux)."""
    try:
        with open("/proc/self/maps", "rb") as f:
            n = sum(1 for _ in f)
        with open("/proc/sys/vm/max_map_count") as f:
            return n, int(f.read())
    except (OSError, ValueError):
        return None


def pytest_runtest_teardown(item, nextitem):
    """At the end of a test file, drop JAX's compiled programs when this process holds
    more than a third of the memory mappings the kernel allows it. Every compiled CPU
    program keeps a few mappings while its cache entry lives; a worker that runs the
    whole slow set compiles tens of thousands of programs, and at the kernel's limit
    (65530 by default) the next compile dies inside XLA (an abort or a segfault). One
    slow file has been seen to add more than 10 000 mappings, hence the margin; the
    default run's workers stay below 18 000 and never drop them."""
    if nextitem is not None and nextitem.path == item.path:
        return
    counts = _map_count()
    if counts is not None and counts[0] > counts[1] // 3:
        jax.clear_caches()
        gc.collect()


_CRASHED: list[str] = []
_FAILED: set[str] = set()


@pytest.hookimpl(optionalhook=True)
def pytest_handlecrashitem(crashitem, report, sched):
    """pytest-xdist's controller: the test a worker was running when it died."""
    _CRASHED.append(crashitem)


def pytest_runtest_logreport(report):
    if report.failed:
        _FAILED.add(report.nodeid)


def pytest_sessionfinish(session, exitstatus):
    """The controller (or a run without workers) writes the crash report; the process
    that made this run's cache folder removes it."""
    if hasattr(session.config, "workerinput"):
        return
    path = os.environ.get("MVEM_FDI_CRASH_REPORT")
    if path:
        with open(path, "w") as f:
            json.dump({"exitstatus": int(exitstatus), "crashed": sorted(set(_CRASHED)),
                       "failed": sorted(_FAILED - set(_CRASHED))}, f, indent=1)
    if _OWNED:
        shutil.rmtree(_CACHE, ignore_errors=True)
