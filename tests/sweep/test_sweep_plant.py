"""Sweeps on plant variants: the `[engine]` key `plant` (presets of `mvem_jax.make_plant`),
its errors, its record in the normalised config and the chunk store's fingerprint, the
rows of a sweep on the mismatched plant against single-scenario runs on that plant, both
rollouts running it, and the nominal default leaving the sweep bit for bit as it was.

The default tests run no sweep; the ones that compile the sweep kernel are slow-marked.
"""

import dataclasses
import json

import jax
import numpy as np
import pytest
from _harness import DT, GRACE, PARSE_HEAD, WARMUP, N, config_text, num, rows
from _harness import parse as _parse

import fdi
import mvem_jax as mj
from fdi import sweep as fsweep
from fdi._scenarios import run_scenario
from fdi.commands import sweep
from fdi.commands.sweep import _run
from fdi.sweep import ChunkStore, EngineSpec, ResumeMismatchError

HEAD = PARSE_HEAD
MISMATCHED = dict(mj.make_plant("mismatched").dispersion)


def _engine(lines: str):
    return _parse(HEAD + "[engine]\n" + lines + "\n")


# ------------------------------------------------------------------------------ the config


def test_plant_key_is_typed_resolved_and_recorded():
    cfg = _engine('plant = "mismatched"')
    assert cfg.engine.plant == ("mismatched",) and cfg.engine.dispersion == ()
    # the preset's dispersion is the fleet's: drawn per scenario like an explicit one
    assert dict(cfg.engine.dispersed) == MISMATCHED
    spec = sweep.resolve(cfg, {})
    assert spec.plant == ("mismatched",) and spec.make_plant().film_weight == 1.0
    grid = fsweep.make_grid(cfg.faults, cfg.schedules, cfg.seeds, spec, cfg.engine)
    assert sorted(grid.engine) == sorted(MISMATCHED)
    rec = cfg.as_dict()["engine"]
    assert rec["plant"] == ["mismatched"] and rec["dispersion"] == MISMATCHED
    assert rec["pressure_form"] == "isothermal"
    # combined presets, spaces allowed; the adiabatic preset is the plant's manifold
    both = _engine('plant = "slow_ego, adiabatic"').engine
    assert both.plant == ("slow_ego", "adiabatic") and both.dispersed == ()
    assert both.options == mj.ModelOptions(pressure_form="adiabatic")
    assert both.as_dict()["pressure_form"] == "adiabatic"
    # the default: the nominal plant, the same spec as an explicit "nominal"
    assert _engine('plant = "nominal"').engine == _engine("").engine == EngineSpec()
    assert EngineSpec().plant == ("nominal",) and fsweep.SweepSpec().plant == ("nominal",)
    assert _engine("").as_dict()["engine"]["plant"] == ["nominal"]
    assert EngineSpec(plant="slow_ego,drift").plant == ("slow_ego", "drift")


@pytest.mark.parametrize("line, match", [
    ('plant = "mismatch"', r"\[engine\]\.plant: unknown preset 'mismatch'; did you mean "
                           r"'mismatched'\? \(allowed: nominal, fuel_film_map"),
    ('plant = "slow_ego,fuel_flim_map"', r"unknown preset 'fuel_flim_map'; did you mean "
                                         r"'fuel_film_map'\?"),
    ('plant = "wobbly"', r"unknown preset 'wobbly' \(allowed: nominal"),
    ('plant = ""', r"unknown preset ''"),
    ('plant = ["mismatched"]', r"plant must be a string of preset names"),
    ('plnat = "mismatched"', r"unknown key 'plnat'; did you mean 'plant'\?"),
    ('plant = "mismatched"\ndispersion = { V_i = 0.05 }',
     r"plant = 'mismatched' disperses the engines itself.*dispersion is given too"),
    ('plant = "adiabatic"\npressure_form = "isothermal"',
     r"plant = 'adiabatic' runs the adiabatic manifold"),
])
def test_plant_errors_are_named(line, match):
    with pytest.raises(sweep.SweepConfigError, match=match) as e:
        _engine(line)
    assert isinstance(e.value, sweep.EngineConfigError | sweep.UnknownKeyError)


def test_library_checks_the_plant():
    with pytest.raises(ValueError, match=r"EngineSpec\.plant: unknown preset 'slow_eg'; "
                                         r"did you mean 'slow_ego'\?"):
        EngineSpec(plant="slow_eg")
    with pytest.raises(ValueError, match="disperses the parameters itself"):
        EngineSpec(plant=("dispersion",), dispersion=(("V_i", 0.01),))
    with pytest.raises(ValueError, match="did you mean 'coloured_noise'"):
        fsweep.SweepSpec(plant=("colored_noise",))
    cfg = _engine('plant = "mismatched"')
    spec = sweep.resolve(cfg, {})
    with pytest.raises(ValueError, match="must be the engine's"):  # spec and engine differ
        fsweep.make_grid(cfg.faults, cfg.schedules, 1, dataclasses.replace(
            spec, plant=("nominal",)), cfg.engine)
    with pytest.raises(ValueError, match="disperses the engines: give its `EngineSpec`"):
        fsweep.make_grid(cfg.faults, cfg.schedules, 1, spec)


def test_resume_refuses_another_plant(tmp_path):
    def store(cfg, resume):
        return ChunkStore(tmp_path, fingerprint=_run.fingerprint(cfg, "d"),
                          config=cfg.as_dict(), detector_sha256="d", chunk=4, n_chunks=2,
                          n_scenarios=6, resume=resume)

    a = _engine('plant = "slow_ego"')
    store(a, False).write(0, fsweep.empty_results(sweep.resolve(a, {}), 4))
    assert store(a, True).missing() == [1]
    with pytest.raises(ResumeMismatchError, match=r"changed: engine\.plant"):
        store(_engine('plant = "slow_ego,coloured_noise"'), True)
    assert _run.fingerprint(a, "d") != _run.fingerprint(_engine(""), "d")


# ------------------------------------------------------------------------------ sweeps


@pytest.fixture(scope="module")
def plant_runs(tiny, tmp_path_factory):
    """The tiny sweep on the mismatched plant, and with an explicit nominal plant."""
    base = tmp_path_factory.mktemp("plant")
    text = config_text(tiny["det_dir"])
    out = {}
    for name, extra in (("mismatched", 'plant = "mismatched"'), ("nominal",
                                                                 'plant = "nominal"')):
        path = base / f"{name}.toml"
        path.write_text(text + "\n[engine]\n" + extra + "\n")
        out[name] = (base / name, sweep.main(path, base / name, verbose=False))
    return out


def _params(row) -> mj.EngineParams:
    """The row's engine from its `param_<name>` (scalar) and `param_<name>_<i>` (vector,
    in component order) columns."""
    vals: dict = {}
    for col, v in row.items():
        if col.startswith("param_"):
            name = col[len("param_"):]
            if name in mj.PARAM_NAMES:
                vals[name] = float(v)
            else:
                vals.setdefault(name.rpartition("_")[0], []).append(float(v))
    return mj.EngineParams(**vals)


@pytest.mark.slow
def test_mismatched_rows_are_single_runs_on_that_plant(tiny, plant_runs):
    """Rows of the sweep on `plant = "mismatched"` re-run alone: `run_scenario` on the
    row's engine (its `param_` columns) and the mismatched plant, diagnosed by the tiny
    detector; FAR and peak score are the row's, and differ from the model's run of the
    same engine (the plant reaches the rollout)."""
    out, summary = plant_runs["mismatched"]
    table = rows(out / "scenarios.csv")
    assert sorted(c for c in table[0] if c.startswith("param_"))[:2] == ["param_I_ac",
                                                                        "param_V_i"]
    assert summary["config"]["engine"]["plant"] == ["mismatched"]
    assert summary["fleet"]["engine"]["dispersion"] == MISMATCHED
    det, controller = tiny["det"], tiny["controller"]
    plant = mj.make_plant("mismatched")
    sched = dict(low_deg=20.0, high_deg=60.0, hold_min_samples=10, hold_max_samples=40)

    def one(params, key, faults, on_plant):
        traj = run_scenario(params, controller, key, faults, 5e-5, 0.002, n_samples=N, dt=DT,
                            schedule=sched, plant=plant if on_plant else None)
        return traj, fdi.diagnose(det, fdi.inputs_of(traj), traj.y_meas)

    run = jax.jit(one, static_argnums=3)
    checked, differs = 0, 0
    for row in table:
        if row["status"] != "ok" or row["scenario"] not in ("0", "1", "2", "6", "8"):
            continue
        k_on = round(float(row["onset_s"]) / DT)
        k_off = k_on + round(float(row["duration_s"]) / DT)
        faults = mj.make_faults({row["fault"]: (float(row["magnitude"]), (k_on - 0.5) * DT,
                                                (k_off - 0.5) * DT)})
        key = jax.random.fold_in(jax.random.key(7), int(row["seed"]))
        got = []
        for on_plant in (True, False):
            traj, d = run(_params(row), key, faults, on_plant)
            s = fdi.summarise_scenario(np.asarray(d.alarm), np.asarray(traj.label), dt=DT,
                                       warmup=WARMUP, grace=GRACE,
                                       decision=np.asarray(d.decision))
            score = fdi.consecutive_score(d.filtered, det.thresholds.lower,
                                          det.thresholds.upper, det.n_consecutive)
            peak = np.max(np.asarray(score)[max(k_on, WARMUP):min(k_off + GRACE, N)])
            got.append((s["detection"]["false_alarm_rate"], peak))
        np.testing.assert_allclose(num(row["far"]), got[0][0], rtol=1e-12)
        np.testing.assert_allclose(num(row["peak_score"]), got[0][1], rtol=1e-9)
        differs += not np.isclose(got[0][1], got[1][1], rtol=1e-6)
        checked += 1
    assert checked >= 3 and differs >= 1, (checked, differs)


@pytest.mark.slow
def test_nominal_plant_is_the_sweep_without_the_key(single_run, plant_runs):
    """`plant = "nominal"`: the rows of the sweep without an `[engine]` table, byte for
    byte, and its summary but for the recorded engine."""
    (plain, sp), (nom, sn) = single_run, plant_runs["nominal"]
    assert (nom / "scenarios.csv").read_bytes() == (plain / "scenarios.csv").read_bytes()
    assert sn["config"]["engine"]["plant"] == ["nominal"] and "engine" not in sp["config"]
    drop = {"timings", "detector", "config_file", "fingerprint", "num_processes", "fleet"}
    strip = lambda s: {k: (v if k != "config" else {c: x for c, x in v.items()
                                                    if c != "engine"})
                       for k, v in s.items() if k not in drop}
    assert json.dumps(strip(sp), sort_keys=True) == json.dumps(strip(sn), sort_keys=True)
    mis = rows(plant_runs["mismatched"][0] / "scenarios.csv")
    assert [r["peak_score"] for r in mis] != [r["peak_score"] for r in
                                             rows(plain / "scenarios.csv")]


@pytest.mark.slow
def test_vmap_rollout_runs_the_same_plant():
    """The `"vmap"` rollout (`run_scenario` per scenario) and the batched one run the same
    plant variant (slow EGO, coloured noise, the fuel-film map) on the same engines; the
    nominal plant's measurements differ."""
    cfg = _parse(HEAD.replace("samples = 300", "samples = 120")
                 .replace("warmup_samples = 30", "warmup_samples = 10")
                 .replace("onsets_s = [10.0]", "onsets_s = [5.0]")
                 + '[engine]\nplant = "mismatched"\n')
    base = sweep.resolve(cfg, {})
    grid = fsweep.make_grid(cfg.faults, cfg.schedules, cfg.seeds, base, cfg.engine)
    chunk, _ = fsweep.pad_chunk(grid, 0, 4)
    params = mj.EngineParams()
    controller = mj.default_controller(params)
    out = {}
    for name, spec in (("batched", base), ("vmap", dataclasses.replace(base, rollout="vmap")),
                       ("model", dataclasses.replace(base, plant=("nominal",)))):
        out[name] = np.asarray(jax.jit(lambda c, spec=spec: fsweep.simulate_chunk(
            params, controller, c, spec).y_meas)(chunk))
    np.testing.assert_allclose(out["vmap"], out["batched"], rtol=1e-9)
    assert not np.allclose(out["model"], out["batched"], rtol=1e-4)
