"""Fault-signature matrices: the forward-mode closed loop against the library's,
the steady and trajectory Jacobians against central finite differences, the physics of
the steady signatures (docs/engine.md section 8), and the named errors.

Compile time dominates: every closed-loop test shares one 150-sample schedule, and the
library rollout is called with the same argument structure as in test_estimate.py
(array noise, a key), so the two files share its compiled form.
"""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fdi
import mvem_jax as mj
from fdi._diagnosis._closed_loop_fwd import fault_activity, simulate_record
from fdi._diagnosis._sensitivity import (
    _jacobian,
    signature_matrix_steady,
    signature_matrix_trajectory,
    steady_outputs,
)

N, DT = 150, 0.1
P = mj.EngineParams()


@pytest.fixture(scope="module")
def ctrl():
    # the paper's Table 2 as feed-forward (no calibration to compile) and its PID
    return mj.Controller(mj.paper_table(), mj.PAPER_GAINS)


@pytest.fixture(scope="module")
def throttle():
    return mj.random_amplitude_sequence(jax.random.key(4), N, low_deg=25.0, high_deg=55.0,
                                        hold_min_samples=15, hold_max_samples=40)


@pytest.mark.slow  # two closed-loop compiles
def test_forward_rollout_matches_library_closed_loop(ctrl, throttle):
    faults = mj.make_faults({"afr_sensor": (0.2, 3.95, 8.95), "air_leak": (0.1, 6.95, 12.0),
                             "injector": (-0.15, 9.95, np.inf)})
    key = jax.random.key(7)
    ref = mj.simulate_closed_loop(P, ctrl, throttle, faults=faults,
                                  noise=jnp.asarray(0.002), key=key)
    times = DT * jnp.arange(N)
    act = fault_activity(times, faults.magnitude, faults.onset_s, faults.end_s)
    np.testing.assert_array_equal(np.asarray(act), np.asarray(ref.active))
    rec = simulate_record(P, ctrl, throttle, jnp.zeros(N), act, jnp.asarray(0.0),
                          jnp.asarray(0.002), key, dt=DT)
    np.testing.assert_allclose(rec.y_meas, ref.y_meas, rtol=1e-10)
    np.testing.assert_allclose(rec.fuel_kg_s, ref.fuel_kg_s, rtol=1e-10)


# --------------------------------------------------------------------------- steady


def test_steady_outputs_reproduce_mvem_section8():
    # docs/engine.md section 8, 40°, open loop with the Table-2 fuel
    fuel = mj.PAPER_TABLE2_FUEL[4]
    leak = steady_outputs(P, 40.0, jnp.zeros(6).at[4].set(0.10), fuel_kg_s=fuel)
    inj = steady_outputs(P, 40.0, jnp.zeros(6).at[5].set(-0.15), fuel_kg_s=fuel)
    np.testing.assert_allclose(leak, [4258.0, 0.8759, 301.62, 13.934], rtol=2e-4)
    np.testing.assert_allclose(inj, [4045.1, 0.9025, 293.00, 16.561], rtol=2e-4)


@pytest.mark.slow  # Newton steady states at every difference
def test_steady_signature_against_finite_differences(ctrl):
    angles = jnp.array([25.0, 50.0])
    S = signature_matrix_steady(P, angles, table=ctrl.table)
    assert S.shape == (2, 4, 6)
    h = 1e-5
    for a, s in zip(np.asarray(angles), np.asarray(S)):
        fuel = ctrl.table(a)
        y0 = np.asarray(steady_outputs(P, a, jnp.zeros(6), fuel_kg_s=fuel))
        fd = np.column_stack([
            (np.asarray(steady_outputs(P, a, jnp.zeros(6).at[j].set(h), fuel_kg_s=fuel))
             - np.asarray(steady_outputs(P, a, jnp.zeros(6).at[j].set(-h), fuel_kg_s=fuel)))
            / (2 * h) / y0 for j in range(6)])
        np.testing.assert_allclose(s, fd, atol=1e-7)
        # sensor faults: identity on their own output, nothing elsewhere (no feedback at
        # a steady state with a given fuel)
        np.testing.assert_allclose(s[:, :4], np.eye(4), atol=1e-12)
        # the paper's isolation pattern: leak -> p down, T up, AFR down; injector (more
        # fuel per unit f) -> speed up, AFR down, T unchanged
        assert s[1, 4] < 0 < s[2, 4] and s[3, 4] < 0
        assert s[0, 5] > 0 > s[3, 5] and abs(s[2, 5]) < 1e-9
    one = signature_matrix_steady(P, 25.0, table=ctrl.table)
    np.testing.assert_allclose(one, S[0], rtol=1e-12)


def test_finite_difference_path_of_the_jacobian_helper():
    f = lambda x: (jnp.stack([jnp.sin(x[0]) * x[1], x[1] ** 3]), x[0] * x[1])
    x = jnp.array([0.3, 1.2])
    (v_ad, a_ad), (J_ad, g_ad) = _jacobian(f, x, "ad", 1e-5)
    (v_fd, a_fd), (J_fd, g_fd) = _jacobian(f, x, "fd", 1e-5)
    np.testing.assert_allclose(v_ad, v_fd)
    np.testing.assert_allclose(J_ad, J_fd, rtol=1e-8)
    np.testing.assert_allclose(g_ad, g_fd, rtol=1e-8)
    np.testing.assert_allclose(J_ad, [[np.cos(0.3) * 1.2, np.sin(0.3)], [0.0, 3 * 1.44]])


# ----------------------------------------------------------------------- trajectory


def _toy_detector():
    """A detector with random RBF weights and plausible scalers: enough for a Jacobian
    test (its residuals depend on the fuel command and the measured outputs)."""
    rng = np.random.default_rng(0)
    u = np.column_stack([rng.uniform(20, 60, 200), rng.uniform(5e-4, 3.5e-3, 200)])
    y = np.column_stack([rng.uniform(2000, 4600, 200), rng.uniform(0.4, 1.0, 200),
                         rng.uniform(288, 300, 200), rng.uniform(14.0, 15.5, 200)])
    model = fdi.init_narx(u, y, hidden=5, key=jax.random.key(1), centres="random",
                          weight_scale=0.5)
    return fdi.Detector(model, fdi.Thresholds.symmetric(jnp.ones(4)), None, 0.9)


@pytest.mark.slow  # the forward-mode trajectory and its differences (~20 s)
def test_trajectory_signature_against_finite_differences(ctrl, throttle):
    # autodiff through the forward-mode loop against central differences through the
    # library's own closed loop (`simulate_closed_loop`) and detector (`diagnose`)
    det = _toy_detector()
    sig = signature_matrix_trajectory(P, ctrl, throttle, onset_s=4.95, window_s=5.0,
                                      detector=det)
    assert sig.outputs.shape == (4, 6) and sig.residuals.shape == (4, 6)
    assert sig.outputs_t.shape == (N, 4, 6) and sig.window == (50, 100)
    diag = jax.jit(lambda u, y: fdi.diagnose(det, u, y).raw)
    key, h = jax.random.key(0), 1e-5

    def run(m):
        f = mj.FaultSet(m, jnp.full(6, 4.95), jnp.full(6, jnp.inf))
        tr = mj.simulate_closed_loop(P, ctrl, throttle, faults=f, noise=jnp.asarray(0.0),
                                     key=key)
        return np.asarray(tr.y_meas), np.asarray(diag(fdi.inputs_of(tr), tr.y_meas))

    y0, _ = run(jnp.zeros(6))
    np.testing.assert_allclose(sig.y_nominal, y0, rtol=1e-10)
    for j in range(6):
        (yp, rp), (ym, rm) = (run(jnp.zeros(6).at[j].set(s * h)) for s in (1, -1))
        np.testing.assert_allclose(sig.outputs_t[:, :, j], (yp - ym) / (2 * h) / y0, atol=1e-7)
        np.testing.assert_allclose(sig.residuals_t[:, :, j], (rp - rm) / (2 * h), atol=1e-6)
    # before the onset nothing moves
    np.testing.assert_allclose(sig.outputs_t[:50], 0.0, atol=1e-14)
    # sensor faults move their own output by 1 per unit fault; the AFR-sensor fault also
    # acts through the PID, so the measured AFR moves by a little less than 1
    out = np.asarray(sig.outputs)
    np.testing.assert_allclose(np.diag(out[:3, :3]), 1.0, atol=1e-12)
    assert 0.9 < out[3, 3] < 1.0 and out[0, 3] > 0
    # the injector's fuel enters the residuals through the command: non-zero columns
    assert np.all(np.abs(np.asarray(sig.residuals)).max(axis=0) > 0)


# ---------------------------------------------------------------------------- errors


def test_bad_inputs_raise(ctrl, throttle):
    with pytest.raises(ValueError, match="method"):
        signature_matrix_steady(P, 40.0, 2e-3, method="complex")
    with pytest.raises(ValueError, match="step"):
        signature_matrix_steady(P, 40.0, 2e-3, method="fd", step=0.0)
    with pytest.raises(ValueError, match="throttle_deg"):
        signature_matrix_steady(P, 10.0, 2e-3)
    with pytest.raises(ValueError, match="at most one"):
        signature_matrix_steady(P, 40.0, 2e-3, afr=14.7)
    with pytest.raises(ValueError, match="magnitudes"):
        signature_matrix_steady(P, 40.0, 2e-3, magnitudes=jnp.zeros(4))
    with pytest.raises(ValueError, match="onset_s"):
        signature_matrix_trajectory(P, ctrl, throttle, onset_s=0.0)
    with pytest.raises(ValueError, match="onset_s"):
        signature_matrix_trajectory(P, ctrl, throttle, onset_s=N * DT + 1.0)
    with pytest.raises(ValueError, match="end_s"):
        signature_matrix_trajectory(P, ctrl, throttle, onset_s=5.0, end_s=4.0)
    with pytest.raises(ValueError, match="residual"):
        signature_matrix_trajectory(P, ctrl, throttle, onset_s=5.0, residual="norm")
