"""Training for `mvem-fdi reproduce` (and the commands that train as it does: `sweep`,
`design`, the robustness study): the configuration, the data plans and their seeds, the
closed-loop data on the batched kernel, the RBF model, the bands and the classifier.

`train(cfg, seed)` returns a `Trained` (the detector, its data and every choice's
record); `reproduce.main` scores it on the seeds no choice was made on.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from ._reproduce_model import fit_model

OUTPUTS = ("speed", "pressure", "temperature", "afr")
# Magnitude factors (on Table 3's) of the classifier's training runs: both signs, never the
# factors it is evaluated on (1/2, 1, 3/2, -1, 3). The leak only grows air (no negative leak).
TRAIN_FACTORS = (-2.5, -1.25, -0.75, -0.35, 0.35, 0.75, 1.25, 2.5)
UNSEEN = {"half": 0.5, "paper": 1.0, "x1.5": 1.5, "flipped": -1.0, "large": 3.0}
UNSEEN_SHIFT = 75  # samples added to every Table 4 onset in the unseen sequences


@dataclasses.dataclass(frozen=True)
class Config:
    """Every choice of the pipeline (written into metrics.json)."""

    n_samples: int = 2070  # per long data set (the paper's 2070)
    dt: float = 0.1  # s
    noise: float = 0.002  # relative sensor-noise std
    prbs_amplitude: float = 5e-5  # kg/s on the fuel of the modelling data (paper section 1)
    hidden: int = 15  # model RBF units (paper: 15)
    model_candidates: tuple[tuple[str, float], ...] = (
        ("paper_text", 5.0), ("paper_text", 3.0), ("paper_text", 8.0),
        ("i12_o12", 3.0))  # (lags, width factor); i12_o12 x5, x8 diverge in the free run
    linear: bool = True  # a linear tail y = Wφ + A·x + b (experiments/rbf_model.py: 3-5x
    #                      lower free-run MAE at 15 units; False = the paper's pure RBF)
    rls_mu: float = 1.0  # model RLS forgetting factor (the paper's 0.98 is reported too)
    model_training: str = "gradient_free_run"  # or "rls" (the RLS candidate alone)
    free_run_start: tuple[str, float] = ("i12_o12", 3.0)  # the RLS candidate LM starts from
    free_run_horizons: tuple[int | None, ...] = (None,)  # fdi.fit_free_run schedule: one
    free_run_iterations: tuple[int, ...] = (50,)  # free run over the record, 50 LM steps
    free_run_l1_scale: float | None = None  # least squares (docs/howto/training.md)
    free_run_output_weights: tuple[float, ...] | None = None
    n_model_test: int = 3  # Table 5 test seeds (mean and worst reported)
    filter_mu: float = 0.9  # eq. 16 low-pass constant
    warmup: int = 50  # samples not scored at the start (filters and model settle)
    grace: int = 50  # fault-free samples after each fault not scored as false alarms
    n_consecutive: int = 3  # samples outside the band before an alarm
    band_rule: str = "conformal"  # or "quantile" (the older rule, always reported beside)
    target_far: float = 1e-3  # per-sample FAR the conformal bound is held to
    n_calibration: int = 1000  # fault-free calibration runs (>= (1 - t)/t = 999: then no
    # calibration score may exceed the scale, the bands are the calibration maximum). More
    # runs allow a design FAR up to about t - 1/n and narrower bands, but on tuning seeds 11
    # and 12 (not 0) 1200-2000 runs let single fault-free runs reach 5e-3-8e-3 (alarm bursts
    # of ~10 samples), 1000 kept every run <= 2e-3 with every fault isolated.
    n_holdout: int = 400  # fresh short fault-free runs that check the bound
    short_samples: int = 400  # length of calibration, hold-out and classifier runs
    quantile: float = 0.999  # band shape: quantile of fault-free filtered residuals...
    margin: float = 0.1  # ...plus this relative margin (Fault Diagnosis Toolbox habit)
    n_shape: int = 3  # fault-free long runs that set the band shape
    classifier_hidden: tuple[int, ...] = (50, 150, 250)  # candidates (the paper's; it chose 250)
    classifier_features: tuple[str, ...] = ("raw", "direction")  # multi-magnitude variants
    classifier_onset: int = 100  # sample at which each classifier run's fault starts
    classifier_no_fault_runs: int = 4
    isolation_threshold: float = 0.1  # paper
    extra_seeds: int = 20  # fresh realisations of the Table 4 sequence (robustness block)
    unseen_seeds: int = 3  # realisations per unseen-magnitude kind
    kmeans_restarts: int = 4
    compare_paper_settings: bool = True  # also fit μ = 0.98 and the 16-input reading

    @property
    def spec(self) -> str:
        """The first model candidate's lags (for experiments that fit one model)."""
        return self.model_candidates[0][0]

    @property
    def width_scale(self) -> float:
        """The first model candidate's width factor."""
        return self.model_candidates[0][1]

    @classmethod
    def quick(cls) -> Config:
        return cls(classifier_hidden=(50,), extra_seeds=4, unseen_seeds=1, kmeans_restarts=2,
                   model_candidates=(("paper_text", 5.0),), n_holdout=200,
                   classifier_features=("direction",), compare_paper_settings=False)


class Stages:
    """A progress display: one line per stage with its wall time."""

    def __init__(self, names, verbose=True):
        self.names, self.verbose, self.times, self._t = list(names), verbose, {}, None
        self._i = 0

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def start(self, name):
        self._i += 1
        self._name, self._t = name, time.perf_counter()
        if self.verbose:
            print(f"[{self._i}/{len(self.names)}] {name} ...", end="", flush=True)

    def done(self, note=""):
        dt = time.perf_counter() - self._t
        self.times[self._name] = dt
        if self.verbose:
            print(f" {dt:5.1f} s{('  ' + note) if note else ''}", flush=True)


STAGES = ("calibrate feed-forward table", "simulate closed-loop data (batched kernel)",
          "train independent RBF model (RLS, then LM through the free run)",
          "residuals of every run",
          "bands from fault-free data (conformal)", "train fault classifiers",
          "detect and isolate test sequences", "score (docs/scoring.md)", "figures and report")


def _check_out_dir(out_dir) -> Path:
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValueError(f"--out {str(out)!r}: cannot create the output directory ({e})") from None
    if not out.is_dir():
        raise ValueError(f"--out {str(out)!r} is not a directory")
    probe = out / ".write-test"
    try:
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise ValueError(f"--out {str(out)!r}: the output directory is not writable "
                         f"({e})") from None
    return out


class Trained:
    """What `train` builds (attributes as named in the pipeline)."""

    def __init__(self, **kw):
        self.__dict__.update(kw)


def _plans(cfg: Config, seed: int, n_test: int):
    """The scenarios of the two batches: (role, seed, faults, prbs amplitude), every seed
    from its role's range in the seed registry (`fdi.seed_roles(seed)`)."""
    import fdi
    import mvem_jax as mj

    sr = fdi.seed_roles(seed)
    healthy = mj.no_faults()
    long_plan = [("train", sr["model_training"][0], healthy, cfg.prbs_amplitude),
                 ("val", sr["model_selection"][0], healthy, cfg.prbs_amplitude)]
    long_plan += [("test_model" + (f":{j}" if j else ""), sr["model_test"][j], healthy,
                   cfg.prbs_amplitude) for j in range(cfg.n_model_test)]
    long_plan += [(f"shape:{j}", sr["band_shape"][j], healthy, 0.0) for j in range(cfg.n_shape)]
    long_plan += [(f"test:{j}", sr["table4"][j], fdi.table4_faults(cfg.dt), 0.0)
                  for j in range(n_test)]
    long_plan += [(f"ff:{j}", sr["fault_free"][j], healthy, 0.0) for j in range(n_test)]
    for i, (kind, f) in enumerate(UNSEEN.items()):
        mags = {n: (m * f if (f > 0 or n != "air_leak") else m)
                for n, m in mj.PAPER_MAGNITUDES.items()}
        for j in range(cfg.unseen_seeds):
            long_plan.append((f"unseen:{kind}:{j}", sr["unseen"][10 * i + j],
                              fdi.table4_faults(cfg.dt, mags, onset_shift=UNSEEN_SHIFT), 0.0))
    short_plan = [(f"cal:{i}", sr["band_calibration"][i], healthy, 0.0)
                  for i in range(cfg.n_calibration)]
    short_plan += [(f"hold:{i}", sr["holdout"][i], healthy, 0.0)
                   for i in range(cfg.n_holdout)]
    for split, role in (("cls_train", "classifier_training"),
                        ("cls_val", "classifier_validation")):
        k = 0
        for j in range(cfg.classifier_no_fault_runs):
            short_plan.append((f"{split}:no_fault:0:{j}", sr[role][k], healthy, 0.0))
            k += 1
        for n in mj.FAULT_NAMES:
            for f in (*TRAIN_FACTORS, 1.0):
                if n == "air_leak" and f < 0:
                    continue
                short_plan.append((f"{split}:{n}:{f}:0", sr[role][k],
                                   fdi.single_fault(n, cfg.classifier_onset, cfg.dt,
                                                    mj.PAPER_MAGNITUDES[n] * f), 0.0))
                k += 1
    return long_plan, short_plan


def _simulate(P, ctrl, plan, n_samples, cfg):
    import jax

    import fdi

    batch = fdi.make_batch([p[1] for p in plan], [p[2] for p in plan], [p[3] for p in plan],
                           cfg.noise)
    trajs = fdi.run_scenarios_batched(P, ctrl, batch, n_samples=n_samples, dt=cfg.dt,
                                      noise=cfg.noise)
    jax.block_until_ready(trajs.y_meas)
    ok = np.asarray(trajs.ok)
    if not ok.all():
        bad = [plan[i][0] for i in np.flatnonzero(~ok)]
        raise RuntimeError(f"closed-loop simulation failed for scenarios {bad}")
    return trajs


def train(cfg: Config, seed: int = 0, stages: Stages | None = None, n_test: int = 0) -> Trained:
    """Stages 1-6 of the pipeline: the table, the data (plus `n_test` Table 4 sequences and
    as many fault-free runs in the same batch), the independent model (chosen on the
    validation seed, Table 5 on the test seed), the bands (shape from `n_shape` fault-free
    runs, scale by the conformal bound on `n_calibration` others) and the classifier
    (chosen on validation runs among the paper's fixed-magnitude one and the
    multi-magnitude ones).

    **Returns:** a `Trained` with `.detector` (an `fdi.Detector`) and everything behind it.
    """
    import jax
    import jax.numpy as jnp

    import fdi
    import mvem_jax as mj
    
    st = stages or Stages(STAGES, verbose=False)
    P = mj.EngineParams()
    sr = fdi.seed_roles(seed)

    st.start(STAGES[0])
    table = mj.calibrate_feedforward(P)
    ctrl = mj.Controller(table, mj.PAPER_GAINS)
    st.done()

    st.start(STAGES[1])
    long_plan, short_plan = _plans(cfg, seed, n_test)
    trajs = _simulate(P, ctrl, long_plan, cfg.n_samples, cfg)
    short = _simulate(P, ctrl, short_plan, cfg.short_samples, cfg)
    role = {p[0]: i for i, p in enumerate(long_plan)}
    srole = {p[0]: i for i, p in enumerate(short_plan)}
    U, Y, Yc = fdi.inputs_of(trajs), trajs.y_meas, trajs.y_true
    Us, Ys = fdi.inputs_of(short), short.y_meas
    labels, slabels = np.asarray(trajs.label), np.asarray(short.label)
    # start-up figures of the closed loop (staircase, steady and empty-film starts)
    stair = mj.staircase()
    y0 = mj.steady_state(P, stair[0], table(stair[0])).state
    y0s = jax.tree.map(lambda a, b: jnp.stack([a, b]), y0, eqx_tree_at_mff_zero(y0))
    cl = jax.vmap(lambda y: mj.simulate_closed_loop(P, ctrl, stair, y0=y))(y0s)
    st.done(f"{len(long_plan)} x {cfg.n_samples} + {len(short_plan)} x {cfg.short_samples} "
            "samples")

    st.start(STAGES[2])
    model, model_info = fit_model(cfg, U, Yc, Y, role, {p[0]: p[1] for p in long_plan},
                                  jax.random.key(sr["keys"][0]))
    st.done(f"{model_info['training']}, {model_info['spec']} x{model_info['width_scale']:g}: "
            f"MAE over {cfg.n_model_test} test seeds " + ", ".join(
                f"{k} {v:.4f}" if v is not None else f"{k} diverged"
                for k, v in model_info["mae_scaled"].items()))

    st.start(STAGES[3])
    det0 = fdi.Detector(model, fdi.Thresholds.symmetric(jnp.ones(4)), None, cfg.filter_mu,
                        cfg.isolation_threshold, cfg.n_consecutive)
    resid = eqx_filter_jit_vmap_diagnose()
    diag_all = resid(det0, U, Y)
    diag_s = resid(det0, Us, Ys)
    raw, filt = np.asarray(diag_all.raw), np.asarray(diag_all.filtered)
    raw_s, filt_s = np.asarray(diag_s.raw), np.asarray(diag_s.filtered)
    st.done()

    st.start(STAGES[4])
    W = cfg.warmup
    shape_idx = [role[f"shape:{j}"] for j in range(cfg.n_shape)]
    quantile_bands = fdi.thresholds_from_fault_free(filt[shape_idx, W:], quantile=cfg.quantile,
                                                    margin=cfg.margin)
    cal_idx = [srole[f"cal:{i}"] for i in range(cfg.n_calibration)]
    calib = fdi.conformal_bands(quantile_bands, filt_s[cal_idx], target=cfg.target_far,
                            n_consecutive=cfg.n_consecutive, warmup=W)
    if cfg.band_rule not in ("conformal", "quantile"):
        raise ValueError(f"band_rule must be 'conformal' or 'quantile', got {cfg.band_rule!r}")
    thresholds = calib.thresholds if cfg.band_rule == "conformal" else quantile_bands
    st.done(f"scale {calib.scale:.3f}, design FAR {calib.design_far:.2e}, bound "
            f"{calib.bound:.2e} <= target {cfg.target_far:g} ({calib.n_runs} runs)")

    st.start(STAGES[5])

    def cls_data(split, paper_only):
        x, y = [], []
        for r, i in srole.items():
            parts = r.split(":")
            if parts[0] != split or (paper_only and parts[1] != "no_fault"
                                     and float(parts[2]) != 1.0):
                continue
            if not paper_only and parts[1] != "no_fault" and float(parts[2]) == 1.0:
                continue  # the paper's magnitude stays unseen by the multi-magnitude ones
            x.append(raw_s[i, W:])
            y.append(slabels[i, W:])
        return np.concatenate(x), np.concatenate(y)

    k_cls = jax.random.key(sr["keys"][1])
    val_xy = cls_data("cls_val", False)
    classifiers, comparison = {}, {}
    for name, feats, paper_only in (("paper (fixed magnitude, raw)", "raw", True),
                                    *((f"multi-magnitude, {f}", f, False)
                                      for f in cfg.classifier_features)):
        clf, h, sc = fdi.select_hidden(cls_data("cls_train", paper_only), val_xy,
                                       cfg.classifier_hidden, key=k_cls,
                                       n_init=cfg.kmeans_restarts, features=feats)
        classifiers[name] = clf
        comparison[name] = {"features": feats, "hidden": h,
                            "validation_accuracy": {str(k): v for k, v in sc.items()},
                            "training": "Table 3 magnitudes only" if paper_only else
                                        "magnitude factors " + ", ".join(
                                            f"{f:+g}" for f in TRAIN_FACTORS)}
    chosen = max(comparison, key=lambda n: max(comparison[n]["validation_accuracy"].values()))
    clf = classifiers[chosen]
    st.done(f"chosen: {chosen}, hidden {comparison[chosen]['hidden']} (validation accuracy "
            + ", ".join(f"{n}: {max(c['validation_accuracy'].values()):.3f}"
                        for n, c in comparison.items()) + ")")
    detector = fdi.Detector(model, thresholds, clf, cfg.filter_mu, cfg.isolation_threshold,
                            cfg.n_consecutive)
    return Trained(params=P, table=table, controller=ctrl, plan=long_plan, role=role,
                   trajs=trajs, short_plan=short_plan, srole=srole, U=U, Y=Y, labels=labels,
                   cl=cl, model=model, model_info=model_info, thresholds=thresholds,
                   quantile_bands=quantile_bands, calibration=calib, classifier=clf,
                   classifiers=classifiers, classifier_comparison=comparison,
                   classifier_chosen=chosen, hidden_c=comparison[chosen]["hidden"],
                   scores=comparison[chosen]["validation_accuracy"], detector=detector,
                   raw=raw, filtered=filt, raw_short=raw_s, filtered_short=filt_s,
                   labels_short=slabels)


def eqx_filter_jit_vmap_diagnose():
    import equinox as eqx
    import jax

    import fdi

    return eqx.filter_jit(jax.vmap(fdi.diagnose, in_axes=(None, 0, 0)))


def _data_roles(cfg: Config, seed: int, n_test: int) -> dict:
    import fdi
    import mvem_jax as mj

    sr = fdi.seed_roles(seed)

    def seeds(role, n):
        r = sr[role]
        return f"seed {r[0]}" if n == 1 else f"seeds {r[0]}..{r[n - 1]}"

    n_cls = cfg.classifier_no_fault_runs + sum(
        1 for n in mj.FAULT_NAMES for f in (*TRAIN_FACTORS, 1.0) if not (n == "air_leak" and f < 0))
    return {
        "model training": seeds("model_training", 1) + " (noise-free outputs)",
        "model selection (lags, width factor, LM stopping point)": seeds("model_selection", 1),
        "Table 5 MAE (test)": seeds("model_test", cfg.n_model_test),
        "band shape (quantile rule)": seeds("band_shape", cfg.n_shape),
        "band scale (conformal calibration)": seeds("band_calibration", cfg.n_calibration),
        "bound check (hold-out)": seeds("holdout", cfg.n_holdout),
        "classifier training": seeds("classifier_training", n_cls),
        "classifier choice (variant, hidden units)": seeds("classifier_validation", n_cls),
        "Table 4 sequences (headline, robustness)": seeds("table4", max(n_test, 1)),
        "fault-free FAR": seeds("fault_free", max(n_test, 1)),
        "unseen magnitudes and onsets": f"seeds from {sr['unseen'][0]}",
        "fit keys (K-means, classifier)": seeds("keys", 2),
        "registry": f"fdi.seed_roles({int(seed)}): every role of every study and base seed "
                    "has its own range, shared with no other",
        "note": "no choice was made on the Table 5 test, Table 4, fault-free, hold-out or "
                "unseen seeds",
    }


def eqx_tree_at_mff_zero(y0):
    import equinox as eqx
    import jax.numpy as jnp

    return eqx.tree_at(lambda s: s.m_ff, y0, jnp.zeros_like(y0.m_ff))


def dataclasses_replace(module, **changes):
    import equinox as eqx

    names = list(changes)
    return eqx.tree_at(lambda m: [getattr(m, n) for n in names], module,
                       [changes[n] for n in names])
