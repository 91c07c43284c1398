"""The detector of `mvem-fdi reproduce`, trained small (`SMALL`: fewer calibration runs,
short classifier runs, one model candidate) by `fdi.train_detector`, scored on seeds no
training step used: fault-free FAR, detection and isolation of the Table 4 sequence
against bounds that a broken detector misses. The same scoring of two broken detectors
(the bands halved, the classifier replaced by a constant) must fail those bounds, so the
check can fail."""

import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_train_command import _check_record

import fdi
import mvem_jax as mj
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


@jax.jit
def _decide(raw, filtered, thresholds, clf, mu, iso_threshold):
    """Alarms and decisions from residuals already computed (one compile for every
    variant: the bands and the classifier are arguments)."""
    def one(e, f):
        a = fdi.detect(f, thresholds, SMALL.n_consecutive).alarm
        return a, fdi.isolate(fdi.classify(clf, e), a, mu=mu, threshold=iso_threshold).decision

    return jax.vmap(one)(raw, filtered)


def headline(tr, thresholds=None, classifier=None) -> dict:
    """The scores of the trained detector (or of it with other bands / classifier)."""
    det, cfg = tr.detector, tr.config
    th = det.thresholds if thresholds is None else thresholds
    clf = det.classifier if classifier is None else classifier
    test = [tr.role[f"test:{j}"] for j in range(N_TEST)]
    ff = [tr.role[f"ff:{j}"] for j in range(N_TEST)]
    hold = [tr.cal_role[f"hold:{i}"] for i in range(cfg.n_holdout)]
    args = (th, clf, jnp.asarray(det.mu), jnp.asarray(det.isolation_threshold))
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


def violations(h: dict) -> list[str]:
    """The bounds `h` misses (empty: the check passes)."""
    out = []
    for k in ("far_fault_free", "far_holdout", "far_table4"):
        if not h[k] <= MAX_FAR:
            out.append(f"{k} {h[k]:.2e} > {MAX_FAR:g}")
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


def test_headline_on_fresh_seeds(trained):
    h = headline(trained)
    assert violations(h) == [], h
    # the conformal record holds its bound, and the hold-out FAR is under it
    cal = trained.calibration
    assert cal.n_runs == SMALL.n_calibration and cal.bound <= SMALL.target_far
    # no evaluation seed was a training seed: the data roles are disjoint
    seeds = [p[1] for p in trained.plan] + [p[1] for p in trained.short_plan]
    assert len(seeds) == len(set(seeds))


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


def test_a_broken_detector_fails_the_headline(trained):
    """The negative controls: halved bands alarm on fault-free data; a constant classifier
    (any class) cannot isolate."""
    h = headline(trained, thresholds=halved(trained.detector.thresholds))
    assert any(v.startswith("far_") for v in violations(h)), h
    for cls in (1, 6):
        h = headline(trained, classifier=constant(trained.detector.classifier, cls))
        v = violations(h)
        assert any(x.startswith(("fia", f"{h['isolated']} of 6")) for x in v), (cls, h)


def test_train_record_of_the_trained_detector(trained):
    """`mvem-fdi train`'s record of this detector: the keys it promises, the statement's
    run length, and the model's test seeds (the same record the command writes)."""
    rec = train_record(trained, quick=True)
    _check_record(rec)
    assert rec["model_selection"]["test_seeds"] == trained.model_info["test_seeds"]
    assert rec["band_calibration"]["run_length_samples"] == SMALL.calibration_samples
    json.dumps(rec)  # JSON-ready
