"""The report of a parameter fit: estimates, standard errors, the Gauss–Newton
Hessian's eigenvalues and condition number, correlations (`FitResult`)."""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np
import optimistix as optx

from .._params import EngineParams
from ._names import _with_values
from ._problem import FitProblem, _squash_np, residual_jacobian

AT_BOUND = 1e-2  # θ distance to a bound that flags an estimate as pressed against it

@dataclasses.dataclass(frozen=True)
class FitResult:
    """What `fit_parameters` found, with its uncertainty (θ = log(p/p_start)).

    **Fields:**
    - `names`: the fitted scalars (`x_film[1]`); `start`, `estimate`, `truth` (or None)
      in the parameters' own units; `rel_error` (estimate/truth − 1) or None.
    - `params`: the `EngineParams` with the estimates in place.
    - `hessian` (K, K): Gauss–Newton J^T J in θ (relative) coordinates at the solution,
      for multiple shooting the Schur complement over the window states.
    - `eigenvalues` (ascending) and `condition_number` of `hessian` (inf if singular).
    - `sigma2`: residual variance ‖r‖²/(m − n) (normalised units; ≈ noise level²).
    - `std_error`: standard errors in the parameters' units, sqrt(diag σ²H⁻¹)·|p|;
      `rel_std_error` the same relative to |p|; `rel_se_unit_noise` = sqrt(diag H⁻¹),
      the relative standard error per unit of normalised noise (an identifiability
      measure that does not vanish on noise-free data).
    - `correlation` (K, K): of the estimates, from H⁻¹.
    - `at_bound`: estimates within 1 % (0.01 in θ) of a bound: the data pull past it.
    - `cost`: ½‖r‖² at the solution; `rms`: sqrt(‖r‖²/m).
    - `success`, `message`, `n_steps`: the solver's outcome.
    - `loss`, `window`, `optimizer`, `n_samples`, `n_residuals`, `dof`.
    """

    names: tuple[str, ...]
    start: np.ndarray
    estimate: np.ndarray
    truth: np.ndarray | None
    rel_error: np.ndarray | None
    params: EngineParams
    theta: np.ndarray
    hessian: np.ndarray
    eigenvalues: np.ndarray
    condition_number: float
    sigma2: float
    std_error: np.ndarray
    rel_std_error: np.ndarray
    rel_se_unit_noise: np.ndarray
    correlation: np.ndarray
    at_bound: np.ndarray
    cost: float
    rms: float
    success: bool
    message: str
    n_steps: int
    loss: str
    window: int | None
    optimizer: str
    n_samples: int
    n_residuals: int
    dof: int

    def to_dict(self) -> dict:
        """A JSON-ready dict (non-finite numbers as None)."""
        def num(x):
            x = float(x)
            return x if math.isfinite(x) else None

        def arr(a):
            return None if a is None else [num(v) for v in np.ravel(a)]

        def mat(a):
            return [[num(v) for v in row] for row in np.asarray(a)]

        per = {}
        for i, name in enumerate(self.names):
            per[name] = {
                "start": num(self.start[i]), "estimate": num(self.estimate[i]),
                "std_error": num(self.std_error[i]),
                "rel_std_error": num(self.rel_std_error[i]),
                "rel_se_unit_noise": num(self.rel_se_unit_noise[i]),
                "at_bound": bool(self.at_bound[i]),
            }
            if self.truth is not None:
                per[name]["truth"] = num(self.truth[i])
                per[name]["rel_error"] = num(self.rel_error[i])
        return {
            "names": list(self.names), "parameters": per,
            "estimate": arr(self.estimate), "std_error": arr(self.std_error),
            "condition_number": num(self.condition_number),
            "eigenvalues": arr(self.eigenvalues), "hessian": mat(self.hessian),
            "correlation": mat(self.correlation), "sigma2": num(self.sigma2),
            "cost": num(self.cost), "rms": num(self.rms), "success": bool(self.success),
            "message": self.message, "n_steps": int(self.n_steps), "loss": self.loss,
            "window": self.window, "optimizer": self.optimizer,
            "n_samples": int(self.n_samples), "n_residuals": int(self.n_residuals),
            "dof": int(self.dof),
            "coordinates": "hessian, eigenvalues, correlation in theta = log(p/p_start)",
        }

    def table(self) -> str:
        """A plain-text table of the estimates."""
        head = f"{'parameter':<12} {'start':>12} {'estimate':>12} {'std err':>10}"
        if self.truth is not None:
            head += f" {'truth':>12} {'error %':>9}"
        lines = [head]
        for i, n in enumerate(self.names):
            line = (f"{n:<12} {self.start[i]:12.5g} {self.estimate[i]:12.6g} "
                    f"{self.std_error[i]:10.3g}")
            if self.truth is not None:
                line += f" {self.truth[i]:12.6g} {100 * self.rel_error[i]:+9.3f}"
            lines.append(line)
        lines.append(f"condition number of J^T J (theta): {self.condition_number:.3g}; "
                     f"rms residual {self.rms:.3g}; {self.message}")
        return "\n".join(lines)




def _report(problem: FitProblem, sol, truth_v, opt_name: str) -> FitResult:
    K = problem.n_params
    u = np.asarray(sol.value)
    theta = _squash_np(u[:K], np.asarray(problem.lo), np.asarray(problem.hi))
    r, J = residual_jacobian(problem, jnp.asarray(theta), jnp.asarray(u[K:]))
    r, J = np.asarray(r), np.asarray(J)
    H = J.T @ J
    if H.shape[0] > K:  # Schur complement: the information left after the window states
        Hss = H[K:, K:]
        H_red = H[:K, :K] - H[:K, K:] @ np.linalg.solve(Hss, H[K:, :K])
    else:
        H_red = H
    H_red = 0.5 * (H_red + H_red.T)
    eig = np.linalg.eigvalsh(H_red)
    cond = float(eig[-1] / eig[0]) if eig[0] > 0 else math.inf
    m = problem.n_observations + (r.size - problem.n_windows * problem.window * 4
                                  if problem.loss == "multiple_shooting" else 0)
    dof = m - J.shape[1]
    ssr = float(r @ r)
    sigma2 = ssr / dof
    try:
        cov_unit = np.linalg.inv(H_red) if eig[0] > 0 else np.linalg.pinv(H_red)
    except np.linalg.LinAlgError:
        cov_unit = np.linalg.pinv(H_red)
    d = np.sqrt(np.clip(np.diag(cov_unit), 0.0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov_unit / np.outer(d, d)
    est = np.asarray(problem.start) * np.exp(theta)
    rel_se = np.sqrt(sigma2) * d
    lo, hi = np.asarray(problem.lo), np.asarray(problem.hi)
    # the squashing approaches a bound only asymptotically: flag within 1 % of it
    at_bound = (np.abs(theta - lo) < AT_BOUND) | (np.abs(theta - hi) < AT_BOUND)
    ok = sol.result == optx.RESULTS.successful
    message = "converged" if bool(ok) else optx.RESULTS[sol.result]
    return FitResult(
        names=problem.labels, start=np.asarray(problem.start), estimate=est,
        truth=truth_v, rel_error=None if truth_v is None else est / truth_v - 1.0,
        params=_with_values(problem.base, problem.slots, est), theta=theta, hessian=H_red,
        eigenvalues=eig,
        condition_number=cond, sigma2=sigma2, std_error=rel_se * np.abs(est),
        rel_std_error=rel_se, rel_se_unit_noise=d, correlation=corr, at_bound=at_bound,
        cost=0.5 * ssr, rms=math.sqrt(ssr / m), success=bool(ok and np.all(np.isfinite(r))),
        message=str(message), n_steps=int(sol.stats["num_steps"]), loss=problem.loss,
        window=problem.window if problem.loss == "multiple_shooting" else None,
        optimizer=opt_name, n_samples=problem.n_samples, n_residuals=int(r.size), dof=dof)
