"""The batched sweep kernel `mvem_jax._batched.simulate_closed_loop_batch` against the
per-scenario closed loop (fast path: to rounding) and the adaptive reference (the
accuracy contract of docs/engine.md section 11), sharded against unsharded, bad inputs."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mvem_jax as mj
from mvem_jax import _batched
from mvem_jax._batched import simulate_closed_loop_batch

P = mj.EngineParams()
CTRL = mj.default_controller(P)


def _scenarios(b, n, seed=0, hold=(5, 20)):
    keys = jax.random.split(jax.random.key(seed), b)
    sched = jax.vmap(lambda k: mj.make_schedule(
        "prbs", k, n, low_deg=20.0, high_deg=60.0, hold_min_samples=hold[0],
        hold_max_samples=hold[1]))(keys)
    # a different fault (kind, sign, window) per scenario; the last one healthy
    mag = np.zeros((b, 6))
    on = np.zeros((b, 6))
    end = np.full((b, 6), np.inf)
    for i in range(b - 1):
        k = i % 6
        mag[i, k] = (0.1 if i % 2 else -0.15)
        on[i, k], end[i, k] = 0.1 * n * 0.3, 0.1 * n * 0.7
    faults = mj.FaultSet(jnp.asarray(mag), jnp.asarray(on), jnp.asarray(end))
    return sched.throttle_deg, sched.fuel_offset_kg_s, faults


def _cast(tree, dtype):
    return jax.tree.map(
        lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, tree)


@pytest.mark.slow  # both fast paths compiled; the default run checks each against the adaptive path
def test_equals_vmap_of_per_scenario_fast_path():
    """Same closed loop as vmap(simulate_closed_loop): every field, with faults, noise,
    padding (5 scenarios in blocks of 2) and the full record."""
    th, off, faults = _scenarios(5, 40)
    keys = jax.random.split(jax.random.key(7), 5)
    ref = jax.jit(jax.vmap(lambda a, o, f, k: mj.simulate_closed_loop(
        P, CTRL, a, fuel_offset_kg_s=o, faults=f, noise=0.01, key=k)))(th, off, faults, keys)
    out = simulate_closed_loop_batch(P, CTRL, th, fuel_offset_kg_s=off, faults=faults,
                                     noise=0.01, key=keys, record="full", block_size=2)
    assert np.all(np.asarray(out.ok)) and np.all(np.asarray(ref.ok))
    # steps of exactly dt/30 here, t_k + i·dt/30 in the per-scenario path: rounding only
    for name in ("time_s", "throttle_deg", "fuel_kg_s", "y_meas", "y_true", "afr_instant",
                 "active", "label"):
        np.testing.assert_allclose(np.asarray(getattr(out, name)),
                                   np.asarray(getattr(ref, name)), rtol=1e-11, err_msg=name)
    for a, b in zip(jax.tree.leaves(out.state), jax.tree.leaves(ref.state)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-11)
    for a, b in zip(jax.tree.leaves(out.controller), jax.tree.leaves(ref.controller)):
        np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float), rtol=1e-9,
                                   atol=1e-18)


@pytest.fixture(scope="module")
def reference():
    th, off, faults = _scenarios(3, 100, seed=3)
    acc = jax.jit(jax.vmap(lambda a, o, f: mj.simulate_closed_loop(
        P, CTRL, a, fuel_offset_kg_s=o, faults=f, integrator=mj.ACCURATE)))(th, off, faults)
    assert np.all(np.asarray(acc.ok))
    return (th, off, faults), acc


@pytest.mark.slow  # an adaptive reference of its own; the default run's check is test_solver's
@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_accuracy_contract_against_adaptive_reference(reference, dtype):
    """Default settings within 1e-3 relative of the adaptive Diffrax path on every output
    at every sample, with fast throttle changes up to 60 deg and faults switching."""
    (th, off, faults), acc = reference
    out = simulate_closed_loop_batch(_cast(P, dtype), _cast(CTRL, dtype), th.astype(dtype),
                                     fuel_offset_kg_s=off.astype(dtype),
                                     faults=_cast(faults, dtype))
    assert out.y_meas.dtype == dtype
    assert out.state is None and out.controller is None and out.active is None
    assert np.all(np.asarray(out.ok))  # float32 steady state included
    for name in ("y_meas", "y_true", "fuel_kg_s", "afr_instant"):
        a = np.asarray(getattr(out, name), np.float64)
        r = np.asarray(getattr(acc, name))
        rel = np.max(np.abs(a - r) / np.abs(r))
        assert rel < 1e-3, (name, rel)


def test_no_retrace_for_new_values(monkeypatch):
    calls = []
    inner = _batched._rollout_block

    def counting(*args, **kwargs):
        calls.append(1)
        return inner(*args, **kwargs)

    monkeypatch.setattr(_batched, "_rollout_block", counting)
    th, off, faults = _scenarios(1, 11)  # a shape no other test uses
    a = simulate_closed_loop_batch(P, CTRL, th, fuel_offset_kg_s=off, faults=faults)
    b = simulate_closed_loop_batch(mj.EngineParams(k_b=0.5), CTRL, th + 1.0,
                                   fuel_offset_kg_s=off, faults=faults)
    assert len(calls) == 1
    assert a.y_meas.shape == (1, 11, 4) and bool(a.ok[0]) and bool(b.ok[0])
    assert not np.allclose(np.asarray(a.y_meas), np.asarray(b.y_meas))


def test_bad_inputs():
    th, off, _ = _scenarios(2, 5)
    with pytest.raises(ValueError, match="fixed-step paths"):
        simulate_closed_loop_batch(P, CTRL, th, integrator=mj.ACCURATE)
    with pytest.raises(ValueError, match="2-D"):
        simulate_closed_loop_batch(P, CTRL, th[0])
    with pytest.raises(ValueError, match="fuel_offset_kg_s"):
        simulate_closed_loop_batch(P, CTRL, th, fuel_offset_kg_s=off[:, :3])
    with pytest.raises(ValueError, match="record"):
        simulate_closed_loop_batch(P, CTRL, th, record="all")
    with pytest.raises(ValueError, match="block_size"):
        simulate_closed_loop_batch(P, CTRL, th, block_size=0)
    with pytest.raises(ValueError, match="key"):
        simulate_closed_loop_batch(P, CTRL, th, noise=0.01, key=jax.random.split(
            jax.random.key(0), 3))
    with pytest.raises(ValueError, match="throttle_deg"):
        simulate_closed_loop_batch(P, CTRL, th.at[0, 0].set(10.0))
    with pytest.raises(ValueError, match="start"):
        simulate_closed_loop_batch(P, CTRL, th, start="cold")
    # traced values are checked inside the kernel (concrete ones by FaultSet itself); one
    # compile, called with each bad argument in turn
    run = jax.jit(lambda m, a: simulate_closed_loop_batch(
        P, CTRL, a, faults=mj.FaultSet(m, jnp.zeros((2, 6)), jnp.ones((2, 6)))).ok)
    good = jnp.zeros((2, 6))
    assert np.all(np.asarray(run(good, th)))
    with pytest.raises(Exception, match="fault magnitude must be in"):
        run(good.at[1, 0].set(1.5), th)
    with pytest.raises(Exception, match="throttle_deg must be finite"):
        run(good, th.at[1, 2].set(95.0))


_SHARDED = textwrap.dedent("""
    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp, numpy as np
    import mvem_jax as mj
    from mvem_jax._batched import simulate_closed_loop_batch
    assert jax.device_count() == 2, jax.devices()
    P = mj.EngineParams(); C = mj.Controller(mj.paper_table(), mj.PAPER_GAINS)
    keys = jax.random.split(jax.random.key(1), 5)
    s = jax.vmap(lambda k: mj.make_schedule("prbs", k, 25))(keys)
    f = mj.FaultSet(jnp.zeros((5, 6)).at[1, 4].set(0.1), jnp.zeros((5, 6)),
                    jnp.full((5, 6), 1.0))
    mesh = jax.make_mesh((2,), ("batch",), axis_types=(jax.sharding.AxisType.Auto,))
    kw = dict(fuel_offset_kg_s=s.fuel_offset_kg_s, faults=f, key=keys)
    one = simulate_closed_loop_batch(P, C, s.throttle_deg, noise=0.01, **kw)  # 1 block of 5
    # blocks of 2 on each device (3 scenarios + 1 padding each): neither the mesh nor the
    # block size changes the numbers
    two = simulate_closed_loop_batch(P, C, s.throttle_deg, mesh=mesh, block_size=2,
                                     noise=0.01, **kw)
    for name in ("y_meas", "y_true", "fuel_kg_s", "afr_instant", "label", "ok"):
        np.testing.assert_allclose(np.asarray(getattr(two, name)),
                                   np.asarray(getattr(one, name)), rtol=1e-12, err_msg=name)
    # inside jit, the batch already placed on the mesh (padded to 6 by repeating the last)
    sh = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))
    pad = lambda x: jax.device_put(jnp.concatenate([x, x[-1:]]), sh)
    kw6 = jax.tree.map(pad, kw)
    out = jax.jit(lambda a, kw: simulate_closed_loop_batch(P, C, a, mesh=mesh, noise=0.01,
                                                           **kw))(
        pad(s.throttle_deg), kw6)
    np.testing.assert_allclose(np.asarray(out.y_meas)[:5], np.asarray(one.y_meas),
                               rtol=1e-12)
    assert bool(np.all(np.asarray(out.ok)))
    print("SHARDED_OK")
""")


# slow: a subprocess with two host devices (compiles the kernel again, ~20 s); the
# sweep's multi-process tests shard too
@pytest.mark.slow
def test_sharded_on_two_host_devices_equals_unsharded():
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") +
                        " --xla_force_host_platform_device_count=2").strip()
    env["JAX_PLATFORMS"] = "cpu"
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, "-c", _SHARDED], env=env, cwd=root,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0 and "SHARDED_OK" in proc.stdout, proc.stderr[-3000:]
