"""`train_detector`: the detector of `mvem-fdi reproduce`, trained end to end, with every
choice's record and the data behind it."""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import mvem_jax as mj

from .._detection._detector import Detector, diagnose
from .._detection._thresholds import Thresholds
from .._scenarios import inputs_of
from .._seeds import seed_roles
from ._bands import fit_bands
from ._classify import fit_classifiers, fit_rejection
from ._config import TRAIN_STAGES, StageLog, TrainConfig
from ._model import fit_model
from ._plans import CHUNK_ROWS, calibration_plan, scenario_plans, simulate_plan


class TrainedDetector(eqx.Module):
    """A trained `fdi.Detector` with everything behind it.

    **Fields:**
    - `detector`: the `fdi.Detector` (model, bands, classifier, filter and alarm rule).
    - `config`, `seed`: the `TrainConfig` and the seed it was trained with.
    - `params`, `table`, `controller`: the engine, its feed-forward table and the ECU.
    - `model`, `model_info`: the independent model and its record (candidates, selection
      and test seeds, Table 5 MAEs).
    - `thresholds`, `quantile_bands`, `calibration`: the bands in use, the quantile-rule
      bands, and the conformal calibration (`fdi.BandCalibration`).
    - `classifier`, `classifiers`, `classifier_comparison`, `classifier_chosen`: the chosen
      classifier, every variant by name, their record, and the chosen variant's name.
    - `plan`, `role`, `trajs`, `labels`: the long runs (plan rows, index by role name, the
      batched trajectories, per-sample class labels); `short_plan`, `srole`,
      `labels_short`: the same for the short runs; `cal_plan`, `cal_role`: the same for
      the fault-free calibration and hold-out runs (`calibration_samples` long).
    - `U`, `Y`: the long runs' inputs `(B, N, 2)` and measured outputs `(B, N, 4)`.
    - `raw`, `filtered`, `raw_short`, `filtered_short`, `raw_cal`, `filtered_cal`: residuals
      and filtered residuals of every run under the trained model, `(B, N, 4)`.
    - `closed_loop`: the staircase start-up runs of the closed loop (steady and empty-film
      starts), a batched `mvem_jax.Trajectory` of two.
    - `rejection_threshold`: the fit below which an alarmed sample's isolation says
      `unknown` (`fdi.reject_unknown`), calibrated on the classifier-choice runs so that
      `config.unknown_share` of their alarmed faulty samples would.
    - `dropped_runs`: the classifier runs left out because their closed loop failed
      (the engine driven out of its envelope), by role name.
    """

    detector: Detector
    config: TrainConfig = eqx.field(static=True)
    seed: int = eqx.field(static=True)
    params: mj.EngineParams
    table: Any
    controller: Any
    model: Any
    model_info: dict
    thresholds: Thresholds
    quantile_bands: Thresholds
    calibration: Any
    classifier: Any
    classifiers: dict
    classifier_comparison: dict
    classifier_chosen: str = eqx.field(static=True)
    plan: list
    role: dict
    trajs: Any
    labels: np.ndarray
    short_plan: list
    srole: dict
    labels_short: np.ndarray
    cal_plan: list
    cal_role: dict
    U: Any
    Y: Any
    raw: np.ndarray
    filtered: np.ndarray
    raw_short: np.ndarray
    filtered_short: np.ndarray
    raw_cal: np.ndarray
    filtered_cal: np.ndarray
    closed_loop: Any
    rejection_threshold: float = eqx.field(static=True, default=float("nan"))
    dropped_runs: tuple[str, ...] = eqx.field(static=True, default=())

    @property
    def hidden_classifier(self) -> int:
        """Hidden units of the chosen classifier."""
        return self.classifier_comparison[self.classifier_chosen]["hidden"]

    @property
    def classifier_scores(self) -> dict:
        """Validation accuracy of the chosen classifier by hidden units."""
        return self.classifier_comparison[self.classifier_chosen]["validation_accuracy"]


def _without_film(y0):
    return eqx.tree_at(lambda s: s.m_ff, y0, jnp.zeros_like(y0.m_ff))


_residual_batch = eqx.filter_jit(jax.vmap(diagnose, in_axes=(None, 0, 0)))


def _simulate_io(P, ctrl, plan, n_samples, cfg):
    """Inputs and measured outputs of a plan's runs, simulated in chunks (NumPy)."""
    U, Y = [], []
    for i in range(0, len(plan), CHUNK_ROWS):
        t = simulate_plan(P, ctrl, plan[i:i + CHUNK_ROWS], n_samples, cfg)
        U.append(np.asarray(inputs_of(t)))
        Y.append(np.asarray(t.y_meas))
        del t
    return np.concatenate(U), np.concatenate(Y)


def _residuals_io(det, U, Y):
    """Raw and filtered residuals of records (R, N, ·), `CHUNK_ROWS` records per call (the
    last chunk padded with copies of its first record): one compile per record length."""
    raw, filt = [], []
    for i in range(0, U.shape[0], CHUNK_ROWS):
        u, y = (np.asarray(a[i:i + CHUNK_ROWS]) for a in (U, Y))
        n = u.shape[0]
        pad = [0] * (CHUNK_ROWS - n)
        d = _residual_batch(det, jnp.asarray(np.concatenate([u, u[pad]])),
                            jnp.asarray(np.concatenate([y, y[pad]])))
        raw.append(np.asarray(d.raw)[:n])
        filt.append(np.asarray(d.filtered)[:n])
    return np.concatenate(raw), np.concatenate(filt)


def train_detector(cfg: TrainConfig | None = None, seed: int = 0, *,
                   progress: StageLog | None = None, n_test: int = 0) -> TrainedDetector:
    """Train the detector of `mvem-fdi reproduce`.

    Stages: the feed-forward table; the closed-loop data on the batched kernel (plus
    `n_test` Table 4 sequences, as many fault-free runs and the unseen-magnitude sequences,
    simulated in the same batch for the caller's evaluation); the independent model (chosen
    on the validation seed, then Levenberg–Marquardt through the free run, Table 5 over
    `n_model_test` test seeds); the bands (shape from `n_shape`
    fault-free runs, scale by the conformal bound on `n_calibration` others); the
    classifier (chosen on validation runs among the paper's fixed-magnitude one and the
    multi-magnitude ones).

    **Arguments:**
    - `cfg`: the `TrainConfig` (default: `TrainConfig()`).
    - `seed`: the base seed, an integer in [0, 2048); every data role's seeds are its
      ranges of the seed registry (`fdi.seed_roles(seed)`).
    - `progress`: a `StageLog` to report the stages to (default: silent).
    - `n_test`: evaluation sequences to simulate beside the training data (>= 0).

    **Returns:** a `TrainedDetector`; `.detector` is the `fdi.Detector`.
    """
    cfg = TrainConfig() if cfg is None else cfg
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if isinstance(n_test, bool) or not isinstance(n_test, int | np.integer) or n_test < 0:
        raise ValueError(f"n_test must be a non-negative integer, got {n_test!r}")
    st = progress or StageLog(TRAIN_STAGES, verbose=False)
    P = mj.EngineParams()
    sr = seed_roles(int(seed))

    st.start(TRAIN_STAGES[0])
    table = mj.calibrate_feedforward(P)
    ctrl = mj.Controller(table, mj.controller_gains(cfg.controller, P, table))
    st.done()

    st.start(TRAIN_STAGES[1])
    long_plan, short_plan = scenario_plans(cfg, int(seed), n_test)
    trajs = simulate_plan(P, ctrl, long_plan, cfg.n_samples, cfg)
    # a classifier run may leave the engine's envelope (a tight loop that follows a badly
    # scaled AFR sensor runs the engine far lean): such runs are dropped from its data
    short = simulate_plan(P, ctrl, short_plan, cfg.short_samples, cfg,
                          tolerate=("cls_train:", "cls_val:"))
    dropped = tuple(short_plan[i][0] for i in np.flatnonzero(~np.asarray(short.ok)))
    cal_plan = calibration_plan(cfg, int(seed))
    Uc, Yc_meas = _simulate_io(P, ctrl, cal_plan, cfg.calibration_samples, cfg)
    role = {p[0]: i for i, p in enumerate(long_plan)}
    srole = {p[0]: i for i, p in enumerate(short_plan)}
    crole = {p[0]: i for i, p in enumerate(cal_plan)}
    U, Y, Yc = inputs_of(trajs), trajs.y_meas, trajs.y_true
    Us, Ys = inputs_of(short), short.y_meas
    if dropped:  # their (non-finite) records are replaced by a healthy run's, never used
        bad = jnp.asarray(~np.asarray(short.ok))[:, None, None]
        i0 = srole["cls_train:no_fault:0:0"]
        Us, Ys = jnp.where(bad, Us[i0], Us), jnp.where(bad, Ys[i0], Ys)
    labels, slabels = np.asarray(trajs.label), np.asarray(short.label)
    # start-up figures of the closed loop (staircase, steady and empty-film starts)
    stair = mj.staircase()
    y0 = mj.steady_state(P, stair[0], table(stair[0])).state
    y0s = jax.tree.map(lambda a, b: jnp.stack([a, b]), y0, _without_film(y0))
    cl = jax.vmap(lambda y: mj.simulate_closed_loop(P, ctrl, stair, y0=y))(y0s)
    st.done(f"{len(long_plan)} x {cfg.n_samples} + {len(short_plan)} x {cfg.short_samples} "
            f"+ {len(cal_plan)} x {cfg.calibration_samples} samples")

    st.start(TRAIN_STAGES[2])
    model, model_info = fit_model(cfg, U, Y, Yc, role, {p[0]: p[1] for p in long_plan},
                                  jax.random.key(sr["keys"][0]))
    st.done(f"{model_info['training']}, {model_info['spec']} x{model_info['width_scale']:g}: "
            f"MAE over {cfg.n_model_test} test seeds " + ", ".join(
                f"{k} {v:.4f}" if v is not None else f"{k} diverged"
                for k, v in model_info["mae_scaled"].items()))

    st.start(TRAIN_STAGES[3])
    det0 = Detector(model, Thresholds.symmetric(jnp.ones(4)), None, cfg.filter_mu,
                    cfg.isolation_threshold, cfg.n_consecutive)
    raw, filt = _residuals_io(det0, U, Y)
    raw_s, filt_s = _residuals_io(det0, Us, Ys)
    raw_c, filt_c = _residuals_io(det0, Uc, Yc_meas)
    del Uc, Yc_meas
    st.done()

    st.start(TRAIN_STAGES[4])
    thresholds, quantile_bands, calib = fit_bands(cfg, filt, filt_c, role, crole)
    st.done(f"scale {calib.scale:.3f}, design FAR {calib.design_far:.2e}, bound "
            f"{calib.bound:.2e} <= target {cfg.target_far:g} ({calib.n_runs} runs of "
            f"{calib.run_length} samples"
            + (f"; P(any false alarm in a run) <= {calib.run_bound:.2e})"
               if calib.run_bound is not None else ")"))

    st.start(TRAIN_STAGES[5])
    kept = {r: i for r, i in srole.items() if r not in dropped}
    classifiers, comparison, chosen = fit_classifiers(cfg, kept, raw_s, slabels, sr["keys"][1])
    clf = classifiers[chosen]
    detector = Detector(model, thresholds, clf, cfg.filter_mu, cfg.isolation_threshold,
                        cfg.n_consecutive)
    tau = fit_rejection(cfg, detector, kept, raw_s, filt_s, slabels)
    st.done(f"chosen: {chosen}, hidden {comparison[chosen]['hidden']} (validation accuracy "
            + ", ".join(f"{n}: {max(c['validation_accuracy'].values()):.3f}"
                        for n, c in comparison.items()) + f"); unknown below fit {tau:.3f}")
    return TrainedDetector(
        detector=detector, config=cfg, seed=int(seed), params=P, table=table, controller=ctrl,
        model=model, model_info=model_info, thresholds=thresholds,
        quantile_bands=quantile_bands, calibration=calib, classifier=clf,
        classifiers=classifiers, classifier_comparison=comparison, classifier_chosen=chosen,
        plan=long_plan, role=role, trajs=trajs, labels=labels, short_plan=short_plan,
        srole=srole, labels_short=slabels, cal_plan=cal_plan, cal_role=crole, U=U, Y=Y,
        raw=raw, filtered=filt, raw_short=raw_s, filtered_short=filt_s, raw_cal=raw_c,
        filtered_cal=filt_c, closed_loop=cl, rejection_threshold=tau, dropped_runs=dropped)
