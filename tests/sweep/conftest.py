"""Fixtures of the sweep tests (built once per test run): the tiny detector saved with
its config (`tiny`) and the one-process run of the tiny sweep (`single_run`)."""

import fcntl

import pytest
from _harness import DT, config_text, tiny_detector, tiny_engine

import fdi
from fdi.commands import sweep

_META = {"dt": DT, "note": "tiny test detector"}


@pytest.fixture(scope="session")
def tiny(tmp_path_factory, request):
    """The tiny detector and its config. Under pytest-xdist the first worker to get here
    builds and saves the detector in the run's shared temporary folder and the others
    load it (a saved detector loads back bit for bit); a plain run builds its own."""
    base = tmp_path_factory.mktemp("sweep")
    params, controller, sim = tiny_engine()
    if not hasattr(request.config, "workerinput"):  # not a pytest-xdist worker
        det_dir = fdi.save_detector(base / "det", tiny_detector(sim), _META)
    else:
        shared = tmp_path_factory.getbasetemp().parent / "tiny-sweep-detector"
        with open(f"{shared}.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            if not shared.exists():
                fdi.save_detector(shared, tiny_detector(sim), _META)
        det_dir = shared
    det = fdi.load_detector(det_dir)[0]
    config = base / "sweep.toml"
    config.write_text(config_text(det_dir))
    return dict(base=base, params=params, controller=controller, sim=sim, det=det,
                det_dir=det_dir, config=config)


@pytest.fixture(scope="session")
def single_run(tiny):
    out = tiny["base"] / "one"
    summary = sweep.main(tiny["config"], out, verbose=False)
    return out, summary
