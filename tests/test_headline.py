"""The headline check: the detector of `mvem-fdi reproduce` scored on seeds no training
step used (fault-free FAR of long runs and of calibration-length hold-out runs, detection
and isolation of the Table 4 sequence) against bounds that a broken detector misses; the
same scoring of two broken detectors (the bands halved, the classifier replaced by a
constant) must fail those bounds, so the check can fail.

Default run: the saved `mvem-fdi train --quick --seed 0` detector (tests/data/
detector_quick; the slow `tests/test_train_command.py` checks that training makes it
again), on seeds of its registry's test and hold-out ranges past those its training
used or scored. Slow: a detector trained small here (`SMALL`, `fdi.train_detector`) on
its own fresh seeds, with the model record and `train`'s record of it."""

import functools
import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_train_command import SAVED, _check_record

import fdi
import mvem_jax as mj
from fdi._training._plans import simulate_plan
from fdi._training._train import _residuals_io
from fdi.commands.train import train_record

# the target 2e-3 needs n >= 499 calibration runs (per run: P(any false alarm) <= 1/500);
# the classifier runs are 250 samples with the fault from sample 100; 40 LM steps
SMALL = fdi.TrainConfig(n_calibration=499, target_far=2e-3, n_holdout=100, short_samples=250,
                        n_shape=1, classifier_hidden=(30,), classifier_features=("direction",),
                        classifier_no_fault_runs=2, extra_seeds=0, unseen_seeds=0,
                        kmeans_restarts=1, model_candidates=(("paper_text", 5.0),),
                        compare_paper_settings=False, free_run_iterations=(40,),
                        out_of_range_seeds=0)
N_TEST = 3  # Table 4 sequences and fault-free long runs of fresh seeds

# the bounds of the check
MAX_FAR = SMALL.target_far  # fault-free FAR, long runs and the short hold-out runs
MAX_DELAY_S = 5.0  # every Table 4 fault detected within
MIN_FIA = 0.6  # isolation accuracy on alarmed faulty samples (a constant class: <= 1/6 + ...)
MIN_ISOLATED = 5  # of the six faults, isolated in every sequence


@pytest.fixture(scope="module")
def trained():
    return fdi.train_detector(SMALL, 0, n_test=N_TEST)


class Scored:
    """What `headline` reads, for the saved detector on fresh seeds (`saved`)."""

    def __init__(self, detector, config, raw, filtered, labels, n_test, n_hold):
        self.detector, self.config = detector, config
        self.role = {f"test:{j}": j for j in range(n_test)}
        self.role |= {f"ff:{j}": n_test + j for j in range(n_test)}
        self.cal_role = {f"hold:{i}": 2 * n_test + i for i in range(n_hold)}
        self.raw = self.raw_cal = raw
        self.filtered = self.filtered_cal = filtered
        self.labels = labels



@pytest.fixture(scope="module")
def saved():
    """The saved quick detector's residuals on fresh seeds of seed 0's registry: Table 4
    sequences and fault-free runs past the `N_TEST` its training scored, hold-out runs
    past its `n_holdout`, all of the calibration length (2070 samples)."""
    det, _ = fdi.load_detector(SAVED)
    rec = json.loads((SAVED / "train.json").read_text())
    cfg = fdi.TrainConfig.from_dict(rec["config"])
    assert rec["seed"] == 0 and cfg.calibration_samples == cfg.n_samples
    sr = fdi.seed_roles(0)
    healthy = mj.no_faults()
    n_hold = SMALL.n_holdout
    plan = ([(f"test:{j}", sr["table4"][N_TEST + j], fdi.table4_faults(cfg.dt), 0.0)
             for j in range(N_TEST)]
            + [(f"ff:{j}", sr["fault_free"][N_TEST + j], healthy, 0.0) for j in range(N_TEST)]
            + [(f"hold:{i}", sr["holdout"][cfg.n_holdout + i], healthy, 0.0)
               for i in range(n_hold)])
    P = mj.EngineParams()
    table = mj.calibrate_feedforward(P)
    ctrl = mj.Controller(table, mj.controller_gains(cfg.controller, P, table))
    tr = simulate_plan(P, ctrl, plan, cfg.n_samples, cfg)
    raw, filtered = _residuals_io(det, fdi.inputs_of(tr), tr.y_meas)
    return Scored(det, cfg, raw, filtered, np.asarray(tr.label), N_TEST, n_hold)


@functools.partial(jax.jit, static_argnames="n_consecutive")
def _decide(raw, filtered, thresholds, clf, mu, iso_threshold, n_consecutive):
    """Alarms and decisions from residuals already computed (one compile for every
    variant: the bands and the classifier are arguments)."""
    def one(e, f):
        a = fdi.detect(f, thresholds, n_consecutive).alarm
        return a, fdi.isolate(fdi.classify(clf, e), a, mu=mu, threshold=iso_threshold).decision

    return jax.vmap(one)(raw, filtered)


def headline(tr, thresholds=None, classifier=None) -> dict:
    """The scores of the trained detector (or of it with other bands / classifier)."""
    det, cfg = tr.detector, tr.config
    th = det.thresholds if thresholds is None else thresholds
    clf = det.classifier if classifier is None else classifier
    test = [tr.role[f"test:{j}"] for j in range(N_TEST)]
    ff = [tr.role[f"ff:{j}"] for j in range(N_TEST)]
    hold = [i for r, i in tr.cal_role.items() if r.startswith("hold:")]
    args = (th, clf, jnp.asarray(det.mu), jnp.asarray(det.isolation_threshold),
            det.n_consecutive)
    a, d = (np.asarray(x) for x in _decide(jnp.asarray(tr.raw[test + ff]),
                                           jnp.asarray(tr.filtered[test + ff]), *args))
    a_hold, _ = _decide(jnp.asarray(tr.raw_cal[hold]), jnp.asarray(tr.filtered_cal[hold]),
                        *args)
    seqs = [fdi.summarise_scenario(a[j], tr.labels[i], dt=cfg.dt, warmup=cfg.warmup,
                                   grace=cfg.grace, decision=d[j]) for j, i in enumerate(test)]
    delays = [s["detection"]["per_fault"][n]["delay_s"] for s in seqs for n in mj.FAULT_NAMES]
    return {
        "far_fault_free": fdi.fault_free_far(a[N_TEST:], warmup=cfg.warmup)["far"],
        "far_holdout": fdi.fault_free_far(np.asarray(a_hold), warmup=cfg.warmup)["far"],
        "far_table4": max(s["detection"]["false_alarm_rate"] for s in seqs),
        "all_detected": all(s["detection"]["per_fault"][n]["detected"] for s in seqs
                            for n in mj.FAULT_NAMES),
        "worst_delay_s": max(np.inf if v is None else v for v in delays),
        "fia": min(s["isolation"]["fia"] or 0.0 for s in seqs),
        "isolated": min(sum(s["isolation"]["per_fault"][n]["isolated"] for n in mj.FAULT_NAMES)
                        for s in seqs),
    }


def violations(h: dict, max_far: float = MAX_FAR) -> list[str]:
    """The bounds `h` misses (empty: the check passes)."""
    out = []
    for k in ("far_fault_free", "far_holdout", "far_table4"):
        if not h[k] <= max_far:
            out.append(f"{k} {h[k]:.2e} > {max_far:g}")
    if not h["all_detected"] or not h["worst_delay_s"] <= MAX_DELAY_S:
        out.append(f"a fault missed or detected after {MAX_DELAY_S} s "
                   f"(worst {h['worst_delay_s']:.1f} s)")
    if not h["fia"] >= MIN_FIA:
        out.append(f"fia {h['fia']:.3f} < {MIN_FIA}")
    if not h["isolated"] >= MIN_ISOLATED:
        out.append(f"{h['isolated']} of 6 faults isolated < {MIN_ISOLATED}")
    return out


def halved(th: fdi.Thresholds) -> fdi.Thresholds:
    return fdi.scale_thresholds(th, 0.5)


def constant(clf, cls: int):
    """The classifier with every output weight zero: its score is the one-hot `cls`."""
    net = clf.net
    out = eqx.tree_at(lambda n: (n.weights, n.bias), net,
                      (jnp.zeros_like(net.weights),
                       jnp.zeros_like(net.bias).at[cls].set(1.0)))
    if net.linear is not None:
        out = eqx.tree_at(lambda n: n.linear, out, jnp.zeros_like(net.linear))
    return eqx.tree_at(lambda c: c.net, clf, out)


def test_saved_detector_headline_on_fresh_seeds(saved):
    h = headline(saved)
    assert violations(h, saved.config.target_far) == [], h


def test_a_broken_saved_detector_fails_the_headline(saved):
    """The negative controls: halved bands alarm on fault-free data; a constant classifier
    (any class) cannot isolate."""
    far = saved.config.target_far
    h = headline(saved, thresholds=halved(saved.detector.thresholds))
    assert any(v.startswith("far_") for v in violations(h, far)), h
    for cls in (1, 6):
        h = headline(saved, classifier=constant(saved.detector.classifier, cls))
        v = violations(h, far)
        assert any(x.startswith(("fia", f"{h['isolated']} of 6")) for x in v), (cls, h)


@pytest.mark.slow
def test_headline_on_fresh_seeds(trained):
    h = headline(trained)
    assert violations(h) == [], h
    # the conformal record holds its bound, and the hold-out FAR is under it
    cal = trained.calibration
    assert cal.n_runs == SMALL.n_calibration and cal.bound <= SMALL.target_far
    # no evaluation seed was a training seed: the data roles are disjoint
    seeds = [p[1] for p in trained.plan] + [p[1] for p in trained.short_plan]
    assert len(seeds) == len(set(seeds))


@pytest.mark.slow
def test_table5_is_scored_on_the_test_seeds(trained):
    """The model record's seeds are those of the runs it fitted, chose and scored on, and
    its Table 5 MAE (mean and worst) is the free run on the test seeds' noise-free outputs,
    recomputed."""
    info, plan, role = trained.model_info, trained.plan, trained.role
    n = trained.config.n_model_test
    tests = [role["test_model" + (f":{j}" if j else "")] for j in range(n)]
    assert info["test_seeds"] == [plan[i][1] for i in tests]
    assert info["selection_seeds"] == [plan[role["val"]][1]]
    fitted = {plan[role["train"]][1], plan[role["val"]][1]}
    assert fitted.isdisjoint(info["test_seeds"]) and len(set(info["test_seeds"])) == n
    per_seed = [fdi.free_run_mae(trained.model, trained.U[i], trained.trajs.y_true[i])
                for i in tests]
    for k in mj.OUTPUT_NAMES:
        vals = [p[k] for p in per_seed]
        assert np.mean(vals) == pytest.approx(info["mae_scaled"][k], rel=1e-12)
        assert max(vals) == pytest.approx(info["mae_scaled_worst"][k], rel=1e-12)
    val = fdi.free_run_mae(trained.model, trained.U[role["val"]],
                           trained.trajs.y_true[role["val"]])
    assert val != pytest.approx(per_seed[0], rel=1e-3)  # another run: other numbers
    assert all(0 < v < 0.05 for v in info["mae_scaled"].values())


@pytest.mark.slow
def test_a_broken_detector_fails_the_headline(trained):
    """The negative controls: halved bands alarm on fault-free data; a constant classifier
    (any class) cannot isolate."""
    h = headline(trained, thresholds=halved(trained.detector.thresholds))
    assert any(v.startswith("far_") for v in violations(h)), h
    for cls in (1, 6):
        h = headline(trained, classifier=constant(trained.detector.classifier, cls))
        v = violations(h)
        assert any(x.startswith(("fia", f"{h['isolated']} of 6")) for x in v), (cls, h)


@pytest.mark.slow
def test_train_record_of_the_trained_detector(trained):
    """`mvem-fdi train`'s record of this detector: the keys it promises, the statement's
    run length, and the model's test seeds (the same record the command writes)."""
    rec = train_record(trained, quick=True)
    _check_record(rec)
    assert rec["model_selection"]["test_seeds"] == trained.model_info["test_seeds"]
    assert rec["band_calibration"]["run_length_samples"] == SMALL.calibration_samples
    json.dumps(rec)  # JSON-ready
