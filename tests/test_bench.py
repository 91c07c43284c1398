"""`mvem-fdi bench` in quick mode, and the NumPy transcription its baselines run."""

import argparse
import json
import math

import jax.numpy as jnp
import numpy as np
import pytest

import mvem_jax as mj
from experiments import _numpy_mvem as nm
from experiments import bench

ROW_KEYS = {"batch", "dtype", "devices", "samples_per_s", "solver_steps_per_s", "compile_s",
            "run_s", "run_median_s", "implementation", "rk4_steps_per_sample",
            "samples_per_cpu_s"}


def test_numpy_transcription_matches_the_library_vector_field():
    P = mj.EngineParams()
    rng = np.random.default_rng(0)
    for _ in range(5):
        alpha, fuel = rng.uniform(20, 80), rng.uniform(5e-4, 4e-3)
        y = np.array([rng.uniform(0.3, 0.99), rng.uniform(280, 320), rng.uniform(1.5, 5),
                      rng.uniform(1e-4, 1e-3), rng.uniform(0.8, 1.2), rng.uniform(1e-3, 4e-3),
                      rng.uniform(0.8, 1.2)])
        d = mj.vector_field(0.0, mj.EngineState(*map(jnp.asarray, y)),
                            (P, mj.Inputs(alpha, fuel), jnp.zeros(6), mj.ModelOptions()))
        ref = np.array([float(x) for x in (d.p_i, d.T_i, d.n, d.m_ff, d.lam_s, d.m_f_d,
                                           d.lam_d)])
        np.testing.assert_allclose(nm.rhs(y, alpha, fuel)[0], ref, rtol=1e-11, atol=1e-14)
        np.testing.assert_allclose(nm.rhs_scalar(y, alpha, fuel), ref, rtol=1e-11,
                                   atol=1e-14)


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "bench.json"
    res = bench.main(quick=True, out=out)
    return res, out


def test_quick_bench_writes_every_documented_key(quick):
    res, out = quick
    on_disk = json.loads(out.read_text())
    for key in ("rollout", "baselines", "rls", "grad_epoch", "machine", "versions",
                "peak_memory", "ratios", "targets", "accuracy"):
        assert key in on_disk, key
    assert out.with_suffix(".md").read_text().startswith("# mvem-fdi bench")
    assert out.with_suffix(".png").stat().st_size > 1000
    rows = on_disk["rollout"]
    assert {r["dtype"] for r in rows} == {"float32", "float64"}
    for r in rows:
        assert ROW_KEYS <= set(r), set(ROW_KEYS) - set(r)
        assert r["samples_per_s"] > 0 and math.isfinite(r["samples_per_s"])
        assert r["solver_steps_per_s"] == pytest.approx(
            r["samples_per_s"] * r["rk4_steps_per_sample"])
        assert r["run_s"] <= r["run_median_s"] and r["compile_s"] > 0
        assert r["ok_fraction"] == 1.0
    for name in ("scipy_per_sample", "numpy_fixed_step"):
        assert on_disk["baselines"][name]["samples_per_s"] > 0
    for m in ("RK45", "LSODA"):
        assert on_disk["baselines"]["scipy_per_sample"][m]["max_rel_diff_vs_jax_fast_f64"] < 1e-4
    for k in ("cpu_model", "cpu_count", "platform"):
        assert on_disk["machine"][k]
    for k in ("jax", "jaxlib", "diffrax", "equinox", "numpy", "scipy"):
        assert on_disk["versions"][k]
    assert on_disk["peak_memory"]["self_max_rss_mib"] > 0
    assert [r["hidden"] for r in on_disk["rls"]["rows"]] == [15, 50, 250]


def test_compared_implementations_take_the_same_rk4_steps(quick):
    """The NumPy fixed-step baseline runs the JAX path's step count, and so agrees with it
    to rounding; every rollout row reports that count."""
    res, _ = quick
    numpy_steps = res["baselines"]["numpy_fixed_step"]["rk4_steps_per_sample"]
    assert numpy_steps == mj.Integrator().substeps(0.1) == 40
    assert {r["rk4_steps_per_sample"] for r in res["rollout"]} == {numpy_steps}
    assert res["baselines"]["numpy_fixed_step"]["max_rel_diff_vs_jax_fast_f64"] < 1e-10


def test_add_parser_registers_bench():
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="command")
    bench.add_parser(sub)
    args = ap.parse_args(["bench", "--quick", "--out", "x.json", "--batches", "1,64"])
    assert args.quick and args.out == "x.json" and args.func is bench.cmd_bench
    with pytest.raises(SystemExit):
        ap.parse_args(["bench", "--quick"])  # --out is required
