"""`mvem-fdi robustness`: the detector trained on the nominal engine, on engines that are not
the model (fleets of increasing parameter dispersion and plants of another structure), with
and without online adaptation (`fdi.diagnose_adaptive`).

For each group of engines it reports, for the `nominal` detector (as trained) and the
`adapted` one (the same detector with the output-layer correction fitted online, frozen
while an alarm is up): `far_fault_free` (per-sample FAR of whole fault-free runs after the
commissioning window), `detection_probability` (fraction of the paper's Table 4 faults, at
the paper's magnitudes, detected in their 50-sample window), `fia` (the mean per-sequence
fraction of isolated faulty samples, docs/scoring.md) and `mean_delay_s` (mean delay of the
detected faults). A ramp fault (each of the six kinds growing linearly from 0 to its paper
magnitude over 60 s) is run on the most dispersed fleet and on the nominal engine.

`--plant` runs every group on a plant variant (`mvem_jax.make_plant`: e.g. Hendricks'
fuel-film map, a slow EGO sensor, coloured noise) on top of its engines; a preset's
parameter dispersion is not drawn (the fleets of `levels` are the study's dispersion).

Every evaluation run uses keys derived from `jax.random.fold_in` of the seed with tags no
training step used (the detector was trained, and its bands chosen, on integer seeds of
`reproduce`'s plan); the JSON's `config.data_roles` says which data chose what.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import equinox as eqx
import jax
import numpy as np
from tqdm.auto import tqdm

import fdi
import mvem_jax as mj

from ._argtypes import SEED, plant_presets

DISPERSION_LEVELS = (0.0, 0.01, 0.02, 0.05, 0.10)
# Relative std of each dispersed parameter at a level = the level. Engine-to-engine
# differences of a production engine: manifold volume V_i, throttle flow coefficient m_at1
# (throttle-body tolerance), volumetric-efficiency slope s_i, inertia I_ac (engine + load),
# friction coefficients and the fuel-film time constant tau_f.
DISPERSED = ("V_i", "m_at1", "s_i", "I_ac", "friction", "tau_f")
MISMATCHES = {"adiabatic": {"pressure_form": "adiabatic"}, "delay_none": {"delay_mode": "none"}}
_TAG_FLEET, _TAG_EVAL, _TAG_MISMATCH, _TAG_RAMP = 7_000_001, 7_000_002, 7_000_003, 7_000_004


@dataclasses.dataclass(frozen=True)
class Config:
    """Every choice of the study (written into robustness.json)."""
    n_engines: int = 48  # engines per group (each: one Table 4 sequence + one fault-free run)
    dt: float = 0.1  # s
    noise: float = 0.002  # relative sensor-noise std (as the detector's training data)
    learn: int = 300  # commissioning samples (30 s): adaptation on, no alarm, not scored
    forgetting: float = 0.999  # RLS forgetting factor of the adaptation
    hold_off: int = 50  # samples the adaptation stays frozen after an alarm clears
    p0: float = 10.0  # initial RLS covariance scale
    features: str = "output_layer"
    ramp_s: float = 60.0  # rise time of the ramp faults
    ramp_onset: int = 600  # first faulty sample of the ramp runs
    n_ramp_engines: int = 16  # engines per ramp fault kind
    grace: int = 50  # fault-free samples after each fault not scored as false alarms

    @property
    def n_samples(self) -> int:
        return 2070 + self.learn  # the Table 4 sequence after the commissioning window

    @classmethod
    def quick(cls) -> Config:
        return cls(n_engines=12, n_ramp_engines=4)


def _simulate(P_batch, ctrl, keys, faults, cfg: Config, options, plant):
    """The closed-loop batch kernel over engines, keys and fault sets (one scenario each):
    RAS throttle, no PRBS on the fuel, on `plant` (None: the model)."""
    b = keys.shape[0]
    batch = fdi.ScenarioBatch(keys, faults, np.zeros(b), np.full(b, cfg.noise))
    tr = fdi.run_scenarios_batched(P_batch, ctrl, batch, n_samples=cfg.n_samples, dt=cfg.dt,
                                   noise=cfg.noise, options=options, plant=plant)
    ok = np.asarray(tr.ok)
    if not ok.all():
        raise RuntimeError(f"closed-loop simulation failed for {int((~ok).sum())} of "
                           f"{ok.size} scenarios")
    return tr


def _table4(cfg: Config, dtype=None):
    shift = cfg.learn
    return mj.make_faults({name: (mj.PAPER_MAGNITUDES[name], (k + shift - 0.5) * cfg.dt,
                                  (k + shift + fdi.TABLE4_WINDOW - 0.5) * cfg.dt)
                           for name, k in fdi.TABLE4_ONSETS}, dtype=dtype)


def _ramp(name: str, cfg: Config):
    return mj.make_faults({name: (mj.PAPER_MAGNITUDES[name], (cfg.ramp_onset - 0.5) * cfg.dt,
                                  np.inf, cfg.ramp_s)})


def _detectors(det, cfg: Config):
    ad = fdi.Adaptation(cfg.forgetting, cfg.hold_off, cfg.learn, cfg.p0, cfg.features)
    nominal = eqx.filter_jit(jax.vmap(lambda u, y: (lambda d: (d.alarm, d.decision))(
        fdi.diagnose(det, u, y))))
    adapted = eqx.filter_jit(jax.vmap(lambda u, y: (lambda d: (d.alarm, d.decision))(
        fdi.diagnose_adaptive(det, ad, u, y))))
    return {"nominal": nominal, "adapted": adapted}


def _group(det_fns, P_batch, ctrl, key, cfg: Config, options, plant) -> dict:
    """One group of engines: a Table 4 sequence and a fault-free run per engine."""
    n = cfg.n_engines
    faults = fdi.stack_faults([_table4(cfg)] * n + [mj.no_faults()] * n)
    P2 = jax.tree.map(lambda x: np.concatenate([x, x]), P_batch)
    tr = _simulate(P2, ctrl, jax.random.split(key, 2 * n), faults, cfg, options, plant)
    U, Y, labels = fdi.inputs_of(tr), tr.y_meas, np.asarray(tr.label)
    out = {}
    for name, fn in det_fns.items():
        a, d = fn(U, Y)
        out[name] = fdi.score_group(a, d, labels, n, dt=cfg.dt, warmup=cfg.learn,
                                    grace=cfg.grace)
    return out


def _ramp_group(det_fns, P_batch, ctrl, key, cfg: Config, plant) -> dict:
    m = cfg.n_ramp_engines
    names = list(mj.FAULT_NAMES)
    faults = fdi.stack_faults([_ramp(nm, cfg) for nm in names for _ in range(m)])
    P = jax.tree.map(lambda x: np.concatenate([np.asarray(x)[:m]] * len(names)), P_batch)
    tr = _simulate(P, ctrl, jax.random.split(key, m * len(names)), faults, cfg,
                   _options({}), plant)
    U, Y = fdi.inputs_of(tr), tr.y_meas
    return {dname: fdi.score_ramps(fn(U, Y)[0], names, onset=cfg.ramp_onset, warmup=cfg.learn,
                                   dt=cfg.dt, ramp_s=cfg.ramp_s, magnitudes=mj.PAPER_MAGNITUDES)
            for dname, fn in det_fns.items()}


def _options(kw):
    return mj.ModelOptions(**kw)


def _plant(presets: str):
    """The plant of every group and its record: `(Plant or None, JSON block)`; the
    nominal plant is None (the model's code), a preset's dispersion is dropped."""
    plant = mj.make_plant(presets)  # a ValueError names an unknown preset
    names = [n.strip() for n in presets.split(",")]
    info = {"presets": names, "fields": plant.describe(),
            "dispersion": "not drawn: the engines are the fleets of each group"
                          if plant.dispersion else "none"}
    run = dataclasses.replace(plant, dispersion=())
    off = all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(run),
                                                   jax.tree.leaves(mj.Plant())))
    return (None if off else run), info


def _figure(out: Path, result: dict) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    levels = result["levels"]
    x = [100 * lv["dispersion"] for lv in levels]
    metrics = (("far_fault_free", "fault-free FAR", True), ("detection_probability",
               "detection probability", False), ("fia", "FIA", False),
               ("mean_delay_s", "mean delay [s]", False))
    fig, axes = plt.subplots(1, 4, figsize=(15, 3.6))
    for ax, (key, label, log) in zip(axes, metrics):
        for det, style in (("nominal", "o-"), ("adapted", "s--")):
            y = [np.nan if lv[det][key] is None else lv[det][key] for lv in levels]
            if log:
                y = [max(v, 1e-5) for v in y]
            ax.plot(x, y, style, label=det)
        if log:
            ax.set_yscale("log")
        ax.set_xlabel("parameter dispersion [% rel. std]")
        ax.set_title(label)
        ax.grid(alpha=0.3)
    axes[0].legend()
    presets = ",".join(result["config"]["plant"]["presets"])
    on = "" if presets == "nominal" else f" on the plant {presets}"
    fig.suptitle(f"Detector trained on the nominal engine, on fleets of engines{on} "
                 "(FAR floored at 1e-5 on the log axis)")
    fig.tight_layout()
    mj.save_figure(fig, out / "robustness.png")
    return "robustness.png"


def _done_when(result: dict) -> dict:
    top = result["levels"][-1]
    nom, ad = top["nominal"], top["adapted"]
    ramp = result["ramp"]["largest_dispersion"]["adapted"]
    checks = {"far_lower_at_largest_dispersion": ad["far_fault_free"] < nom["far_fault_free"],
              "detection_within_0.05_of_nominal":
                  ad["detection_probability"] >= nom["detection_probability"] - 0.05,
              "ramp_detected": ramp["detection_probability"] == 1.0}
    return {**{k: bool(v) for k, v in checks.items()}, "all": bool(all(checks.values()))}


def main(*, quick: bool = False, seed: int = 0, out_dir="results/robustness",
         detector_dir=None, config: Config | None = None, controller: str = "paper",
         plant: str = "nominal", verbose: bool = True) -> dict:
    """Run the study; write `out_dir/robustness.json` and `out_dir/robustness.png`.

    `detector_dir`: load the detector saved there (`fdi.save_detector`) instead of training
    the nominal one with `reproduce`'s `train` (quick settings with `quick`).
    `controller`: the ECU's PID on every engine (`mvem_jax.CONTROLLERS`), also the one the
    nominal detector is trained under.
    `plant`: preset names (`mvem_jax.make_plant`, comma-separated) of the plant every group
    runs on (module docstring; recorded in `config.plant`).

    **Returns:** the result dict (also written to `robustness.json`)."""
    jax.config.update("jax_enable_x64", True)

    out = mj.output_dir(out_dir)
    run_plant, plant_info = _plant(plant)  # before any work: a bad name fails now
    cfg = config or (Config.quick() if quick else Config())
    t0 = time.perf_counter()
    rcfg = dataclasses.replace(fdi.TrainConfig.quick() if quick else fdi.TrainConfig(),
                               controller=controller)
    if detector_dir is None:
        if verbose:
            print("training the nominal detector (fdi.train_detector, "
                  f"{'quick' if quick else 'full'} settings) ...", flush=True)
        det = fdi.train_detector(rcfg, seed).detector
        det_info = {"source": "trained by fdi.train_detector", "reproduce_quick": bool(quick),
                    "seed": int(seed), "data_roles": fdi.data_roles(rcfg, seed, 0)}
    else:
        det, meta = fdi.load_detector(detector_dir)
        det_info = {"source": f"loaded from {detector_dir}", "meta": meta}
    t_train = time.perf_counter() - t0
    P0 = mj.EngineParams()
    table0 = mj.calibrate_feedforward(P0)
    ctrl = mj.Controller(table0, mj.controller_gains(controller, P0, table0))
    fns = _detectors(det, cfg)
    root = jax.random.key(fdi.seed_roles(seed, "robustness")["robustness"][0])
    k_fleet = jax.random.fold_in(root, _TAG_FLEET)
    n = cfg.n_engines
    steps = [("level", lv) for lv in DISPERSION_LEVELS] + [("mismatch", m) for m in MISMATCHES]
    steps += [("ramp", DISPERSION_LEVELS[-1]), ("ramp", 0.0)]
    levels, mismatch, ramp = [], {}, {}
    with tqdm(steps, desc="robustness", unit="group", disable=not verbose) as bar:
        for i, (kind, what) in enumerate(bar):
            bar.set_postfix_str(f"{kind} {what}")
            if kind == "level":
                # the same N(0, 1) draws at every level (one key): the curve's steps are the
                # dispersion's, not another fleet's
                P = mj.sample_fleet(k_fleet, n, {p: what for p in DISPERSED})
                key = jax.random.fold_in(jax.random.fold_in(root, _TAG_EVAL), i)
                levels.append({"dispersion": what, **_group(fns, P, ctrl, key, cfg,
                                                            _options({}), run_plant)})
            elif kind == "mismatch":
                P = mj.sample_fleet(k_fleet, n, {})
                key = jax.random.fold_in(jax.random.fold_in(root, _TAG_MISMATCH), i)
                mismatch[what] = dict(_group(fns, P, ctrl, key, cfg,
                                             _options(MISMATCHES[what]), run_plant),
                                      options=MISMATCHES[what])
            else:
                P = mj.sample_fleet(k_fleet, max(n, cfg.n_ramp_engines),
                                 {p: what for p in DISPERSED})
                key = jax.random.fold_in(jax.random.fold_in(root, _TAG_RAMP), i)
                name = "largest_dispersion" if what > 0 else "nominal_engine"
                ramp[name] = dict(_ramp_group(fns, P, ctrl, key, cfg, run_plant),
                                  dispersion=what)
    ramp["protocol"] = (f"each fault kind alone, growing linearly from 0 at sample "
                        f"{cfg.ramp_onset} to its paper magnitude over {cfg.ramp_s:g} s "
                        "(FaultSet.ramp_s), then permanent; detected = any alarm after the "
                        f"onset; delay from the onset; {cfg.n_ramp_engines} engines per kind")
    result = {
        "version": mj.__version__,
        "levels": levels,
        "mismatch": mismatch,
        "ramp": ramp,
        "config": {
            **dataclasses.asdict(cfg), "n_samples": cfg.n_samples, "quick": bool(quick),
            "seed": int(seed), "dispersion_levels": list(DISPERSION_LEVELS),
            "dispersed_parameters": list(DISPERSED),
            "dispersion_rule": "each dispersed parameter (every element of a vector one) "
                               "= nominal x (1 + level x N(0, 1)), independent draws; the "
                               "same draws at every level",
            "faults": "paper magnitudes (mvem_jax.PAPER_MAGNITUDES) in the Table 4 windows "
                      f"(50 samples), every onset moved by the {cfg.learn}-sample "
                      "commissioning window",
            "controller": f"{controller}: the nominal engine's feed-forward table and the "
                          f"{controller} PID (mvem_jax.controller_gains) on every engine "
                          "(the ECU is calibrated and tuned once, for the nominal engine)",
            "scoring": f"both detectors scored after the first {cfg.learn} samples "
                       f"(commissioning); grace {cfg.grace} samples after each fault; "
                       "far_fault_free on the fault-free runs, detection_probability, fia "
                       "and mean_delay_s on the Table 4 sequences (fdi.summarise_scenario)",
            "plant": plant_info,
            "detector": det_info,
            "data_roles": {
                "detector (model, bands, classifier)": "fdi.train_detector's seeds "
                                                       "(see detector.data_roles)",
                "adaptation settings (forgetting, features, hold-off)":
                    "chosen on development fleets of other keys (docs/howto/robustness.md)",
                "fleet draws": f"jax.random.fold_in(key({seed}), {_TAG_FLEET})",
                "evaluation runs (throttle, noise)": f"fold_in(fold_in(key({seed}), "
                    f"{_TAG_EVAL} | {_TAG_MISMATCH} | {_TAG_RAMP}), group index)",
                "note": "no choice was made on the evaluation runs",
            },
        },
        "timings_s": {"detector": t_train, "total": None},
    }
    result["done_when"] = _done_when(result)
    result["figure"] = _figure(out, result)
    result["timings_s"]["total"] = time.perf_counter() - t0
    mj.write_json(out / "robustness.json", result)
    if verbose:
        for lv in levels:
            print(f"dispersion {lv['dispersion']:5.2f}: " + "; ".join(
                f"{d} FAR {lv[d]['far_fault_free']:.2e} Pd {lv[d]['detection_probability']:.3f}"
                f" FIA {lv[d]['fia'] if lv[d]['fia'] is None else round(lv[d]['fia'], 3)}"
                for d in ("nominal", "adapted")))
        for m, v in mismatch.items():
            print(f"{m}: " + "; ".join(
                f"{d} FAR {v[d]['far_fault_free']:.2e} Pd {v[d]['detection_probability']:.3f}"
                for d in ("nominal", "adapted")))
        r = ramp["largest_dispersion"]["adapted"]
        print(f"ramp ({cfg.ramp_s:g} s) at dispersion {DISPERSION_LEVELS[-1]}: adapted "
              f"detection {r['detection_probability']:.3f}, mean delay {r['mean_delay_s']} s")
        print(f"done when: {result['done_when']}; {result['timings_s']['total']:.0f} s; wrote "
              f"{out / 'robustness.json'}")
    return result


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register `mvem-fdi robustness` on an argparse subparsers object."""
    p = subparsers.add_parser(
        "robustness", help="the nominal detector on fleets and mismatched plants, nominal "
                           "and online-adapted",
        description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="output folder (robustness.json, .png)")
    p.add_argument("--quick", action="store_true", help="small fleets (a few minutes)")
    p.add_argument("--seed", type=SEED, default=0, help="training and evaluation seed")
    p.add_argument("--detector", default=None,
                   help="folder of a saved detector (fdi.save_detector) instead of training")
    p.add_argument("--pid", choices=mj.CONTROLLERS, default="paper",
                   help="the ECU's PID on every engine (and the one the nominal detector is "
                        "trained under): the paper's eq. 11 or the SIMC-tuned PI")
    p.add_argument("--plant", type=plant_presets, default="nominal", metavar="NAME[,NAME...]",
                   help="run every group on this plant variant, presets combined with "
                        f"commas: {', '.join(mj.PLANT_NAMES)} (a preset's dispersion is not "
                        "drawn: the fleets are the study's dispersion)")
    p.set_defaults(func=cmd_robustness)
    return p


def cmd_robustness(args) -> int:
    main(quick=args.quick, seed=args.seed, out_dir=args.out, detector_dir=args.detector,
         controller=args.pid, plant=args.plant)
    return 0
