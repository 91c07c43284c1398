"""Fixtures of the sweep tests (built once per test process): the tiny detector saved with
its config (`tiny`) and the one-process run of the tiny sweep (`single_run`)."""

import pytest
from _harness import DT, config_text, tiny_setup

import fdi
from fdi.commands import sweep


@pytest.fixture(scope="session")
def tiny(tmp_path_factory):
    base = tmp_path_factory.mktemp("sweep")
    params, controller, sim, det = tiny_setup()
    det_dir = fdi.save_detector(base / "det", det, {"dt": DT, "note": "tiny test detector"})
    config = base / "sweep.toml"
    config.write_text(config_text(det_dir))
    return dict(base=base, params=params, controller=controller, sim=sim, det=det,
                det_dir=det_dir, config=config)


@pytest.fixture(scope="session")
def single_run(tiny):
    out = tiny["base"] / "one"
    summary = sweep.main(tiny["config"], out, verbose=False)
    return out, summary
