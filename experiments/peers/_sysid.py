"""SysIdentPy beside our RBF model, with the same information and a tuning budget.

SysIdentPy's NARX is multi-input single-output, so the four outputs get one FROLS model
each; to see what ours sees, output j's model takes the throttle and fuel *and the other
three outputs* as exogenous inputs (their past: lags 1..`xlag`), beside its own past
(lags 1..`ylag`). The four models then run free *jointly*: each step feeds every model
the others' predictions, not the measured outputs, as our free run does
(`fdi.predict_independent`). The lags, the polynomial degree, the basis and the term budget are
picked from a grid on the validation seed, by the mean scaled free-run MAE there, the rule and
the seed on which our model's lags and width were picked; the test seed is used only
after that choice. SysIdentPy's own defaults (`FROLS()`: ylag 2, xlag 2, polynomial
degree 2, 15 information values, its recursive least squares) and the single-output row
that sees only its own past are reported beside.

Both models see the data scaled by the training min/max (the scale of eq. 14) and start
their free run from the first `start` measured outputs.
"""

from __future__ import annotations

import dataclasses

import numpy as np

OUTPUTS = ("speed", "pressure", "temperature", "afr")
BASES = ("polynomial", "fourier")
ESTIMATORS = ("least_squares", "rls")
EXOGENOUS = ("outputs", "none")


@dataclasses.dataclass(frozen=True)
class Candidate:
    """One SysIdentPy configuration (the same for all four outputs).

    - `basis`: "polynomial" or "fourier" (`Fourier(n=2, ensemble=True)`); `degree` its
      degree (the highest product order of the regressors).
    - `ylag`, `xlag`: lags 1..ylag of the output, 1..xlag of every exogenous input.
    - `exogenous`: "outputs" (the other three outputs are inputs too) or "none".
    - `estimator`: "least_squares" or "rls" (SysIdentPy's `RecursiveLeastSquares()`,
      forgetting factor 0.98).
    - `n_info_values`: the most terms FROLS tries; AIC picks the number.
    """

    basis: str = "polynomial"
    degree: int = 2
    ylag: int = 2
    xlag: int = 1
    exogenous: str = "outputs"
    estimator: str = "least_squares"
    n_info_values: int = 20

    def __post_init__(self):
        for name, allowed in (("basis", BASES), ("estimator", ESTIMATORS),
                              ("exogenous", EXOGENOUS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name}={getattr(self, name)!r} is not one of {allowed}")
        for name, lo, hi in (("degree", 1, 3), ("ylag", 1, 2), ("xlag", 1, 2),
                             ("n_info_values", 1, 60)):
            v = getattr(self, name)
            if not (isinstance(v, int) and lo <= v <= hi):
                raise ValueError(f"{name} must be an integer in [{lo}, {hi}], got {v!r}")

    @property
    def max_lag(self) -> int:
        return max(self.ylag, self.xlag)

    def label(self) -> str:
        return (f"{self.basis} d{self.degree}, ylag {self.ylag}, xlag {self.xlag}, "
                f"exogenous {self.exogenous}, {self.estimator}, <= {self.n_info_values} terms")


# SysIdentPy's FROLS() defaults, given the same information as ours
DEFAULT = Candidate("polynomial", 2, 2, 2, "outputs", "rls", 15)
# one model per output that sees only its own past (a narrower setup, for reference)
OWN_PAST = Candidate("polynomial", 2, 2, 1, "none", "least_squares", 15)


def grid(quick: bool = False) -> tuple[Candidate, ...]:
    """The tuning grid, 12 candidates (`quick`: 5): polynomial degrees 1-3, lag pairs
    (ylag, xlag) (1, 1), (2, 1), (2, 2), term budgets 20 and 40, and the Fourier basis."""
    if quick:
        return (Candidate("polynomial", 1, 2, 1, n_info_values=20),
                Candidate("polynomial", 2, 2, 1, n_info_values=20),
                Candidate("polynomial", 2, 2, 1, n_info_values=40),
                Candidate("polynomial", 2, 2, 2, n_info_values=40),
                Candidate("fourier", 1, 2, 1, n_info_values=20))
    return (Candidate("polynomial", 1, 2, 1, n_info_values=20),
            *(Candidate("polynomial", 2, yl, xl, n_info_values=t)
              for yl, xl in ((1, 1), (2, 1), (2, 2)) for t in (20, 40)),
            Candidate("polynomial", 3, 2, 1, n_info_values=20),
            Candidate("polynomial", 3, 2, 1, n_info_values=40),
            Candidate("polynomial", 3, 2, 2, n_info_values=40),
            Candidate("fourier", 1, 2, 1, n_info_values=20),
            Candidate("fourier", 2, 2, 1, n_info_values=20))


def _exog(cand: Candidate, u, y, j: int):
    if cand.exogenous == "none":
        return np.asarray(u, float)
    others = [i for i in range(y.shape[1]) if i != j]
    return np.concatenate([np.asarray(u, float), np.asarray(y, float)[:, others]], axis=1)


def fit(cand: Candidate, u, y) -> list:
    """One FROLS model per output on already-scaled `u` (N, n_u), `y` (N, n_y)."""
    from sysidentpy.basis_function import Fourier, Polynomial
    from sysidentpy.model_structure_selection import FROLS
    from sysidentpy.parameter_estimation import LeastSquares, RecursiveLeastSquares

    u, y = np.asarray(u, float), np.asarray(y, float)
    models = []
    for j in range(y.shape[1]):
        x = _exog(cand, u, y, j)
        basis = (Polynomial(degree=cand.degree) if cand.basis == "polynomial"
                 else Fourier(n=2, degree=cand.degree, ensemble=True))
        est = LeastSquares() if cand.estimator == "least_squares" else RecursiveLeastSquares()
        m = FROLS(order_selection=True, n_info_values=cand.n_info_values, ylag=cand.ylag,
                  xlag=[list(range(1, cand.xlag + 1))] * x.shape[1], info_criteria="aic",
                  estimator=est, basis_function=basis, model_type="NARMAX")
        m.fit(X=x, y=y[:, j:j + 1])
        models.append(m)
    return models


def free_run(models, cand: Candidate, u, y0, *, bound: float = 1e3) -> np.ndarray:
    """The joint free run of the output models from the first rows `y0` (start, n_y):
    at step k every model gets its own and (if `cand.exogenous == "outputs"`) the other
    models' predictions at k−1, k−2, never a measured output after `y0`. Each step is
    SysIdentPy's own one-step prediction (`predict(..., steps_ahead=1)`) on the last
    `max_lag` + 1 rows. Rows after a step leaves |ŷ| <= `bound` (scaled units) are NaN.

    **Returns:** ŷ (N, n_y), scaled units; the first `start` rows are `y0`'s.
    """
    u = np.asarray(u, float)
    y0 = np.asarray(y0, float)
    n, start, L = u.shape[0], y0.shape[0], cand.max_lag
    if start < L:
        raise ValueError(f"y0 must have at least max_lag = {L} rows, got {start}")
    pred = np.full((n, len(models)), np.nan)
    pred[:start] = y0
    for k in range(start, n):
        lo = k - L
        for j, m in enumerate(models):
            x = _exog(cand, u[lo:k + 1], pred[lo:k + 1], j)
            p = m.predict(X=x, y=pred[lo:k + 1, j:j + 1], steps_ahead=1)
            pred[k, j] = float(np.asarray(p).reshape(-1)[-1])
        if not np.all(np.isfinite(pred[k])) or np.any(np.abs(pred[k]) > bound):
            pred[k:] = np.nan
            break
    return pred


def free_run_mae(pred, y, lo, hi, start: int) -> dict:
    """Mean |y − ŷ| per output over rows k >= `start`, scaled by the training range
    (eq. 14); a run that diverged or left the data's range (MAE >= 1) is None, as in
    the selection of our model."""
    e = np.abs(np.asarray(pred, float) - np.asarray(y, float))[start:] / (hi - lo)
    with np.errstate(all="ignore"):
        m = e.mean(0)
    return {o: (float(v) if np.isfinite(v) and v < 1.0 else None) for o, v in zip(OUTPUTS, m)}


def score(mae: dict) -> float:
    """The selection score: the mean over outputs, infinite if one diverged."""
    return float(np.mean(list(mae.values()))) if None not in mae.values() else np.inf


def _terms(models) -> list:
    out = []
    for o, m in zip(OUTPUTS, models):
        out.append({"output": o, "n_terms": int(m.n_terms)})
    return out


def tune(cands, train, val, *, start: int, lo, hi) -> tuple[int, list, list]:
    """Fit every candidate on `train` = (u, y) and score its joint free run on `val`
    (scaled data). **Returns:** `(best index, models of the best, records)`."""
    records, best, best_models = [], None, None
    for i, c in enumerate(cands):
        models = fit(c, *train)
        pred = free_run(models, c, val[0], val[1][:start])
        mae = free_run_mae(lo + pred * (hi - lo), lo + val[1] * (hi - lo), lo, hi, start)
        records.append({"candidate": dataclasses.asdict(c), "label": c.label(),
                        "mae_scaled_validation": mae, "score": score(mae)})
        if best is None or score(mae) < records[best]["score"]:
            best, best_models = i, models
    return best, best_models, records


def rows(data: dict, lo, hi, start: int, *, quick: bool = False,
         seeds: dict | None = None) -> dict:
    """SysIdentPy tuned (on `data["val"]`), at its defaults and with its own past only,
    scored on `data["test"]`, which only the chosen candidates see.

    **Arguments:** `data` {"train", "val", "test"}: (u (N, 2), y (N, 4)) in original units;
    `lo`, `hi` (4,): the output scale (eq. 14); `start`: the free runs start from this
    many measured rows; `seeds`: the seeds of the three, recorded.

    **Returns:** a JSON-ready dict: `tuned`, `default`, `own_past_only` (each `mae` per
    output on the test data, `setup`, `terms`), `tuning` (the grid with each candidate's
    validation MAE, the chosen one, the seeds), `test_prediction` (original units).
    """
    for k in ("train", "val", "test"):
        if k not in data:
            raise ValueError(f"data must have 'train', 'val' and 'test', missing {k!r}")
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    u_lo, u_hi = np.asarray(data["train"][0]).min(0), np.asarray(data["train"][0]).max(0)
    scaled = {k: ((np.asarray(u, float) - u_lo) / (u_hi - u_lo),
                  (np.asarray(y, float) - lo) / (hi - lo)) for k, (u, y) in data.items()}
    cands = grid(quick)
    if max(c.max_lag for c in (*cands, DEFAULT, OWN_PAST)) > start:
        raise ValueError(f"every candidate's lags must be <= start = {start}")
    best, models, records = tune(cands, scaled["train"], scaled["val"], start=start,
                                 lo=lo, hi=hi)
    y_te = np.asarray(data["test"][1], float)

    def on_test(c, ms):
        pred = lo + free_run(ms, c, scaled["test"][0], scaled["test"][1][:start]) * (hi - lo)
        return pred, free_run_mae(pred, y_te, lo, hi, start)

    pred_t, mae_t = on_test(cands[best], models)
    out = {"tuned": {"mae": mae_t, "setup": dataclasses.asdict(cands[best]),
                     "label": cands[best].label(), "terms": _terms(models)}}
    for name, c in (("default", DEFAULT), ("own_past_only", OWN_PAST)):
        ms = fit(c, *scaled["train"])
        out[name] = {"mae": on_test(c, ms)[1], "setup": dataclasses.asdict(c),
                     "label": c.label(), "terms": _terms(ms)}
    seeds = seeds or {}
    out["tuning"] = {
        "seed": seeds.get("val"), "test_seed": seeds.get("test"),
        "rule": "mean over outputs of the scaled free-run MAE on the validation seed (a "
                "diverged run scores infinity), as for our model",
        "tuned": ["basis", "degree", "ylag", "xlag", "n_info_values"],
        "n_candidates": len(cands), "chosen": best, "candidates": records}
    out["test_prediction"] = pred_t
    return out


def compare(model, data: dict, *, quick: bool = False, seeds: dict | None = None) -> dict:
    """`rows` against our `model` (an `fdi.NARXModel`, whose output scale and lags set
    SysIdentPy's) on `data["test"]`.

    **Returns:** `rows`' dict plus `ours_mae`, `ours_lower_on` (the outputs where ours has
    the lower MAE, per SysIdentPy row), `setup`, `predictions` (test seed, original
    units).
    """
    import fdi

    lo, hi = np.asarray(model.y_scaler.lo), np.asarray(model.y_scaler.hi)
    start = int(model.max_lag)
    r = rows(data, lo, hi, start, quick=quick, seeds=seeds)
    u_te, y_te = data["test"]
    pred_o = np.asarray(fdi.predict_independent(model, u_te, y_te))
    mae_o = free_run_mae(pred_o, y_te, lo, hi, start)

    def lower(theirs):
        return [o for o in OUTPUTS if theirs[o] is None or mae_o[o] < theirs[o]]

    return {
        "status": "ok",
        **{k: r[k] for k in ("tuned", "default", "own_past_only")},
        "ours_mae": mae_o,
        "ours_lower_on": {k: lower(r[k]["mae"]) for k in ("tuned", "default",
                                                           "own_past_only")},
        "tuning": r["tuning"],
        "setup": {"selection": "FROLS, AIC", "structure": "one MISO NARX per output; "
                  "exogenous 'outputs': the other three outputs' past as inputs, free run "
                  "joint (every model fed the others' predictions)",
                  "scaling": "training min/max (eq. 14)", "free_run_from": start,
                  "seeds": seeds or {}},
        "predictions": {"ours": pred_o, "sysidentpy": r["test_prediction"]},
    }
