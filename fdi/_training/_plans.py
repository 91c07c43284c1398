"""The scenarios of detector training and evaluation, and their closed-loop runs.

A plan is a list of `(role, seed, faults, prbs_amplitude)`: long runs (model training,
validation and test seeds, band-shape runs, then the evaluation sequences), short runs
(the classifier's training and validation runs) and calibration runs (conformal
calibration and hold-out, `calibration_samples` long).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import mvem_jax as mj

from .._models._regressors import RegressorSpec
from .._scenarios import (
    TABLE4_ONSETS,
    make_batch,
    run_scenarios_batched,
    single_fault,
    table4_faults,
)
from .._seeds import seed_roles
from ._config import TRAIN_FACTORS, UNSEEN, UNSEEN_SHIFT, TrainConfig

# The out-of-range sequences (`out_of_range_faults`), as data.
OOR_FACTORS = {"small": 0.2, "large": 4.0}  # on Table 3's magnitudes (the leak keeps its sign)
OOR_WINDOW = 200  # samples of each drift, intermittent and stuck window
OOR_DRIFT_S = 20.0  # s: a drift grows from 0 to Table 3's magnitude over its whole window
OOR_PERIOD_S, OOR_DUTY = 4.0, 0.5  # intermittent: 2 s on, 2 s off
# The nominal engine's steady readings at 40 deg and AFR 14.7 (speed [rpm], pressure
# [bar], temperature [K], AFR): a stuck sensor reads this value, and an additive offset
# is Table 3's fraction of it (a constant, whatever the operating point).
OOR_READING_40DEG = {"speed_sensor": 4278.0, "pressure_sensor": 0.891, "temperature_sensor": 293.0,
                     "afr_sensor": 14.7}
OOR_PAIRS = (("speed_sensor", "injector"), ("pressure_sensor", "afr_sensor"),
             ("temperature_sensor", "air_leak"))  # two at once, at the onsets of the first three

# Evaluation sequences outside everything trained (`out_of_range_faults`): magnitudes beyond
# the trained factors at both ends, and fault shapes no classifier run has.
OUT_OF_RANGE: dict[str, str] = {
    "small": f"Table 4 at {OOR_FACTORS['small']:g}x Table 3's magnitudes",
    "large": f"Table 4 at {OOR_FACTORS['large']:g}x Table 3's magnitudes",
    "drift": f"each fault growing from 0 to Table 3's magnitude over a {OOR_WINDOW}-sample "
             "window (a slow drift)",
    "intermittent": f"each fault at Table 3's magnitude, {OOR_DUTY * OOR_PERIOD_S:g} s on, "
                    f"{(1 - OOR_DUTY) * OOR_PERIOD_S:g} s off, over a {OOR_WINDOW}-sample "
                    "window",
    "offset": "each sensor reading its true value plus Table 3's fraction of its 40-deg "
              "reading (an additive offset), 50 samples",
    "stuck": f"each sensor reading its 40-deg value (stuck) over a {OOR_WINDOW}-sample window",
    "double": "two faults at once (" + ", ".join(" + ".join(p) for p in OOR_PAIRS)
              + "), Table 3's magnitudes, 50 samples",
}
"""The out-of-range kinds and what each sequence holds (every onset of Table 4 moved by
`UNSEEN_SHIFT` samples)."""


def out_of_range_faults(kind: str, dt: float) -> mj.FaultSet:
    """The fault schedule of the out-of-range sequence `kind` (`OUT_OF_RANGE` says what
    each holds) at sample period `dt` [s]: the drift as `ramp_s`, the intermittent fault
    as `period_s`/`duty`, the offset and the stuck sensor as `offset`/`stuck` (all data of
    `mvem_jax.FaultSet`); the pairs share the window of the first fault's Table 4 onset."""
    if kind not in OUT_OF_RANGE:
        raise ValueError(f"kind must be one of {', '.join(OUT_OF_RANGE)}, got {kind!r}")
    if kind in OOR_FACTORS:
        f = OOR_FACTORS[kind]
        mags = {n: m * f for n, m in mj.PAPER_MAGNITUDES.items()}
        return table4_faults(dt, mags, onset_shift=UNSEEN_SHIFT)
    onsets = {n: k + UNSEEN_SHIFT for n, k in TABLE4_ONSETS}
    win = lambda n, length: {"onset_s": (onsets[n] - 0.5) * dt,
                             "end_s": (onsets[n] + length - 0.5) * dt}
    paper = mj.PAPER_MAGNITUDES
    sensors = mj.FAULT_NAMES[:4]
    if kind == "drift":
        spec = {n: dict(win(n, OOR_WINDOW), magnitude=paper[n], ramp_s=OOR_WINDOW * dt)
                for n in mj.FAULT_NAMES}
    elif kind == "intermittent":
        spec = {n: dict(win(n, OOR_WINDOW), magnitude=paper[n], period_s=OOR_PERIOD_S,
                        duty=OOR_DUTY) for n in mj.FAULT_NAMES}
    elif kind == "offset":
        spec = {n: dict(win(n, 50), offset=paper[n] * OOR_READING_40DEG[n]) for n in sensors}
    elif kind == "stuck":
        spec = {n: dict(win(n, OOR_WINDOW), offset=OOR_READING_40DEG[n], stuck=1.0)
                for n in sensors}
    else:  # double: the pair shares the window of the first fault's Table 4 onset
        spec = {}
        for a, b in OOR_PAIRS:
            for n in (a, b):
                spec[n] = dict(win(a, 50), magnitude=paper[n])
    return mj.make_faults(spec)


def model_spec(name: str):
    """A model candidate's lags by name (`"i12_o12"`: input and output lags 1-2)."""
    if name == "i12_o12":
        return RegressorSpec((1, 2), (1, 2))
    return name


def scenario_plans(cfg: TrainConfig, seed: int, n_test: int):
    """The scenarios of the two batches: `(long_plan, short_plan)`, every seed from its
    role's range of the seed registry (`fdi.seed_roles(seed)`, the `reproduce` study)."""
    sr = seed_roles(seed)
    healthy = mj.no_faults()
    long_plan = [("train", sr["model_training"][0], healthy, cfg.prbs_amplitude),
                 ("val", sr["model_selection"][0], healthy, cfg.prbs_amplitude)]
    long_plan += [("test_model" + (f":{j}" if j else ""), sr["model_test"][j], healthy,
                   cfg.prbs_amplitude) for j in range(cfg.n_model_test)]
    long_plan += [(f"shape:{j}", sr["band_shape"][j], healthy, 0.0) for j in range(cfg.n_shape)]
    long_plan += [(f"test:{j}", sr["table4"][j], table4_faults(cfg.dt), 0.0)
                  for j in range(n_test)]
    long_plan += [(f"ff:{j}", sr["fault_free"][j], healthy, 0.0) for j in range(n_test)]
    for i, (kind, f) in enumerate(UNSEEN.items()):
        mags = {n: (m * f if (f > 0 or n != "air_leak") else m)
                for n, m in mj.PAPER_MAGNITUDES.items()}
        for j in range(cfg.unseen_seeds):
            long_plan.append((f"unseen:{kind}:{j}", sr["unseen"][10 * i + j],
                              table4_faults(cfg.dt, mags, onset_shift=UNSEEN_SHIFT), 0.0))
    for i, kind in enumerate(OUT_OF_RANGE):
        for j in range(cfg.out_of_range_seeds):
            long_plan.append((f"oor:{kind}:{j}", sr["extra"][10 * i + j],
                              out_of_range_faults(kind, cfg.dt), 0.0))
    short_plan = []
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
                                   single_fault(n, cfg.classifier_onset, cfg.dt,
                                                mj.PAPER_MAGNITUDES[n] * f), 0.0))
                k += 1
    return long_plan, short_plan


def calibration_plan(cfg: TrainConfig, seed: int):
    """The fault-free runs of the band widths, the band calibration and its hold-out
    check (the widths' seeds follow the long shape runs' in the band-shape range)."""
    sr = seed_roles(seed)
    healthy = mj.no_faults()
    return ([(f"width:{i}", sr["band_shape"][cfg.n_shape + i], healthy, 0.0)
             for i in range(cfg.n_width_runs)]
            + [(f"cal:{i}", sr["band_calibration"][i], healthy, 0.0)
               for i in range(cfg.n_calibration)]
            + [(f"hold:{i}", sr["holdout"][i], healthy, 0.0) for i in range(cfg.n_holdout)])


CHUNK_ROWS = 250  # runs per compiled call of the closed-loop kernel and the residuals


def simulate_plan(params, controller, plan, n_samples: int, cfg: TrainConfig,
                  tolerate: tuple[str, ...] = ()):
    """The closed-loop runs of a plan on the batched kernel; a `RuntimeError` naming the
    scenarios whose simulation failed, except those whose role starts with one of
    `tolerate` (their `ok` is False in the result).

    The runs go through the kernel `CHUNK_ROWS` at a time, the last chunk padded with
    copies of its first run (dropped from the result): every plan of one run length then
    uses one compiled kernel, whose compile costs far more than the padding's runs. Each
    run draws its noise from its own seed, so a run's record does not depend on the
    chunk it shares."""
    parts = []
    for i in range(0, len(plan), CHUNK_ROWS):
        part = list(plan[i:i + CHUNK_ROWS])
        rows = part + [part[0]] * (CHUNK_ROWS - len(part))
        batch = make_batch([p[1] for p in rows], [p[2] for p in rows], [p[3] for p in rows],
                           cfg.noise)
        t = run_scenarios_batched(params, controller, batch, n_samples=n_samples, dt=cfg.dt,
                                  noise=cfg.noise)
        parts.append(jax.tree.map(lambda x, n=len(part): x[:n], t))
    trajs = parts[0] if len(parts) == 1 else jax.tree.map(
        lambda *xs: jnp.concatenate(xs), *parts)
    jax.block_until_ready(trajs.y_meas)
    ok = np.asarray(trajs.ok)
    bad = [plan[i][0] for i in np.flatnonzero(~ok) if not plan[i][0].startswith(tolerate)]
    if bad:
        raise RuntimeError(f"closed-loop simulation failed for scenarios {bad}")
    return trajs
