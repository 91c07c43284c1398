"""The sweep's `[adapt]` table: the detector adapted online on each engine
(`fdi.diagnose_adaptive`) inside the sweep kernel. The config's keys, defaults and errors
(no sweep: fast); a slow run of the tiny sweep with the correction pinned at zero against
the same sweep without the table, and with a live adaptation against `diagnose_adaptive`
re-run on one scenario."""


import jax
import numpy as np
import pytest
from _harness import PARSE_HEAD, config_text, rows
from _harness import parse as _parse

import fdi
import mvem_jax as mj
from fdi import sweep as fsweep
from fdi.commands import sweep

HEAD = PARSE_HEAD.replace("seeds = 3", "seeds = 2").replace("warmup_samples = 30\n", "")


def _settings(a: fdi.Adaptation) -> tuple:
    return (float(a.forgetting), int(a.hold_off), int(a.learn), float(a.p0), a.features)


def test_adapt_keys_defaults_and_warmup():
    cfg = _parse(HEAD + "[adapt]\nlearn_samples = 60\n")
    assert isinstance(cfg.adapt, fdi.Adaptation)
    assert _settings(cfg.adapt) == (0.999, 50, 60, 10.0, "output_layer")
    assert _settings(cfg.adapt) == _settings(fdi.Adaptation(learn=60))  # the library's
    assert sweep.resolve(cfg, {}).warmup == 60  # the learning samples are never scored
    assert cfg.as_dict()["adapt"] == {"forgetting": 0.999, "hold_off_samples": 50,
                                      "learn_samples": 60, "p0": 10.0,
                                      "features": "output_layer"}
    every = _parse("warmup_samples = 80\n" + HEAD + '[adapt]\nforgetting = 1\n'
                   'hold_off_samples = 0\nlearn_samples = 0\np0 = 1e-3\nfeatures = "offset"\n')
    assert (_settings(every.adapt), sweep.resolve(every, {}).warmup) == (
        (1.0, 0, 0, 1e-3, "offset"), 80)
    plain = _parse(HEAD)
    assert plain.adapt is None and "adapt" not in plain.as_dict()  # no table, no entry


@pytest.mark.parametrize("extra, match", [
    ("forgetting = 0", r"\[adapt\]\.forgetting must be > 0"),
    ("forgetting = 1.5", r"\[adapt\]\.forgetting must be <= 1"),
    ("forgetting = nan", r"\[adapt\]\.forgetting must be finite"),
    ("hold_off_samples = -1", r"\[adapt\]\.hold_off_samples must be >= 0"),
    ("hold_off_samples = 2.5", r"\[adapt\]\.hold_off_samples must be an integer"),
    ("learn_samples = 300", r"\[adapt\]\.learn_samples must be <= 299"),
    ("p0 = 0", r"\[adapt\]\.p0 must be > 0"),
    ('features = "ofset"', r"features must be one of .*did you mean 'offset'"),
    ("forgeting = 0.99", r"unknown key 'forgeting'; did you mean 'forgetting'"),
    ("learn_samples = 120", r"onset 10.0 s \(sample 100\) must lie in the scored run, "
                            r"samples 120\.\.299"),
])
def test_adapt_errors_are_named(extra, match):
    with pytest.raises(sweep.SweepConfigError, match=match):
        sweep.resolve(_parse(HEAD + "[adapt]\n" + ("" if "learn" in extra else
                                                   "learn_samples = 0\n") + extra + "\n"), {})


def test_warmup_below_the_learning_samples_is_refused():
    with pytest.raises(sweep.SweepConfigError,
                       match=r"warmup_samples \(30\) must be >= \[adapt\]\.learn_samples \(60\)"):
        _parse("warmup_samples = 30\n" + HEAD + "[adapt]\nlearn_samples = 60\n")


@pytest.fixture(scope="module")
def adapt_runs(tiny, tmp_path_factory):
    base = tmp_path_factory.mktemp("adapt")
    det_dir = tiny["det_dir"]
    text = config_text(det_dir)
    pinned = text + ("\n[adapt]\nforgetting = 1.0\nhold_off_samples = 0\nlearn_samples = 0\n"
                     "p0 = 1e-30\n")
    live = text + "\n[adapt]\nforgetting = 0.99\nhold_off_samples = 10\nlearn_samples = 30\n"
    out = {}
    for name, cfg in (("plain", text), ("pinned", pinned), ("live", live)):
        path = base / f"{name}.toml"
        path.write_text(cfg)
        out[name] = (base / name, sweep.main(path, base / name, verbose=False))
    return dict(out, det_dir=det_dir)


@pytest.mark.slow
def test_pinned_adaptation_is_the_fixed_detectors_sweep(adapt_runs):
    """P(0) ~ 0 and no forgetting: the correction stays 0, so every scored number equals
    the sweep without the table (same warm-up: 30 samples in both)."""
    plain = rows(adapt_runs["plain"][0] / "scenarios.csv")
    pinned = rows(adapt_runs["pinned"][0] / "scenarios.csv")
    assert len(plain) == len(pinned) == 10
    for a, b in zip(plain, pinned):
        for k, v in a.items():
            if v in ("", "nan") or not v.replace(".", "").replace("-", "").replace(
                    "e", "").replace("+", "").isdigit():
                assert v == b[k], (k, v, b[k])
            else:
                np.testing.assert_allclose(float(b[k]), float(v), rtol=1e-9, atol=1e-12,
                                           err_msg=k)


@pytest.mark.slow
def test_live_adaptation_rows_are_diagnose_adaptive_rerun(adapt_runs):
    """A scenario of the live-adapted sweep, re-run alone: the closed loop of
    `fdi.sweep.simulate_one` and `fdi.diagnose_adaptive` give its FAR and alarm count."""
    out, summary = adapt_runs["live"]
    # the two injector rows (magnitude -0.99: the engine stalls) fail in every variant
    assert summary["n_failed"] == adapt_runs["plain"][1]["n_failed"] == 2
    assert summary["config"]["adapt"]["learn_samples"] == 30
    got = rows(out / "scenarios.csv")
    det, _ = fdi.load_detector(adapt_runs["det_dir"])
    cfg = sweep.load_config(out.parent / "live.toml")
    spec = fsweep.SweepSpec(n_samples=cfg.samples, dt=cfg.dt, warmup=cfg.warmup,
                            grace=cfg.grace, seed=cfg.seed, noise=cfg.noise)
    assert sweep.resolve(cfg, {}) == spec
    grid = fsweep.make_grid(cfg.faults, cfg.schedules, cfg.seeds, spec)
    params = mj.EngineParams()
    ctrl = mj.default_controller(params)
    for i in (0, 3):  # a fault-free window and a faulty one
        sc = jax.tree.map(lambda x: x[i], grid)
        traj = fsweep.simulate_one(params, ctrl, sc, spec)
        d = fdi.diagnose_adaptive(det, cfg.adapt, fdi.inputs_of(traj), traj.y_meas)
        assert got[i]["scenario"] == str(i) and got[i]["status"] == "ok"
        alarm, labels = np.asarray(d.alarm), np.asarray(traj.label)
        ref = fdi.summarise_scenario(alarm, labels, dt=cfg.dt, warmup=spec.warmup,
                                     grace=cfg.grace, decision=np.asarray(d.decision))
        np.testing.assert_allclose(float(got[i]["far"]),
                                   ref["detection"]["false_alarm_rate"], rtol=1e-12)
        on, off = int(np.asarray(sc.k_on)), int(np.asarray(sc.k_off))
        k = np.arange(cfg.samples)
        hits = alarm & (k >= spec.warmup) & (k >= on) & (k < min(off + cfg.grace, cfg.samples))
        assert (got[i]["detected"] == "true") == bool(hits.any())
        if hits.any():
            np.testing.assert_allclose(float(got[i]["delay_s"]),
                                       (np.argmax(hits) - on) * cfg.dt, rtol=1e-9)
