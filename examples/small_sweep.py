"""A small sweep: air-leak magnitudes x seeds through the closed loop, diagnosed by a
detector fitted on one fault-free run, scored per scenario in one compiled kernel
(`fdi.sweep`, what `mvem-fdi sweep` runs), summarised as detection rate per magnitude.

Run: `python examples/small_sweep.py` (MVEM_FDI_EXAMPLE_SIZE=small: fewer, shorter).
"""

import os

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import fdi  # noqa: E402
import mvem_jax as mj  # noqa: E402
from fdi import sweep  # noqa: E402

small = os.environ.get("MVEM_FDI_EXAMPLE_SIZE") == "small"
n, seeds = (300, 2) if small else (1000, 8)
P = mj.EngineParams()
ctrl = mj.default_controller(P)

# a detector (no classifier): the RBF model from one fault-free run, the bands from the
# filtered residuals of three other fault-free runs (not the training data)
b = fdi.make_batch([100, 101, 102, 103], [mj.no_faults()] * 4, [5e-5, 0.0, 0.0, 0.0], 0.002)
tr = fdi.run_scenarios(P, ctrl, b, n_samples=n, dt=0.1)
U, Y = fdi.inputs_of(tr), tr.y_meas
model = fdi.fit_narx_rls(U[0], Y[0], 15, key=jax.random.key(0), mu=1.0, width_scale=5.0,
                         linear=True, n_init=2)
det0 = fdi.Detector(model, fdi.Thresholds.symmetric(jnp.ones(4)), None, 0.9)
filt = jax.vmap(lambda u, y: fdi.diagnose(det0, u, y).filtered)(U[1:], Y[1:])
bands = fdi.thresholds_from_fault_free(filt[:, 50:].reshape(-1, 4), margin=0.2)
det = fdi.Detector(model, bands, None, 0.9, n_consecutive=3)

spec = sweep.SweepSpec(n_samples=n, dt=0.1)
grid = sweep.make_grid([sweep.FaultAxis("air_leak", (0.0, 0.05, 0.2), (15.0,), 5.0)],
                       [sweep.ScheduleAxis()], seeds, spec)
run = sweep.run_sweep(det, P, ctrl, grid, spec, chunk=8, progress=False)  # in-memory sink
mag = np.asarray(grid.magnitude)[run.index]
for m in np.unique(mag):
    hit = run.results["detected"][mag == m]
    print(f"air leak {m:+.2f}: detected in {hit.sum()}/{hit.size} scenarios")
assert run.results["detected"][mag == 0.2].all()
