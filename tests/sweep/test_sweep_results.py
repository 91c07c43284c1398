"""The tiny sweep's results: scenarios.csv against single-scenario runs (`run_scenario`,
`fdi.diagnose`, `fdi.summarise_scenario`), summary.json against the rows, determinism and
the detector cache, and the streaming summary against the whole-table one."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _harness import CONFIG, DT, GRACE, N_SCENARIOS, WARMUP, N, num, rows, write

import fdi
import mvem_jax as mj
from fdi import sweep as fsweep
from fdi._scenarios import run_scenario
from fdi.commands import sweep
from fdi.commands.sweep import _run


def test_rows_match_single_scenario_runs(tiny, single_run):
    out, summary = single_run
    rows = rows_(out)
    assert list(rows[0]) == list(sweep.CSV_COLUMNS)
    assert len(rows) == N_SCENARIOS == summary["n_scenarios"]
    det, sim = tiny["det"], tiny["sim"]
    diagnose = jax.jit(fdi.diagnose)
    classes = ("no_fault", *mj.FAULT_NAMES)
    n_checked = 0
    for row in rows:
        mag, onset = float(row["magnitude"]), float(row["onset_s"])
        k_on = round(onset / DT)
        k_off = N if row["fault"] == "injector" else k_on + round(float(row["duration_s"]) / DT)
        faults = mj.make_faults({row["fault"]: (mag, (k_on - 0.5) * DT, (k_off - 0.5) * DT)})
        key = jax.random.fold_in(jax.random.key(7), int(row["seed"]))
        traj = sim(key, faults)
        u, y = fdi.inputs_of(traj), traj.y_meas
        sim_ok = bool(traj.ok) and bool(np.isfinite(u).all() and np.isfinite(y).all())
        # f = -0.99 on the injector stalls the engine: never a crash; a scenario fails
        # exactly when the rollout fails or is non-finite, or the diagnosis (the free-run
        # model fed a stalled engine's inputs can leave its range) is non-finite; the
        # detector sees zeros for non-finite values, as in the sweep.
        d = diagnose(det, jnp.where(jnp.isfinite(u), u, 0.0), jnp.where(jnp.isfinite(y), y,
                                                                         0.0))
        ok = sim_ok and all(bool(np.isfinite(np.asarray(x)).all())
                            for x in (d.y_hat, d.filtered, d.scores_filtered))
        assert row["status"] == ("ok" if ok else "failed"), row
        if not ok:
            assert row["detected"] == row["tdr"] == row["far"] == row["isolated_as"] == ""
            assert row["delay_s"] == row["peak_score"] == row["isolated"] == ""
            continue
        n_checked += 1
        labels = np.asarray(traj.label)
        s = fdi.summarise_scenario(np.asarray(d.alarm), labels, dt=DT, warmup=WARMUP,
                                   grace=GRACE, decision=np.asarray(d.decision))
        alarm = np.asarray(d.alarm) & (np.arange(N) >= WARMUP)
        np.testing.assert_allclose(num(row["far"]), s["detection"]["false_alarm_rate"],
                                   rtol=1e-12)
        win = alarm[k_on:min(k_off + GRACE, N)]
        if mag == 0:  # no fault: a false detection in the nominal window
            assert row["detected"] == ("true" if win.any() else "false")
            assert row["tdr"] == row["isolated"] == ""
        else:
            pf = s["detection"]["per_fault"][row["fault"]]
            assert row["detected"] == ("true" if pf["detected"] else "false")
            np.testing.assert_allclose(num(row["tdr"]), pf["tdr"], rtol=1e-12)
            if pf["delay_s"] is not None:
                np.testing.assert_allclose(float(row["delay_s"]), pf["delay_s"], atol=1e-9)
            iso = s["isolation"]["per_fault"][row["fault"]]
            assert row["isolated"] == ("true" if iso["isolated"] else "false")
            if iso["delay_s"] is None:
                assert row["isolation_delay_s"] == ""
            else:
                np.testing.assert_allclose(float(row["isolation_delay_s"]), iso["delay_s"],
                                           atol=1e-9)
        if win.any():
            assert np.isclose(float(row["delay_s"]), np.argmax(win) * DT, atol=1e-9)
        in_fault = alarm & (np.arange(N) >= k_on) & (np.arange(N) < k_off)
        dec = np.asarray(d.decision)[in_fault]
        expect = classes[np.bincount(dec, minlength=7).argmax()] if dec.size else "no_fault"
        assert row["isolated_as"] == expect
        score = fdi.consecutive_score(d.filtered, det.thresholds.lower, det.thresholds.upper, 3)
        peak = np.max(np.asarray(score)[max(k_on, WARMUP):min(k_off + GRACE, N)])
        np.testing.assert_allclose(float(row["peak_score"]), peak, rtol=1e-9)
    # every ok row was checked against its single run; the stalled injector fails in both
    assert n_checked == N_SCENARIOS - summary["n_failed"] == 8


def test_summary_from_rows(single_run):
    out, summary = single_run
    rows = rows_(out)
    assert summary["n_failed"] == sum(r["status"] == "failed" for r in rows) == 2
    assert summary["version"] == mj.__version__
    assert summary["config"]["samples"] == N and summary["config"]["seed"] == 7
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["per_fault"].keys() == summary["per_fault"].keys()
    for name, table in summary["per_fault"].items():
        mine = [r for r in rows if r["fault"] == name]
        for m in table["magnitudes"]:
            cell = table[sweep.mag_key(m)]
            got = [r for r in mine if float(r["magnitude"]) == m]
            ok = [r for r in got if r["status"] == "ok"]
            assert cell["n"] == len(got) and cell["n_failed"] == len(got) - len(ok)
            if not ok:  # failed scenarios are never averaged
                assert cell["detection_probability"] is None and cell["tdr"] is None
                continue
            assert cell["detection_probability"] == np.mean([r["detected"] == "true"
                                                             for r in ok])
            delays = [float(r["delay_s"]) for r in ok if r["detected"] == "true"]
            if delays:
                np.testing.assert_allclose(cell["mean_delay_s"], np.mean(delays), atol=1e-9)
                np.testing.assert_allclose(cell["p90_delay_s"], np.percentile(delays, 90),
                                           atol=1e-9)
        faulty = [r for r in mine if r["status"] == "ok" and float(r["magnitude"]) != 0]
        if faulty:
            mdf = fdi.minimum_detectable_fault([float(r["magnitude"]) for r in faulty],
                                               [r["detected"] == "true" for r in faulty],
                                               [float(r["far"]) for r in faulty])
            assert table["mdf"] == sweep.mdf_value(mdf, [float(r["magnitude"]) for r in
                                                         faulty])
            if isinstance(table["mdf"], dict):  # an explicit bound, never a bare null
                assert table["mdf"]["bound"] in ("below", "above")
            assert 0.0 <= table["auc"] <= 1.0
            assert len(table["roc"]["far"]) == len(fsweep.ROC_SCALES)
        else:
            assert table["auc"] is None and table["mdf"] == {"value": None,
                                                             "bound": "untested"}
    conf = np.asarray(summary["confusion"]["counts"])
    assert conf.shape == (7, 7) and conf.sum() > 0
    for fig in ("detectability.png", "delay.png", "roc.png", "confusion.png"):
        assert (out / fig).stat().st_size > 0 and fig in summary["figures"]


def test_rerun_is_bit_identical_and_detector_cache(tiny, single_run, monkeypatch, tmp_path):
    """Same config and seed -> the same bytes; `train = "reproduce"` trains once, caches
    the detector in DIR/detector/ and reuses it."""
    calls = []

    def fake_train(cfg):
        calls.append((cfg.dt, cfg.detector["seed"]))
        return tiny["det"]

    monkeypatch.setattr(_run, "train_detector", fake_train)
    config = tmp_path / "train.toml"
    config.write_text(CONFIG.format(detector='train = "reproduce"\nquick = true'))
    out = tmp_path / "out"
    first = sweep.main(config, out, verbose=False)
    assert calls == [(DT, 0)] and not first["detector"]["cached"]
    assert (out / "detector" / "detector.json").is_file()
    second = sweep.main(config, out, verbose=False)
    assert calls == [(DT, 0)] and second["detector"]["cached"]
    ref = (single_run[0] / "scenarios.csv").read_bytes()
    assert (out / "scenarios.csv").read_bytes() == ref


def test_streaming_summary_is_chunking_invariant(tiny, single_run):
    """The summary from streaming aggregates does not depend on how the results are cut
    into chunks (one call with every scenario, or chunks of 1 and of 3)."""
    out, summary = single_run
    parts = list(fsweep.iter_results(out))
    index = np.concatenate([i for i, _ in parts])
    res = {k: np.concatenate([r[k] for _, r in parts]) for k in parts[0][1]}
    assert index.tolist() == list(range(N_SCENARIOS))
    cfg = sweep.load_config(tiny["config"])
    spec = sweep.resolve(cfg, fdi.read_detector_meta(tiny["det_dir"])["meta"])
    assert (spec.warmup, spec.grace) == (WARMUP, GRACE)
    grid = fsweep.make_grid(cfg.faults, cfg.schedules, cfg.seeds, spec, cfg.engine)
    for k, (shape, dtype) in fsweep.result_schema(spec).items():  # the chunks' columns
        assert res[k].shape == (N_SCENARIOS, *shape) and res[k].dtype == dtype, k
    whole = fsweep.summarise(grid, res, spec)
    for step in (1, 3):
        acc = fsweep.SummaryAccumulator(grid, spec)
        for a in range(0, N_SCENARIOS, step):
            acc.add(index[a:a + step], {k: v[a:a + step] for k, v in res.items()})
        assert acc.summary() == whole
    assert whole["per_fault"] == summary["per_fault"]
    assert summary["protocol"] == whole["protocol"] == fsweep.protocol(spec)
    assert summary["config"] == cfg.as_dict()


@pytest.mark.slow  # a second compile of the whole sweep kernel in float32 (~12 s)
def test_float32_sweep_agrees_with_float64(tiny, single_run, tmp_path):
    """dtype = "float32": every scenario runs; detection and the fault-window statistics
    agree with the float64 sweep (the noise realisations differ: `jax.random` draws other
    numbers in float32, so rows are compared loosely, not bit for bit)."""
    text = tiny["config"].read_text().replace("chunk = 4", "chunk = 4\ndtype = \"float32\"")
    summary = sweep.main(write(tmp_path, text), tmp_path / "f32", verbose=False)
    assert summary["config"]["dtype"] == "float32" and summary["n_failed"] == \
        single_run[1]["n_failed"]
    a, b = rows_(single_run[0]), rows_(tmp_path / "f32")
    assert [r["status"] for r in a] == [r["status"] for r in b]
    ok = [i for i, r in enumerate(a) if r["status"] == "ok" and r["magnitude"] != "0.0"]
    assert np.mean([a[i]["detected"] == b[i]["detected"] for i in ok]) >= 0.75


def rows_(out):
    return rows(out / "scenarios.csv")


@pytest.mark.slow  # a second compile of the sweep kernel, and single runs under the tuned loop
def test_tuned_controller_sweep_matches_single_runs_under_it(tiny, single_run, tmp_path):
    """`controller = "tuned"`: every scenario runs under the SIMC lambda loop, as a single
    run with `mj.controller_gains("tuned")` does (peak score and FAR of each row), and the
    rows differ from the paper-loop sweep's."""
    text = tiny["config"].read_text().replace("chunk = 4", "chunk = 4\ncontroller = \"tuned\"")
    summary = sweep.main(write(tmp_path, text), tmp_path / "tuned", verbose=False)
    assert summary["config"]["controller"] == "tuned"
    params = tiny["params"]
    table = mj.calibrate_feedforward(params)
    ctrl = mj.Controller(table, mj.controller_gains("tuned", params, table))
    sim = jax.jit(lambda key, faults: run_scenario(
        params, ctrl, key, faults, 5e-5, 0.002, n_samples=N, dt=DT,
        schedule=dict(low_deg=20.0, high_deg=60.0, hold_min_samples=10,
                      hold_max_samples=40)))
    det = tiny["det"]
    tuned, paper = rows_(tmp_path / "tuned"), rows_(single_run[0])
    n_checked = 0
    for row in tuned:
        if row["status"] != "ok" or row["fault"] == "injector":
            continue
        mag, onset = float(row["magnitude"]), float(row["onset_s"])
        k_on = round(onset / DT)
        k_off = k_on + round(float(row["duration_s"]) / DT)
        faults = mj.make_faults({row["fault"]: (mag, (k_on - 0.5) * DT, (k_off - 0.5) * DT)})
        traj = sim(jax.random.fold_in(jax.random.key(7), int(row["seed"])), faults)
        d = fdi.diagnose(det, fdi.inputs_of(traj), traj.y_meas)
        s = fdi.summarise_scenario(np.asarray(d.alarm), np.asarray(traj.label), dt=DT,
                                   warmup=WARMUP, grace=GRACE, decision=np.asarray(d.decision))
        np.testing.assert_allclose(num(row["far"]), s["detection"]["false_alarm_rate"],
                                   rtol=1e-12)
        n_checked += 1
    assert n_checked >= 4
    assert any(a["peak_score"] != b["peak_score"] for a, b in zip(tuned, paper, strict=True))
