"""ROC curve, AUC and TDR at a FAR (against scikit-learn), and the minimum detectable
fault."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from sklearn.metrics import roc_auc_score
from sklearn.metrics import roc_curve as sk_roc_curve

import fdi

# ---------------------------------------------------------------- ROC and AUC


def _roc_problem(seed=0, n=400):
    rng = np.random.default_rng(seed)
    labels = np.zeros(n, np.int32)
    labels[100:160] = 2
    labels[250:330] = 5
    score = rng.normal(size=n) + 1.5 * (labels != 0)
    return np.round(score, 1), labels  # rounding makes ties


def test_roc_against_sklearn():
    score, labels = _roc_problem()
    w, g = 10, 5
    scored = np.asarray(fdi.scored_mask(labels, warmup=w, grace=g))
    y, s = (labels[scored] != 0).astype(int), score[scored]
    fpr, tpr, thr = sk_roc_curve(y, s, drop_intermediate=False)
    # sklearn alarms on score >= t; ours on score > threshold: shift the grid just below t
    # (scores are on a 0.1 lattice; np.nextafter would give denormals, which XLA flushes).
    grid = thr - 1e-9
    far, tdr = fdi.roc_curve(score, labels, grid, warmup=w, grace=g)
    np.testing.assert_allclose(far, fpr, atol=1e-15)
    np.testing.assert_allclose(tdr, tpr, atol=1e-15)
    # AUC over the full grid equals roc_auc_score, ties included.
    np.testing.assert_allclose(fdi.roc_auc(far, tdr), roc_auc_score(y, s), rtol=1e-12)
    # Grid order does not matter; under jit too.
    perm = np.random.default_rng(1).permutation(grid.size)
    far2, tdr2 = jax.jit(lambda sc, la, gr: fdi.roc_curve(sc, la, gr, warmup=w, grace=g))(
        score, labels, grid[perm]
    )
    np.testing.assert_allclose(fdi.roc_auc(far2, tdr2), roc_auc_score(y, s), rtol=1e-12)


def test_roc_pooled_over_scenarios_with_vmap():
    problems = [_roc_problem(seed) for seed in range(3)]
    scores = np.stack([p[0] for p in problems])
    labels = np.stack([p[1] for p in problems])
    grid = np.unique(scores)
    grid = np.r_[-np.inf, grid - 1e-9, np.inf]
    counts = jax.vmap(lambda s, lab: fdi.roc_counts(s, lab, grid, warmup=10, grace=5))(
        scores, labels
    )
    far, tdr = fdi.roc_from_counts(counts)
    masks = [np.asarray(fdi.scored_mask(lab, warmup=10, grace=5)) for lab in labels]
    y = np.concatenate([(lab[m] != 0) for lab, m in zip(labels, masks)])
    s = np.concatenate([sc[m] for sc, m in zip(scores, masks)])
    np.testing.assert_allclose(fdi.roc_auc(far, tdr), roc_auc_score(y, s), rtol=1e-12)


def test_auc_and_tdr_at_far_hand():
    # One point (0.5, 1) plus the end points: 0.5 * 0.5 * 1 + 0.5 * 1 = 0.75.
    np.testing.assert_allclose(fdi.roc_auc(jnp.array([0.5]), jnp.array([1.0])), 0.75)
    # Chance line.
    np.testing.assert_allclose(fdi.roc_auc(jnp.array([0.3, 0.6]), jnp.array([0.3, 0.6])), 0.5)
    far = jnp.array([0.0, 0.005, 0.01, 0.02])
    tdr = jnp.array([0.1, 0.5, 0.7, 0.9])
    np.testing.assert_allclose(fdi.tdr_at_far(far, tdr), 0.7)
    np.testing.assert_allclose(fdi.tdr_at_far(far, tdr, target=0.004), 0.1)
    np.testing.assert_allclose(fdi.tdr_at_far(far[1:], tdr[1:], target=0.001), 0.0)


# ---------------------------------------------------------------- minimum detectable fault


def test_minimum_detectable_fault():
    # 10 scenarios per magnitude.
    # 0.02: 5 of 10 detected -> fails. -0.05 (|f| = 0.05): 9 detected but one of those has
    # FAR 2 % -> 8 / 10 succeed -> fails. 0.10: all detected, FAR 0.5 % -> passes.
    mag = np.r_[np.full(10, 0.02), np.full(10, -0.05), np.full(10, 0.10), np.zeros(3)]
    det = np.r_[np.arange(10) < 5, np.arange(10) < 9, np.ones(10, bool), np.zeros(3, bool)]
    far = np.full(33, 0.005)
    far[10] = 0.02
    assert fdi.minimum_detectable_fault(mag, det, far) == pytest.approx(0.10)
    # With that FAR fixed, 0.05 passes (9 / 10 = 90 %).
    far2 = far.copy()
    far2[10] = 0.01
    assert fdi.minimum_detectable_fault(mag, det, far2) == pytest.approx(0.05)
    # A NaN FAR fails a scenario.
    far3 = far2.copy()
    far3[11] = np.nan
    assert fdi.minimum_detectable_fault(mag, det, far3) == pytest.approx(0.10)
    # Nothing passes -> None.
    assert fdi.minimum_detectable_fault(mag, np.zeros(33, bool), far) is None
    # Literal vs monotone: 0.02 passes, 0.05 fails, 0.10 passes.
    det4 = np.r_[np.ones(10, bool), np.arange(10) < 5, np.ones(10, bool), np.zeros(3, bool)]
    assert fdi.minimum_detectable_fault(mag, det4, far2) == pytest.approx(0.02)
    assert fdi.minimum_detectable_fault(mag, det4, far2, monotone=True) == pytest.approx(0.10)
    with pytest.raises(ValueError, match="one shape"):
        fdi.minimum_detectable_fault(mag[:-1], det, far)
    with pytest.raises(ValueError, match="max_far must be in"):
        fdi.minimum_detectable_fault(mag, det, far, max_far=1.5)
