"""Fitting MVEM parameters to measured data by gradients through the Diffrax rollout.

Given the inputs of an open-loop record (throttle and the fuel *command*) and the four
measured outputs, recover a chosen subset of `EngineParams` by nonlinear least squares:

- **Parameterisation.** Each fitted scalar is `p = p_start·exp(θ)` (θ = log(p/p_start)),
  so every unknown is a relative change of order 0.1 whatever its unit (V_i is 1.7e-3 m³,
  H_u 4.3e4 kJ/kg), and p keeps the sign of its start. Bounds become box bounds on θ,
  imposed by a smooth squashing of the solver's unconstrained variable z.
- **Residuals.** `(y_model − y_meas)/scale·weight` per output, `scale` the mean |value|
  of each measured column: the sensors' noise is relative (`measure`), so each
  normalised residual carries about the same noise σ and J^T J is a Fisher matrix.
- **Losses.** `"full"`: one trajectory from the steady state at the first sample's
  inputs (the way `mvem-fdi simulate` starts). `"multiple_shooting"`: the record is cut
  into windows of `window` samples; the state at the start of every window (all seven
  `EngineState` components, window 0 included, so no steady start is assumed) is an
  extra unknown, and continuity (end of window j = start of window j+1) enters as
  penalty residuals of weight `continuity_weight`. The window states are initialised
  from a first pass (`simulate` at the start parameters), with the measured components
  (p_i, T_i, n, λ_s) overwritten by the data. Short horizons keep a bad start from
  drifting far from the data (the usual reason for multiple shooting: a less
  non-convex loss); each window depends on θ and its own state only, so J is assembled
  from per-window Jacobians (K + 7 tangents each), not K + 7·windows tangents.
- **Solver.** Optimistix Levenberg–Marquardt (default) or Gauss–Newton on the residual
  vector, or any Optax transformation through `optx.OptaxMinimiser` on ½‖r‖².
- **Report.** The Gauss–Newton Hessian J^T J at the solution in θ coordinates (for
  multiple shooting the Schur complement over the window states, i.e. the information
  left about the parameters once the nuisance states are estimated too), its
  eigenvalues and condition number, standard errors from σ²·(J^T J)^-1 with
  σ² = ‖r‖²/(m − n), correlations, and the relative error against a truth if given.

Why a rollout of its own: the residual needs the *true* outputs of a healthy engine from
a given state over a window, and Gauss–Newton wants J by forward mode (few columns, many
rows). The rollout is `simulate`'s sampled-data loop minus faults and noise; per sample
it takes the fixed-step path's solver steps (`_integrate.fixed_steps`) on `vector_field`
in a `lax.scan` (`stepper="steps"`, default) or calls `integrate_sample`
(`stepper="diffeqsolve"`: one `diffeqsolve` per sample with `DirectAdjoint`). Both give
the same J to 1e-14; the direct steps compile and run about twice as fast. Either agrees
with `simulate` to rounding (tests/test_fit.py: normalised residual at the truth below
1e-9). `Integrator(method="accurate")` goes through `integrate_sample` (adaptive Tsit5,
checkpointed adjoint) with reverse-mode Jacobians.

Modules, one job each (this one holds `fit_parameters` and the solver choice, and
re-exports the rest): `_fit_names` (parameter names -> slots), `_fit_data` (the record),
`_fit_rollout` (the healthy rollout), `_fit_problem` (θ, bounds, residuals),
`_fit_jacobian` (J and the dense-Jacobian JVP), `_fit_result` (the report).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import optax
import optimistix as optx

from .._integrate import Integrator
from .._params import EngineParams
from .._state import ModelOptions
from ._data import INPUT_COLUMNS as INPUT_COLUMNS
from ._data import OUTPUT_COLUMNS as OUTPUT_COLUMNS
from ._data import REQUIRED_COLUMNS as REQUIRED_COLUMNS
from ._data import _prepare_data as _prepare_data
from ._data import read_log as read_log
from ._names import Slot as Slot
from ._names import _values_for as _values_for
from ._names import parse_names as parse_names
from ._problem import DEFAULT_WINDOW as DEFAULT_WINDOW
from ._problem import LOSSES as LOSSES
from ._problem import STEPPERS as STEPPERS
from ._problem import FitProblem as FitProblem
from ._problem import _residuals as _residuals
from ._problem import make_fit_problem as make_fit_problem
from ._problem import residual_jacobian as residual_jacobian
from ._result import AT_BOUND as AT_BOUND
from ._result import FitResult as FitResult
from ._result import _report as _report
from ._rollout import STATE_NAMES as STATE_NAMES
from ._rollout import rollout as rollout


def fit_parameters(
    data,
    names: str | Sequence[str],
    *,
    start: Mapping | EngineParams | None = None,
    loss: str = "multiple_shooting",
    window: int = DEFAULT_WINDOW,
    optimizer="levenberg_marquardt",
    max_steps: int = 100,
    bounds: Mapping | None = None,
    weights=None,
    truth: Mapping | EngineParams | None = None,
    params: EngineParams | None = None,
    integrator: Integrator = Integrator(),
    options: ModelOptions = ModelOptions(),
    continuity_weight: float = 10.0,
    stepper: str = "steps",
    rtol: float = 1e-8,
    atol: float = 1e-10,
) -> FitResult:
    """Fit a subset of `EngineParams` to an open-loop record by least squares.

    **Arguments:**
    - `data`: a dataset path (`.csv`/`.npz`, as `mvem-fdi simulate` writes; a CSV needs
      only the columns time_s, throttle_deg, fuel_kg_s, speed_rpm, pressure_bar,
      temperature_k, afr), a dict of those columns, or a `Trajectory`. `fuel_kg_s` is
      taken as the injector command (open loop). A `fault` column must say `no_fault`.
    - `names`: the fields to fit, a list or a comma-separated string; a vector field
      alone (`"x_film"`) fits all its elements, `"x_film[1]"` one.
    - `start`: start values (dict by field or label, or an `EngineParams`); default
      the values in `params`. Each must be non-zero (θ = log(p/p_start)).
    - `loss`: `"multiple_shooting"` (default) or `"full"` (see the module docstring).
    - `window`: samples per shooting window (>= 2; the dataset must hold one window).
    - `optimizer`: `"levenberg_marquardt"` (default), `"gauss_newton"`, an Optax
      `GradientTransformation` or an Optimistix solver instance.
    - `max_steps`: solver iterations (>= 1).
    - `bounds`: dict name -> (low, high) in the parameters' units (None: open); the
      start must lie strictly inside.
    - `weights`: per-output weights, (4,) or a dict by `OUTPUT_NAMES` (0 drops one).
    - `truth`: true values, for `rel_error` (simulated data); keys not fitted are
      ignored.
    - `params`: the parameters that are not fitted (default `EngineParams()`).
    - `integrator`, `options`: the model set-up (use the data's own).
    - `continuity_weight`: weight of the multiple-shooting continuity residuals.
    - `stepper`: fast path only: `"steps"` (default; the solver's steps in a scan) or
      `"diffeqsolve"` (`integrate_sample`, DirectAdjoint); same numbers, see the module.
    - `rtol`, `atol`: the solver's termination tolerances.

    **Returns:** a `FitResult`. **Raises:** `ValueError` for bad input (unknown names,
    bounds excluding the start, a dataset too short for the window, missing columns, ...).
    """
    if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
        raise ValueError(f"max_steps must be an int >= 1, got {max_steps!r}")
    solver, opt_name = _solver(optimizer, rtol, atol)
    problem = make_fit_problem(data, names, params=params, start=start, loss=loss,
                               window=window, bounds=bounds, weights=weights,
                               integrator=integrator, options=options,
                               continuity_weight=continuity_weight, stepper=stepper)
    truth_v = None if truth is None else _values_for(problem.slots, truth, "truth",
                                                     problem.base, strict=False)
    jac_mode = "bwd" if integrator.method == "accurate" else "fwd"
    sol = optx.least_squares(problem, solver, problem.u0(), options={"jac": jac_mode},
                             max_steps=max_steps, throw=False)
    return _report(problem, sol, truth_v, opt_name)


OPTIMIZERS = ("levenberg_marquardt", "gauss_newton")


def _solver(optimizer, rtol, atol):
    if isinstance(optimizer, optax.GradientTransformation):
        return optx.OptaxMinimiser(optimizer, rtol=rtol, atol=atol), "optax"
    if isinstance(optimizer, optx.AbstractLeastSquaresSolver | optx.AbstractMinimiser):
        return optimizer, type(optimizer).__name__
    if optimizer == "levenberg_marquardt":
        return optx.LevenbergMarquardt(rtol=rtol, atol=atol), optimizer
    if optimizer == "gauss_newton":
        return optx.GaussNewton(rtol=rtol, atol=atol), optimizer
    raise ValueError(f"optimizer must be one of {OPTIMIZERS}, an optax "
                     f"GradientTransformation or an optimistix solver; got {optimizer!r}")
