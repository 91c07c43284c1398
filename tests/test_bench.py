"""`mvem-fdi bench` in quick mode, and the NumPy transcription its baselines run."""

import argparse
import json
import math

import jax.numpy as jnp
import numpy as np
import pytest

import mvem_jax as mj
from fdi.commands import bench
from fdi.commands.bench import _numpy_mvem as nm

ROW_KEYS = {"batch", "dtype", "devices", "samples_per_s", "solver_steps_per_s", "compile_s",
            "run_s", "run_median_s", "implementation", "steps_per_sample", "rhs_per_sample",
            "samples_per_cpu_s", "accuracy_on_timed", "accuracy_by_state"}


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


@pytest.mark.slow  # the quick bench end to end: ~40 s of compiles and timed runs
def test_quick_bench_writes_every_documented_key(quick):
    res, out = quick
    on_disk = json.loads(out.read_text())
    rbf = on_disk["grad_epoch"]["rbf_free_run"]  # measured, not skipped
    assert rbf["reverse_ratio"] == rbf["reverse"]["run_s"] / rbf["forward"]["run_s"] > 0
    assert rbf["parameters"] > 15 * 4
    for part in ("forward", "reverse"):
        assert rbf[part]["compile_s"] > 0 and rbf[part]["memory"]["peak_mib"] > 0
    for key in ("rollout", "baselines", "rls", "grad_epoch", "machine", "versions",
                "peak_memory", "ratios", "targets", "accuracy"):
        assert key in on_disk, key
    assert out.with_suffix(".md").read_text().startswith("# mvem-fdi bench")
    assert out.with_suffix(".png").stat().st_size > 1000
    rows = on_disk["rollout"]
    assert {r["dtype"] for r in rows} == {"float32", "float64"}
    impls = {r["implementation"] for r in rows}
    assert {"batched_exprk4", "rk4_40", "rk4_min"} <= impls
    assert any(i.startswith("diffrax") for i in impls)
    for r in rows:
        assert ROW_KEYS <= set(r), set(ROW_KEYS) - set(r)
        assert r["samples_per_s"] > 0 and math.isfinite(r["samples_per_s"])
        assert r["ok_fraction"] == 1.0
        # accuracy on the timed scenarios (states against the rtol-1e-10 solve): a real
        # comparison, not 0 (the reference against itself), wide open throttle included
        assert r["accuracy_on_timed"] > 0.0, (r["implementation"], r["dtype"])
        assert r["accuracy_on_timed"] == max(r["accuracy_by_state"].values())
        assert r["accuracy_scenarios"] == r["batch"] and r["accuracy_wot_scenarios"] >= 1
    by = {(r["implementation"], r["dtype"]): r["accuracy_on_timed"] for r in rows}
    for impl in ("batched_exprk4", "rk4_min"):
        assert by[(impl, "float64")] <= 1e-3
    # float32 carries float32 rounding: its error exceeds float64's on the same kernel
    assert by[("batched_exprk4", "float32")] > by[("batched_exprk4", "float64")]
    steps = {r["implementation"]: r["rhs_per_sample"] for r in rows}
    assert steps["rk4_40"] == 160 and steps["batched_exprk4"] == 48
    assert steps["rk4_min"] == 4 * res["rk4_min"]["steps_per_sample"]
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


@pytest.mark.slow  # the quick bench end to end: ~40 s of compiles and timed runs
def test_numpy_baseline_takes_the_rk4_40_steps(quick):
    """The NumPy fixed-step baseline runs the rk4_40 row's step count, and so agrees with
    the JAX rk4_40 kernel to rounding."""
    res, _ = quick
    numpy_steps = res["baselines"]["numpy_fixed_step"]["rk4_steps_per_sample"]
    assert numpy_steps == mj.Integrator(method="rk4").substeps(0.1) == 40
    assert {r["steps_per_sample"] for r in res["rollout"]
            if r["implementation"] == "rk4_40"} == {numpy_steps}
    assert res["baselines"]["numpy_fixed_step"]["max_rel_diff_vs_jax_fast_f64"] < 1e-10


@pytest.mark.slow  # the quick bench end to end: ~40 s of compiles and timed runs
def test_rk4_accuracy_resolves_the_integrator_error(quick):
    """The state metric sees the integrator, not a shared floor: classical RK4 is fourth
    order, so its float64 error at rk4_min's steps s and at 40 steps scale as (40/s)^4
    (within a factor 8 either way: near the stability limit the order is not yet
    asymptotic), and the searched count is the fewest that met the contract."""
    res, _ = quick
    by = {r["implementation"]: r for r in res["rollout"] if r["dtype"] == "float64"}
    s = res["rk4_min"]["steps_per_sample"]
    e_min, e_40 = by["rk4_min"]["accuracy_on_timed"], by["rk4_40"]["accuracy_on_timed"]
    assert e_min <= 1e-3
    if s < 40 and e_40 > 1e-12:  # above the float64 rounding floor
        assert 1 / 8 < (e_min / e_40) / (40 / s) ** 4 < 8
    tried = {int(k): v for k, v in res["rk4_min"]["tried"].items()}
    assert tried[s] <= 1e-3 and all(v > 1e-3 for k, v in tried.items() if k < s)
    assert s - 1 in tried or s == 1


def test_readme_performance_table_quotes_the_committed_bench_file():
    """The README's performance figures are the committed bench result's, rendered by
    `readme_table`; the file says on what machine and under what load it ran."""
    from pathlib import Path

    root = Path(bench.__file__).resolve().parents[3]
    res = json.loads((root / "docs" / "bench" / "bench.json").read_text())
    readme = (root / "README.md").read_text()
    start, end = "<!-- bench-table:start -->", "<!-- bench-table:end -->"
    assert start in readme and end in readme
    block = readme.split(start, 1)[1].split(end, 1)[0].strip()
    assert block == bench._report.readme_table(res).strip()
    assert res["machine"]["cpu_model"] and res["machine"]["note"]
    assert len(res["load_average_before"]) == len(res["load_average_after"]) == 3
    # every row the table quotes carries its accuracy on the timed batch
    assert all(r["accuracy_on_timed"] is not None for r in res["rollout"])


def test_add_parser_registers_bench():
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="command")
    bench.add_parser(sub)
    args = ap.parse_args(["bench", "--quick", "--out", "x.json", "--batches", "1,64"])
    assert args.quick and args.out == "x.json" and args.func is bench.cmd_bench
    with pytest.raises(SystemExit):
        ap.parse_args(["bench", "--quick"])  # --out is required


# slow: the GPU script end to end at tiny CPU sizes (a smoke test of a GPU-only tool)
@pytest.mark.slow
def test_gpu_bench_script_runs_the_device_curve(tmp_path):
    """`experiments/gpu_bench.sh` end to end (here on the CPU, tiny sizes): both
    implementations at every batch, compile times, throughput consistent with run time."""
    import os
    import subprocess
    from pathlib import Path

    root = Path(bench.__file__).resolve().parents[3]
    out = tmp_path / "gpu.json"
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    proc = subprocess.run([str(root / "experiments" / "gpu_bench.sh"), str(out), "--batches",
                           "2,3", "--samples", "4"], cwd=root, env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(out.read_text())
    assert {(r["implementation"], r["batch"]) for r in res["rollout"]} == {
        (i, b) for i in ("batched_exprk4", "rk4_40") for b in (2, 3)}
    for r in res["rollout"]:
        assert r["samples"] == 4 and r["ok_fraction"] == 1.0 and r["compile_s"] > 0
        assert r["first_call_samples_per_s"] < r["samples_per_s"]  # compile is paid once
    assert [p["batch"] for p in res["curve"]["rk4_40"]] == [2, 3]
    assert out.with_suffix(".md").read_text().startswith("# mvem-fdi bench --device gpu")
