"""Sweeps over fleets: the config's `[engine]` table and its errors, the per-scenario
draw of the plants (reproducible, independent of the chunking), the `param_<name>`
columns against the closed loop re-run on those parameters, the fleet's fault-free FAR,
`--resume` refusing a changed `[engine]`, and an absent table leaving the sweep as it was.

The default tests run no sweep (config, draws, streaming summary, chunk store: a few
seconds); the ones that run the tiny sweep (its 300-sample shape and its tiny detector)
are slow-marked.
"""

import dataclasses
import json
import math
from pathlib import Path

import jax
import numpy as np
import pytest
from _harness import PARSE_HEAD, config_text, rows, spawn_processes, stop
from _harness import parse as _parse

import fdi
import mvem_jax as mj
from fdi import sweep as fsweep
from fdi.commands import sweep
from fdi.commands.sweep import _run
from fdi.sweep import (
    ENGINE_STREAM,
    ChunkStore,
    EngineSpec,
    ResumeMismatchError,
    SummaryAccumulator,
    draw_engines,
    param_columns,
    sensor_options,
)

HEAD = PARSE_HEAD
ENGINE = """
[engine]
dispersion = { V_i = 0.03, I_ac = 0.05, eta_lam = 0.02 }
pressure_form = "adiabatic"
"""


SENSORS = """sensor_lag_s = { temperature = 1.0, afr = 0.1 }
sensor_resolution = { speed = 1.0 }
"""


def _spec(cfg):
    return sweep.resolve(cfg, {})


def _grid(cfg):
    return fsweep.make_grid(cfg.faults, cfg.schedules, cfg.seeds, _spec(cfg), cfg.engine)


# ------------------------------------------------------------------------------ the config


def test_engine_keys_and_defaults():
    cfg = _parse(HEAD + ENGINE)
    assert _spec(cfg) == fsweep.SweepSpec(n_samples=300, dt=0.1, warmup=30, grace=20, seed=7,
                                          options=cfg.engine.options,
                                          sensors=cfg.engine.sensors)
    assert cfg.engine == EngineSpec(dispersion=(("I_ac", 0.05), ("V_i", 0.03),
                                                ("eta_lam", 0.02)),
                                    distribution="normal", pressure_form="adiabatic",
                                    delay_mode="lag")
    assert cfg.engine.options == mj.ModelOptions(pressure_form="adiabatic")
    off = {"speed": 0.0, "pressure": 0.0, "temperature": 0.0, "afr": 0.0}
    assert cfg.as_dict()["engine"] == {
        "dispersion": {"I_ac": 0.05, "V_i": 0.03, "eta_lam": 0.02},
        "distribution": "normal", "pressure_form": "adiabatic", "delay_mode": "lag",
        "sensor_lag_s": off, "sensor_resolution": off, "plant": ["nominal"]}
    assert cfg.engine.sensors == ((0.0,) * 4, (0.0,) * 4)
    every = _parse(HEAD + '[engine]\ndispersion = { k_b = 0 }\ndistribution = "uniform"\n'
                   'pressure_form = "isothermal"\ndelay_mode = "none"\n'
                   'sensor_lag_s = { afr = 0.1, temperature = 2 }\n'
                   'sensor_resolution = { speed = 1.0, pressure = 0.001 }\n').engine
    assert (every.dispersion, every.distribution, every.delay_mode) == (
        (("k_b", 0.0),), "uniform", "none")
    assert every.sensors == ((0.0, 0.0, 2.0, 0.1), (1.0, 0.001, 0.0, 0.0))
    assert sensor_options(every.sensors) == mj.SensorOptions(lag_s=(0.0, 0.0, 2.0, 0.1),
                                                             resolution=(1.0, 0.001, 0, 0))
    assert sensor_options(cfg.engine.sensors) is None  # off: the ideal sensors' kernel
    # an empty table: every default (the nominal plant); an absent one: no `engine` at
    # all in the normalised config (its fingerprint does not change with the table's keys)
    assert _parse(HEAD + "[engine]\n").engine == EngineSpec()
    plain = _parse(HEAD)
    assert plain.engine is None and "engine" not in plain.as_dict()


@pytest.mark.parametrize("table, match", [
    ("dispersion = { V_I = 0.03 }", r"unknown parameter 'V_I'; did you mean 'V_i'\?"),
    ("dispersion = { iac = 0.03 }", r"unknown parameter 'iac'; did you mean 'I_ac'\?"),
    ("dispersion = { volume = 0.03 }", r"unknown parameter 'volume' \(allowed: p_a"),
    ("dispersion = { V_i = -0.01 }", r"dispersion.V_i must be finite and >= 0.*-0.01"),
    ("dispersion = { V_i = nan }", r"dispersion.V_i must be finite and >= 0.*nan"),
    ("dispersion = { V_i = inf }", r"dispersion.V_i must be finite and >= 0.*inf"),
    ("dispersion = { V_i = \"3 %\" }", r"dispersion.V_i must be a number"),
    ("dispersion = { V_i = true }", r"dispersion.V_i must be a number"),
    ("dispersion = 0.03", r"dispersion must be a table"),
    ("pressure_form = \"adiabatc\"", r"pressure_form must be one of \('isothermal', "
                                     r"'adiabatic'\), got 'adiabatc'; did you mean "
                                     r"'adiabatic'\?"),
    ("delay_mode = \"lagged\"", r"delay_mode must be one of \('lag', 'none'\)"),
    ("distribution = \"gauss\"", r"distribution must be one of \('normal', 'uniform'\)"),
    ("dispersoin = { V_i = 0.03 }", r"unknown key 'dispersoin'; did you mean 'dispersion'\?"),
    ("sensor_lag_s = { temperatur = 1.0 }", r"sensor_lag_s: unknown sensor 'temperatur'; "
                                            r"did you mean 'temperature'\?"),
    ("sensor_lag_s = { afr = -0.1 }", r"sensor_lag_s.afr must be in \[0, 10.0\].*-0.1"),
    ("sensor_lag_s = { afr = 11.0 }", r"sensor_lag_s.afr must be in \[0, 10.0\]"),
    ("sensor_resolution = { speed = nan }", r"sensor_resolution.speed must be finite and "
                                            r">= 0"),
    ("sensor_resolution = { speed = \"1 rpm\" }", r"sensor_resolution.speed must be a number"),
    ("sensor_resolution = 1.0", r"sensor_resolution must be a table"),
])
def test_engine_errors_are_named(table, match):
    with pytest.raises(sweep.SweepConfigError, match=match) as e:
        _parse(HEAD + "[engine]\n" + table + "\n")
    assert isinstance(e.value, sweep.EngineConfigError | sweep.UnknownKeyError)
    with pytest.raises(sweep.SweepConfigError, match="must be a table"):
        _parse("engine = 3\n" + HEAD)


def test_shipped_fleet_config():
    """experiments/configs/fleet.toml: 3 % on every dispersed parameter, the adiabatic
    plant, the paper's six faults at the paper's magnitudes (and a fault-free window)."""
    cfg = sweep.load_config(Path(__file__).resolve().parents[2] / "experiments" / "configs"
                            / "fleet.toml")
    assert cfg.engine.pressure_form == "adiabatic" and len(cfg.engine.dispersion) >= 5
    assert all(rel == 0.03 for _, rel in cfg.engine.dispersion)
    assert {f.name: set(f.magnitudes) for f in cfg.faults} == {
        name: {0.0, m} for name, m in mj.PAPER_MAGNITUDES.items()}
    assert cfg.seeds >= 20


def test_impossible_dispersion_is_refused():
    """p_c (a pressure ratio in (0, 1)) at 100 %: far too many draws outside its range."""
    cfg = _parse(HEAD + "[engine]\ndispersion = { p_c = 1.0 }\n")
    with pytest.raises(ValueError, match="p_c.*outside its physical range"):
        _grid(cfg)


# ------------------------------------------------------------------------------ the draw


def test_draw_is_per_scenario_reproducible_and_chunk_independent():
    cfg = _parse(HEAD + ENGINE)
    grid = _grid(cfg)
    n = grid.size
    assert n == 6 and sorted(grid.engine) == ["I_ac", "V_i", "eta_lam"]
    assert grid.engine["V_i"].shape == (n,) and grid.engine["eta_lam"].shape == (n, 3)
    # the same config: the same engines, bit for bit; another seed: others
    again = _grid(_parse(HEAD + ENGINE))
    for k in grid.engine:
        np.testing.assert_array_equal(again.engine[k], grid.engine[k])
    other = _grid(_parse(HEAD.replace("seed = 7", "seed = 8") + ENGINE))
    assert not np.any(other.engine["V_i"] == grid.engine["V_i"])
    # a scenario's engine depends on its index alone: drawn for any subset in any order,
    # and in chunks of any size (padding repeats the last real scenario)
    sub = draw_engines(cfg.engine, cfg.seed, [5, 2, 0])
    for k in grid.engine:
        np.testing.assert_array_equal(sub[k], grid.engine[k][[5, 2, 0]])
    for size in (1, 3, 4, 8):
        rows = []
        for start in range(0, n, size):
            chunk, n_real = fsweep.pad_chunk(grid, start, size)
            assert chunk.engine["V_i"].shape == (size,)
            rows.append(chunk.engine["eta_lam"][:n_real])
        np.testing.assert_array_equal(np.concatenate(rows), grid.engine["eta_lam"])
    # the independent reference: sample_fleet's documented draw on the scenario's key,
    # base·(1 + rel·z), z ~ N(0, 1) from fold_in(key, the parameter's index)
    base = mj.EngineParams()
    for i in (0, 4):
        key = jax.random.fold_in(jax.random.fold_in(jax.random.key(7), ENGINE_STREAM), i)
        for name, rel in cfg.engine.dispersion:
            b = np.asarray(getattr(base, name))
            z = np.asarray(jax.random.normal(jax.random.fold_in(key, mj.PARAM_NAMES.index(
                name)), (1, *b.shape), dtype=b.dtype))[0]
            np.testing.assert_allclose(grid.engine[name][i], b * (1 + rel * z), rtol=1e-15)


def test_draw_statistics_and_absent_engine():
    """Over 4000 scenarios the relative std of each draw is the configured one (within
    the sampling error of a std, about 1.1 % relative here: a 5 % margin), the mean the
    base; without dispersion the grid carries no engine."""
    spec = EngineSpec(dispersion=(("I_ac", 0.05), ("V_i", 0.03)))
    d = draw_engines(spec, 0, np.arange(4000))
    base = mj.EngineParams()
    for name, rel in spec.dispersion:
        r = d[name] / float(getattr(base, name)) - 1
        assert abs(np.std(r) / rel - 1) < 0.05 and abs(np.mean(r)) < 4 * rel / math.sqrt(4000)
    assert draw_engines(EngineSpec(pressure_form="adiabatic"), 0, np.arange(3)) is None
    plain = _grid(_parse(HEAD))
    assert plain.engine is None
    assert fsweep.pad_chunk(plain, 0, 4)[0].engine is None


# ------------------------------------------------------------------------------ outputs


def _results(n: int, rng) -> dict:
    spec = fsweep.SweepSpec(n_samples=300)
    res = fsweep.empty_results(spec, n)
    res["ok"][:] = True
    res["ok"][2] = False
    res["n_fault_free"][:] = rng.integers(100, 250, n)
    res["n_false_alarms"][:] = rng.integers(0, 30, n)
    res["far"][:] = res["n_false_alarms"] / res["n_fault_free"]
    res["n_fault_free"][2] = res["n_false_alarms"][2] = 0  # a failed scenario counts 0
    res["far"][2] = np.nan
    for k in ("delay_s", "tdr", "isolation_delay_s", "peak_score"):
        res[k][:] = np.nan
    return res


def test_csv_columns_and_fleet_far():
    cfg = _parse(HEAD + ENGINE)
    grid, spec = _grid(cfg), _spec(cfg)
    n = grid.size
    res = _results(n, np.random.default_rng(0))
    cols = sweep.csv_columns(grid)
    names = ["param_I_ac", "param_V_i", "param_eta_lam_0", "param_eta_lam_1",
             "param_eta_lam_2"]
    assert cols == sweep.CSV_COLUMNS + tuple(names)
    assert [c for c, _, _ in param_columns(grid.engine)] == names
    table = sweep.csv_rows(grid, np.arange(n), res, spec)
    for i, row in enumerate(table):
        got = dict(zip(cols, row))
        assert float(got["param_V_i"]) == grid.engine["V_i"][i]  # repr: exact
        assert [float(got[f"param_eta_lam_{j}"]) for j in range(3)] == \
            grid.engine["eta_lam"][i].tolist()
    # the fleet's fault-free FAR, streamed in two chunks: pooled over the ok scenarios,
    # and the worst ok scenario's
    acc = SummaryAccumulator(grid, spec, cfg.engine)
    acc.add(np.arange(0, 4), {k: v[:4] for k, v in res.items()})
    acc.add(np.arange(4, n), {k: v[4:] for k, v in res.items()})
    fleet = acc.summary()["fleet"]
    ok = np.arange(n) != 2
    assert fleet["far_fault_free"] == res["n_false_alarms"][ok].sum() / \
        res["n_fault_free"][ok].sum()
    worst = int(np.nanargmax(np.where(ok, res["far"], -1)))
    assert fleet["far_fault_free_worst"] == res["far"][worst]
    assert fleet["far_fault_free_worst_scenario"] == worst
    assert fleet["n_fault_free_samples"] == res["n_fault_free"][ok].sum()
    assert fleet["engine"] == cfg.as_dict()["engine"] and fleet["n_engines"] == n
    # no [engine] table: no fleet block, no param columns
    plain_cfg = _parse(HEAD)
    plain = _grid(plain_cfg)
    assert sweep.csv_columns(plain) == sweep.CSV_COLUMNS
    assert len(sweep.csv_rows(plain, np.arange(n), res, spec)[0]) == len(sweep.CSV_COLUMNS)
    acc = SummaryAccumulator(plain, spec, plain_cfg.engine)
    acc.add(np.arange(n), res)
    assert "fleet" not in acc.summary()


def test_resume_refuses_a_changed_engine(tmp_path):
    def store(cfg, resume):
        return ChunkStore(tmp_path, fingerprint=_run.fingerprint(cfg, "d"),
                          config=cfg.as_dict(), detector_sha256="d", chunk=4, n_chunks=2,
                          n_scenarios=6, resume=resume)

    a = _parse(HEAD + ENGINE)
    s = store(a, False)
    s.write(0, _results(4, np.random.default_rng(1)))
    assert store(a, True).missing() == [1]  # the same [engine]: resumed
    changed = _parse(HEAD + ENGINE.replace("V_i = 0.03", "V_i = 0.04"))
    with pytest.raises(ResumeMismatchError, match=r"changed: engine\.dispersion\.V_i"):
        store(changed, True)
    plant = _parse(HEAD + ENGINE.replace("adiabatic", "isothermal"))
    with pytest.raises(ResumeMismatchError, match=r"changed: engine\.pressure_form"):
        store(plant, True)
    with pytest.raises(ResumeMismatchError, match=r"changed: engine"):
        store(_parse(HEAD), True)  # the table removed


# ------------------------------------------------------------------------------ sweeps


@pytest.fixture(scope="module")
def fleet_runs(tiny, tmp_path_factory):
    """The tiny sweep (no [engine]; an empty [engine]; a fleet on the adiabatic plant, in
    chunks of 4 and of 3)."""
    base = tmp_path_factory.mktemp("fleet")
    det_dir = tiny["det_dir"]
    text = config_text(det_dir)
    fleet = text + ENGINE.replace("{ ", "{ m_at1 = 0.02, ") + SENSORS
    out = {}
    for name, cfg in (("plain", text), ("empty", text + "\n[engine]\n"), ("fleet", fleet),
                      ("fleet3", fleet.replace("chunk = 4", "chunk = 3"))):
        path = base / f"{name}.toml"
        path.write_text(cfg)
        out[name] = (base / name, sweep.main(path, base / name, verbose=False))
    return dict(out, det_dir=det_dir, base=base)


def _comparable(s):
    drop = {"timings", "detector", "config_file", "fingerprint", "num_processes", "fleet",
            "results"}
    return {k: (v if k != "config" else {c: x for c, x in v.items() if c != "engine"})
            for k, v in s.items() if k not in drop}


@pytest.mark.slow
def test_absent_or_default_engine_is_the_nominal_sweep(fleet_runs):
    """No [engine] table: the nominal columns and kernel (the grid carries no engine;
    `test_sweep_results.test_rows_match_single_scenario_runs` checks those rows against
    `run_scenario`); an [engine] table of defaults gives byte-identical rows."""
    (plain, sp), (empty, se) = fleet_runs["plain"], fleet_runs["empty"]
    assert (plain / "scenarios.csv").read_bytes() == (empty / "scenarios.csv").read_bytes()
    assert list(rows(plain / "scenarios.csv")[0]) == list(sweep.CSV_COLUMNS)
    assert "fleet" not in sp and "engine" not in sp["config"]
    off = {"speed": 0.0, "pressure": 0.0, "temperature": 0.0, "afr": 0.0}
    assert se["config"]["engine"] == {"dispersion": {}, "distribution": "normal",
                                      "pressure_form": "isothermal", "delay_mode": "lag",
                                      "sensor_lag_s": off, "sensor_resolution": off,
                                      "plant": ["nominal"]}
    assert json.dumps(_comparable(sp), sort_keys=True) == \
        json.dumps(_comparable(se), sort_keys=True)
    assert se["fleet"]["far_fault_free"] is not None


@pytest.mark.slow
def test_fleet_rows_are_the_plants_they_name(fleet_runs):
    """Every ok row of the fleet sweep re-run alone: `simulate_closed_loop` on the
    `param_<name>` values of the row with the adiabatic manifold and the sensor lags and
    quantisation, diagnosed by the nominal detector; its FAR and peak score are the
    row's."""
    out, summary = fleet_runs["fleet"]
    table = rows(out / "scenarios.csv")
    det, _ = fdi.load_detector(fleet_runs["det_dir"])
    params0 = mj.EngineParams()
    controller = mj.default_controller(params0)
    opts = mj.ModelOptions(pressure_form="adiabatic")
    sensors = mj.SensorOptions(lag_s=(0.0, 0.0, 1.0, 0.1), resolution=(1.0, 0.0, 0.0, 0.0))

    @jax.jit
    def run(params, key, faults):
        k_sched, k_noise = jax.random.split(key)
        sch = mj.make_schedule("prbs", k_sched, 300, amplitude_kg_s=5e-5, low_deg=20.0,
                               high_deg=60.0, hold_min_samples=10, hold_max_samples=40)
        traj = mj.simulate_closed_loop(params, controller, sch.throttle_deg,
                                       fuel_offset_kg_s=sch.fuel_offset_kg_s, dt=0.1,
                                       faults=faults, noise=0.002, key=k_noise, options=opts,
                                       sensors=sensors)
        return traj, fdi.diagnose(det, fdi.inputs_of(traj), traj.y_meas)

    names = [c for c in table[0] if c.startswith("param_")]
    assert names == ["param_I_ac", "param_V_i", "param_eta_lam_0", "param_eta_lam_1",
                     "param_eta_lam_2", "param_m_at1"]
    seen = set()
    checked = 0
    for row in table:
        vals = {n: float(row[n]) for n in names}
        seen.add(vals["param_V_i"])
        if row["status"] != "ok" or row["scenario"] not in ("0", "3", "7"):
            continue
        params = mj.EngineParams(
            I_ac=vals["param_I_ac"], V_i=vals["param_V_i"], m_at1=vals["param_m_at1"],
            eta_lam=[vals[f"param_eta_lam_{j}"] for j in range(3)])
        mag, k_on = float(row["magnitude"]), round(float(row["onset_s"]) / 0.1)
        k_off = k_on + round(float(row["duration_s"]) / 0.1)
        faults = mj.make_faults({row["fault"]: (mag, (k_on - 0.5) * 0.1, (k_off - 0.5) * 0.1)})
        key = jax.random.fold_in(jax.random.key(7), int(row["seed"]))
        traj, d = run(params, key, faults)
        s = fdi.summarise_scenario(np.asarray(d.alarm), np.asarray(traj.label), dt=0.1,
                                   warmup=30, grace=20, decision=np.asarray(d.decision))
        np.testing.assert_allclose(float(row["far"]), s["detection"]["false_alarm_rate"],
                                   rtol=1e-12)
        score = fdi.consecutive_score(d.filtered, det.thresholds.lower,
                                         det.thresholds.upper, det.n_consecutive)
        peak = np.max(np.asarray(score)[max(k_on, 30):min(k_off + 20, 300)])
        np.testing.assert_allclose(float(row["peak_score"]), peak, rtol=1e-9)
        checked += 1
    assert checked == 3
    assert len(seen) == len(table) == summary["n_scenarios"]  # one engine per scenario


@pytest.mark.slow
def test_small_fleet_sweep(fleet_runs):
    """The fleet sweep runs (only the stalled injector fails, as on the nominal engine);
    its engines do not depend on the chunk size; the fleet block agrees with the rows."""
    (out, s), (out3, s3) = fleet_runs["fleet"], fleet_runs["fleet3"]
    assert s["n_failed"] == fleet_runs["plain"][1]["n_failed"] == 2
    table, table3 = rows(out / "scenarios.csv"), rows(out3 / "scenarios.csv")
    for r, q in zip(table, table3, strict=True):
        for k in r:
            if k == "peak_score":  # another chunk shape vectorises the blocks differently
                assert (r[k] == q[k] == "") or math.isclose(float(r[k]), float(q[k]),
                                                            rel_tol=1e-12)
            else:
                assert r[k] == q[k], (k, r["scenario"])
    fl = s["fleet"]
    assert s3["fleet"] == fl  # counts: exact whatever the chunking
    fars = [float(r["far"]) for r in table if r["status"] == "ok"]
    assert fl["far_fault_free_worst"] == max(fars)
    assert min(fars) <= fl["far_fault_free"] <= max(fars)
    assert fl["engine"]["pressure_form"] == "adiabatic" == s["config"]["engine"][
        "pressure_form"]
    assert Path(out / "summary.json").is_file()


@pytest.mark.slow
def test_two_processes_see_the_same_fleet(fleet_runs):
    """The fleet sweep on two processes (localhost): process 0's scenarios.csv is the
    one-process run's, param_ columns included, byte for byte (one device each, the same
    chunks), and a --resume of it with another [engine] is refused."""
    base = fleet_runs["base"]
    cfg = base / "fleet.toml"
    procs = spawn_processes(cfg, [base / f"two-{i}" for i in (0, 1)],
                            [base / f"two-{i}.log" for i in (0, 1)],
                            extra=("--wait-timeout", "300"))
    try:
        rcs = [p.wait(timeout=600) for p, _ in procs]
    finally:
        stop(procs)
    assert rcs == [0, 0], (base / "two-0.log").read_text()[-3000:]
    one = fleet_runs["fleet"][0]
    assert (base / "two-0" / "scenarios.csv").read_bytes() == \
        (one / "scenarios.csv").read_bytes()
    two = json.loads((base / "two-0" / "summary.json").read_text())
    assert two["fleet"] == fleet_runs["fleet"][1]["fleet"]
    other = base / "other.toml"
    other.write_text(cfg.read_text().replace("V_i = 0.03", "V_i = 0.01"))
    with pytest.raises(ResumeMismatchError, match=r"engine\.dispersion\.V_i"):
        sweep.main(other, one, resume=True, verbose=False)


@pytest.mark.slow
def test_vmap_rollout_runs_the_same_plants():
    """The `"vmap"` rollout (one `simulate_closed_loop` per scenario, the reference path)
    and the batched one run the same per-scenario plants, model and sensor options."""
    cfg = _parse(HEAD.replace("samples = 300", "samples = 120")
                 .replace("warmup_samples = 30", "warmup_samples = 10")
                 .replace("onsets_s = [10.0]", "onsets_s = [5.0]") + ENGINE + SENSORS)
    base = _spec(cfg)
    grid = _grid(cfg)
    chunk, _ = fsweep.pad_chunk(grid, 0, 4)
    params = mj.EngineParams()
    controller = mj.default_controller(params)
    out = {}
    for rollout in ("batched", "vmap"):
        spec = dataclasses.replace(base, rollout=rollout)
        out[rollout] = jax.jit(lambda c, spec=spec: fsweep.simulate_chunk(
            params, controller, c, spec).y_meas)(chunk)
    np.testing.assert_allclose(out["vmap"], out["batched"], rtol=1e-9)
