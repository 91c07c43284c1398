"""Integrating the MVEM over one sample with the inputs held (Diffrax).

Three paths, all `diffeqsolve` calls over one sample interval [t_k, t_k + dt):
- `fast` (default): `ExpRK4`, a fixed-step exponential RK4 that integrates the stiff
  pressure's ∂ṗ/∂p exactly (`mvem_jax._expint`, `mvem_jax._jacobian`), so wide-open
  throttle costs nothing extra: 12 graded steps per 0.1-s sample (48 right-hand sides)
  meet the accuracy contract, also at 90° where RK4-40 does not (it is unstable there:
  h·∂ṗ/∂p ≈ −4.7; 2.5e-2 off at a constant 90° in `tests/test_solver.py`'s cases).
- `rk4`: our fused fixed-step classical RK4 (`FusedRK4`), 40 steps per 0.1-s sample (160
  right-hand sides), the previous default and the benchmark's reference row.
  Both are `diffrax.AbstractSolver`s with a fused update (Diffrax's generic tableau
  machinery costs 4–8× per right-hand-side evaluation here).
- `accurate`: an adaptive Tsit5 with a PID step-size controller at tight tolerances,
  the reference. Each sample is its own solve, so steps land on the sample instants.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import ClassVar

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._expint import ExpRK4
from ._jacobian import stiff_diagonal

METHODS = ("fast", "rk4", "accurate")
FIXED_STEP_METHODS = ("fast", "rk4")
# steps per second of simulated time by method: see `Integrator`
DEFAULT_STEPS_PER_SECOND = {"fast": 120, "rk4": 400, "accurate": 400}
DEFAULT_GRADING = 1.2


class FusedRK4(dfx.AbstractSolver):
    """The classical 4-stage Runge–Kutta method as one fused update (fixed step only).

    Same result as Diffrax's tableau-driven RK4 up to rounding, but the stage
    combination is written out, so XLA fuses it. For `ODETerm`s only.
    """

    term_structure: ClassVar = dfx.ODETerm
    interpolation_cls: ClassVar[Callable[..., dfx.LocalLinearInterpolation]] = (
        dfx.LocalLinearInterpolation
    )

    def order(self, terms):
        return 4

    def init(self, terms, t0, t1, y0, args):
        return None

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        del solver_state, made_jump
        h = t1 - t0
        f = lambda t, y: terms.vf(t, y, args)
        axpy = lambda y, k, a: jax.tree.map(lambda yi, ki: yi + a * ki, y, k)
        k1 = f(t0, y0)
        k2 = f(t0 + 0.5 * h, axpy(y0, k1, 0.5 * h))
        k3 = f(t0 + 0.5 * h, axpy(y0, k2, 0.5 * h))
        k4 = f(t1, axpy(y0, k3, h))
        y1 = jax.tree.map(
            lambda y, a, b, c, d: y + (h / 6.0) * (a + 2.0 * (b + c) + d), y0, k1, k2, k3, k4
        )
        return y1, None, dict(y0=y0, y1=y1), None, dfx.RESULTS.successful

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)


class Integrator(eqx.Module):
    """How each sample interval is integrated (static configuration).

    **Fields:**
    - `method`: `"fast"` (default: fixed-step `ExpRK4`), `"rk4"` (fixed-step
      `FusedRK4`) or `"accurate"` (adaptive Tsit5).
    - `steps_per_second`: fixed-step paths: steps per second of simulated time (the
      step count per sample is ceil(dt·steps_per_second)); `None` picks the method's
      default. `fast`: 120 (12 steps per 0.1-s sample) keeps the accuracy contract of
      docs/engine.md section 11 (1e-3 of the adaptive reference on every state and output,
      also right after one-sample throttle jumps of 35°, at 15° and 90°, and on tip-ins
      from part load to wide-open throttle; `tests/test_solver.py`). With 10 steps the
      tip-ins miss it (1.1e-3 with 11, 2.7e-3 with 10 on the benchmark's accuracy set).
      The finer setting for 1e-4: `Integrator(steps_per_second=400, grading=1.05)`
      (1.9e-6 on `tests/test_engine.py`'s 20–60° case; the default gives 2.6e-4 there).
      `rk4`: 400 (40 steps per sample; measured 5.3e-5 after a 35° jump, 1.05e-3 with
      30 steps; 600 gives ~6e-6; unstable at 90°).
      `grading` multiplies each step: with many steps per sample lower it too.
    - `rtol`, `atol`: accurate path tolerances.
    - `max_steps`: accurate path: the most steps in one sample interval.
    - `grading` (`fast` only): each step of a sample is `grading` times the one before
      (default 1.2: 12 steps of 2.5 to 18.8 ms). Throttle, fuel and faults change at the
      sample instants, so the fast manifold transients start there; with 10 equal steps
      35° jumps to and from 90° were off by 6.7e-3 in AFR, graded by 1.2 by 3.3e-4
      (float32; worst over the stiff cases of `tests/test_solver.py` 6.4e-4, at 15°).
    """

    method: str = eqx.field(static=True)
    steps_per_second: int = eqx.field(static=True)
    rtol: float = eqx.field(static=True)
    atol: float = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)
    grading: float = eqx.field(static=True)

    def __init__(self, method: str = "fast", steps_per_second: int | None = None,
                 rtol: float = 1e-9, atol: float = 1e-11, max_steps: int = 4096,
                 grading: float = DEFAULT_GRADING):
        if not (isinstance(grading, (int, float)) and 0.0 < grading < math.inf):
            raise ValueError(f"grading must be a finite number > 0, got {grading!r}")
        self.grading = float(grading)
        if method not in METHODS:
            raise ValueError(f"method={method!r} is not one of {METHODS}")
        if steps_per_second is None:
            steps_per_second = DEFAULT_STEPS_PER_SECOND[method]
        if isinstance(steps_per_second, bool) or int(steps_per_second) <= 0:
            raise ValueError(f"steps_per_second must be > 0, got {steps_per_second}")
        self.method = method
        self.steps_per_second = int(steps_per_second)
        self.rtol, self.atol, self.max_steps = rtol, atol, max_steps

    def substeps(self, dt: float) -> int:
        return max(1, math.ceil(dt * self.steps_per_second - 1e-9))

    def step_sizes(self, dt: float) -> tuple[float, ...]:
        """The fixed-step path's steps over one sample of `dt` (Python floats summing
        to dt): equal steps for `rk4`; for `fast`, steps growing geometrically by
        `grading` from the sample start, where input changes start the fast
        transients."""
        n = self.substeps(dt)
        r = self.grading if self.method == "fast" else 1.0
        w = [r**i for i in range(n)]
        return tuple(dt * x / sum(w) for x in w)

    def solver(self, diagonal: Callable = stiff_diagonal,
               rows: tuple[int, ...] | None = None) -> dfx.AbstractSolver:
        """The fixed-step solver of this method (`ExpRK4(diagonal, rows)` or
        `FusedRK4()`); `diagonal` is the Jacobian diagonal `ExpRK4` uses (default the
        MVEM's stiff entries, on an `EngineState`)."""
        if self.method == "fast":
            return ExpRK4(diagonal, rows)
        if self.method == "rk4":
            return FusedRK4()
        raise ValueError("the accurate path is adaptive (Tsit5): no fixed-step solver")


ACCURATE = Integrator(method="accurate")


def fixed_steps(vector_field, t0, dt: float, y0, args, integrator: Integrator):
    """`integrate_sample`'s fixed-step path without `diffeqsolve`'s loop: the same
    solver (`integrator.solver()`) over the same steps (`integrator.step_sizes(dt)`) in
    a `lax.scan`, the same numbers to rounding; forward and reverse mode work."""
    steps = integrator.step_sizes(dt)
    term, solver = dfx.ODETerm(vector_field), integrator.solver()
    dtype = jnp.result_type(t0, float)
    starts = t0 + jnp.asarray(np.cumsum((0.0,) + steps[:-1]), dtype)

    def sub(y, xs):
        ta, h = xs
        return solver.step(term, ta, ta + h, y, args, None, False)[0], None

    return jax.lax.scan(sub, y0, (starts, jnp.asarray(steps, dtype)))[0]


def integrate_sample(vector_field, t0, dt: float, y0, args, integrator: Integrator):
    """Integrate `vector_field` from `t0` to `t0 + dt` with `args` held.

    **Returns:** `(y1, ok)` where `ok` is False if the solver failed (never raises, so
    one bad scenario in a batch does not abort the rest).
    """
    term = dfx.ODETerm(vector_field)
    t1 = t0 + dt
    if integrator.method in FIXED_STEP_METHODS:
        n = integrator.substeps(dt)
        # StepTo with exactly n steps: ConstantStepSize accumulates rounding in t and
        # may need an (n+1)-th sliver of a step.
        frac = np.concatenate([[0.0], np.cumsum(integrator.step_sizes(dt))]) / dt
        ts = t0 + dt * jnp.asarray(frac, jnp.result_type(t0, float))
        ts = ts.at[-1].set(t1)
        sol = dfx.diffeqsolve(
            term, integrator.solver(), t0, t1, None, y0, args,
            saveat=dfx.SaveAt(t1=True), stepsize_controller=dfx.StepTo(ts=ts),
            max_steps=n, throw=False,
            # A fixed, small step count: DirectAdjoint supports forward mode (jacfwd, jvp)
            # as well as reverse mode, at a memory cost bounded by n steps per sample.
            adjoint=dfx.DirectAdjoint(),
        )
    else:
        sol = dfx.diffeqsolve(
            term, dfx.Tsit5(), t0, t1, dt / 10.0, y0, args,
            saveat=dfx.SaveAt(t1=True),
            stepsize_controller=dfx.PIDController(rtol=integrator.rtol, atol=integrator.atol),
            max_steps=integrator.max_steps, throw=False,
        )
    y1 = jax.tree.map(lambda x: x[-1], sol.ys)
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(y1)]))
    return y1, (sol.result == dfx.RESULTS.successful) & finite
