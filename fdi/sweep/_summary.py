"""The summary of a sweep from streaming aggregates: per fault and magnitude the detection
probability, delays, rates and isolation; per fault the minimum detectable fault and the
ROC; the confusion matrix; with an `EngineSpec`, the fleet's fault-free FAR.

`SummaryAccumulator` takes the results chunk by chunk (any chunk size, in scenario order)
and keeps only per-cell counts and sums (a cell is one fault and one signed magnitude),
the histogram of the detection delays of each cell (its distinct values are bounded by the
samples per scenario, so the 90th percentile is exact), the ROC counts per fault and the
confusion counts: its memory does not grow with the number of scenarios. `protocol`
states how every number is computed.
"""

from __future__ import annotations

import collections
import math
from typing import Any

import numpy as np

import mvem_jax as mj

from .._scoring._roc import minimum_detectable_fault, roc_auc, tdr_at_far
from ._engine import EngineSpec
from ._grid import ScenarioGrid, SweepSpec

MAX_FAILED_LISTED = 1000  # the summary lists the first failed scenarios (all are counted)
MDF_MIN_DETECTED, MDF_MAX_FAR = 0.9, 0.01  # fdi.minimum_detectable_fault's defaults


def _none(x):
    x = float(x)
    return None if math.isnan(x) or math.isinf(x) else x


def _ratio(a, b):
    return float(a) / float(b) if b > 0 else None


def mag_key(m: float) -> str:
    """The key of a magnitude in the summary's `per_fault[NAME]`."""
    return repr(float(m))


def mdf_value(mdf: float | None, tried) -> float | dict:
    """The summary's `mdf`: a number when a smaller magnitude than the MDF was tried and
    missed (the MDF is bracketed), else an explicit bound, never a bare null:

    - `{"value": null, "bound": "below", "smallest_tried": x}`: even the smallest |f|
      tried passes, so the MDF is at most x;
    - `{"value": null, "bound": "above", "largest_tried": x}`: no |f| tried passes;
    - `{"value": null, "bound": "untested"}`: no ok scenario with a fault at all.
    """
    tried = sorted({abs(float(m)) for m in tried if m != 0})
    if not tried:
        return {"value": None, "bound": "untested"}
    if mdf is None:
        return {"value": None, "bound": "above", "largest_tried": tried[-1]}
    if float(mdf) <= tried[0]:
        return {"value": None, "bound": "below", "smallest_tried": tried[0]}
    return float(mdf)


_SUMS = ("n", "n_failed", "n_ok", "n_detected_scen", "n_isolated", "n_success",
         "n_faulty", "n_detected", "n_fault_free", "n_false_alarms", "isolation_correct",
         "isolation_detected")


class SummaryAccumulator:
    """Streaming aggregates of a sweep (module docstring): `add` each chunk's results in
    scenario order, then `summary()`.

    **Arguments:** the `grid` and `spec` of the sweep, and its `engine` (an `EngineSpec`,
    or None: no fleet block).
    """

    def __init__(self, grid: ScenarioGrid, spec: SweepSpec, engine: EngineSpec | None = None):
        self.grid, self.spec, self.engine = grid, spec, engine
        self.cells: dict[tuple[int, float], dict] = {}
        for fi, m in sorted({(int(f), float(m)) for f, m in
                             _unique_pairs(grid.fault, grid.magnitude)}):
            self.cells[(fi, m)] = dict.fromkeys(_SUMS, 0) | {"delays": collections.Counter()}
        n_roc = len(spec.roc_scales)
        self.roc = {fi: {"det": np.zeros(n_roc, np.int64), "fa": np.zeros(n_roc, np.int64),
                         "n_faulty": 0, "n_free": 0} for fi, _ in self.cells}
        self.confusion = np.zeros((len(mj.FAULT_NAMES) + 1,) * 2, np.int64)
        self.n_scenarios = self.n_failed = 0
        self.failed: list[int] = []
        # the fault-free samples of every ok scenario (the fleet's FAR)
        self.free = {"n_fault_free": 0, "n_false_alarms": 0, "worst_far": -1.0,
                     "worst_scenario": None, "n_ok": 0}

    def add(self, index: np.ndarray, res: dict) -> None:
        """The results `res` (fields of `ScenarioResult`, leading axis R) of the scenarios
        `index` (ascending, following the previous call's)."""
        fault = np.asarray(self.grid.fault)[index]
        mag = np.asarray(self.grid.magnitude)[index]
        ok = np.asarray(res["ok"]).astype(bool)
        det = np.asarray(res["detected"]).astype(bool)
        far = np.asarray(res["far"], float)
        self.n_scenarios += int(ok.size)
        bad = np.asarray(index)[~ok]
        self.n_failed += int(bad.size)
        self.failed.extend(int(i) for i in bad[:MAX_FAILED_LISTED - len(self.failed)])
        self.confusion += np.asarray(res["confusion"])[ok].sum(0).astype(np.int64)
        isum = lambda key, sel: int(np.asarray(res[key])[sel].sum())
        fr = self.free
        fr["n_ok"] += int(ok.sum())
        fr["n_fault_free"] += isum("n_fault_free", ok)
        fr["n_false_alarms"] += isum("n_false_alarms", ok)
        far_ok = np.where(ok & np.isfinite(far), far, -np.inf)
        if far_ok.size and far_ok.max() > fr["worst_far"]:  # the first of equal worst ones
            j = int(np.argmax(far_ok))
            fr["worst_far"], fr["worst_scenario"] = float(far_ok[j]), int(index[j])
        for (fi, m), cell in self.cells.items():
            c = (fault == fi) & (mag == m)
            if not c.any():
                continue
            g = c & ok
            cell["n"] += int(c.sum())
            cell["n_failed"] += int((c & ~ok).sum())
            cell["n_ok"] += int(g.sum())
            cell["n_detected_scen"] += int(det[g].sum())
            cell["n_isolated"] += int(np.asarray(res["isolated"])[g].astype(bool).sum())
            # fdi.minimum_detectable_fault's success: detected at a FAR <= max_far
            cell["n_success"] += int((det[g] & (far[g] <= MDF_MAX_FAR)).sum())
            for key in _SUMS[6:]:
                cell[key] += isum(key, g)
            delays = np.asarray(res["delay_s"], float)[g][det[g]]
            delays = delays[np.isfinite(delays)]
            cell["delays"].update(delays.tolist())
            if m != 0:
                r = self.roc[fi]
                r["det"] += np.asarray(res["roc_detected"])[g].sum(0).astype(np.int64)
                r["fa"] += np.asarray(res["roc_false_alarms"])[g].sum(0).astype(np.int64)
                r["n_faulty"] += isum("n_faulty", g)
                r["n_free"] += isum("n_fault_free", g)

    def _mdf(self, fi: int, sign: int | None):
        """`fdi.minimum_detectable_fault` over the cell counts of fault `fi` (one row per
        ok scenario, rebuilt from the counts: detected & FAR ok, or not)."""
        mags, succ = [], []
        for (f, m), cell in self.cells.items():
            if f != fi or m == 0 or (sign is not None and np.sign(m) != sign):
                continue
            mags += [m] * cell["n_ok"]
            succ += [True] * cell["n_success"] + [False] * (cell["n_ok"] - cell["n_success"])
        if not mags:
            return None, []
        mdf = minimum_detectable_fault(np.asarray(mags), np.asarray(succ),
                                           np.zeros(len(mags)), min_detected=MDF_MIN_DETECTED,
                                           max_far=MDF_MAX_FAR)
        return mdf, sorted(set(mags))

    def per_fault(self) -> dict:
        """The summary's `per_fault` tables (one per fault of the grid)."""
        scales = np.asarray(self.spec.roc_scales)
        out: dict[str, Any] = {}
        for fi in sorted({f for f, _ in self.cells}):
            table: dict[str, Any] = {}
            mags = sorted(m for f, m in self.cells if f == fi)
            for m in mags:
                c = self.cells[(fi, m)]
                delays = np.repeat(np.asarray(list(c["delays"].keys()), float),
                                   np.asarray(list(c["delays"].values()), np.int64))
                delays.sort()
                table[mag_key(m)] = {
                    "magnitude": m, "n": c["n"], "n_failed": c["n_failed"],
                    "detection_probability": (c["n_detected_scen"] / c["n_ok"]
                                              if c["n_ok"] else None),
                    "mean_delay_s": float(delays.mean()) if delays.size else None,
                    "p90_delay_s": float(np.percentile(delays, 90)) if delays.size else None,
                    "tdr": _ratio(c["n_detected"], c["n_faulty"]),
                    "far": _ratio(c["n_false_alarms"], c["n_fault_free"]),
                    "isolation_accuracy": _ratio(c["isolation_correct"],
                                                 c["isolation_detected"]),
                    "isolated_fraction": (c["n_isolated"] / c["n_ok"]
                                          if c["n_ok"] and m != 0 else None),
                }
            mdf, tried = self._mdf(fi, None)
            signed = {}
            for name, sign in (("positive", 1), ("negative", -1)):
                s_mdf, s_tried = self._mdf(fi, sign)
                signed[name] = mdf_value(s_mdf, s_tried)
            r = self.roc[fi]
            auc = roc = None
            if r["n_faulty"] > 0 and r["n_free"] > 0:
                far_c, tdr_c = r["fa"] / r["n_free"], r["det"] / r["n_faulty"]
                auc = float(roc_auc(far_c, tdr_c))
                roc = {"scale": [_none(s) for s in scales], "far": far_c.tolist(),
                       "tdr": tdr_c.tolist(),
                       "tdr_at_far_1pct": float(tdr_at_far(far_c, tdr_c, 0.01))}
            table.update(magnitudes=mags, mdf=mdf_value(mdf, tried), mdf_by_sign=signed,
                         auc=auc, roc=roc)
            out[mj.FAULT_NAMES[fi]] = table
        return out

    def fleet(self) -> dict:
        """The summary's `fleet` block: the fleet's fault-free FAR, pooled over the
        fault-free samples of every ok scenario, and the worst scenario's."""
        fr = self.free
        worst = fr["worst_scenario"]
        return {
            "engine": self.engine.as_dict(),
            "n_engines": self.n_scenarios,
            "far_fault_free": _ratio(fr["n_false_alarms"], fr["n_fault_free"]),
            "far_fault_free_worst": None if worst is None else fr["worst_far"],
            "far_fault_free_worst_scenario": worst,
            "n_fault_free_samples": fr["n_fault_free"],
            "n_false_alarms": fr["n_false_alarms"],
            "definition": "one engine per scenario (its plant); far_fault_free = false "
                          "alarms / scored fault-free samples, pooled over every ok "
                          "scenario (the fault-free samples of the faulty scenarios "
                          "included); far_fault_free_worst = the largest per-scenario FAR "
                          "(its scenario index)",
        }

    def summary(self) -> dict:
        """The per-fault tables, the confusion matrix, the counts and the protocol; with
        an `engine`, the `fleet` block too."""
        counts = self.confusion
        col = counts.sum(0, keepdims=True)
        conf = np.where(col > 0, counts / np.maximum(col, 1), np.nan)
        extra = {} if self.engine is None else {"fleet": self.fleet()}
        return {"per_fault": self.per_fault()} | extra | {
            "confusion": {"labels": ["no_fault", *mj.FAULT_NAMES],
                          "matrix": [[_none(v) for v in row] for row in conf],
                          "counts": counts.astype(int).tolist(),
                          "definition": "C[i][j] = fraction of scored samples of true class "
                                        "j decided as class i (columns sum to 1), pooled "
                                        "over every ok scenario"},
            "n_scenarios": self.n_scenarios,
            "n_failed": self.n_failed,
            "failed_scenarios": self.failed,
            "protocol": protocol(self.spec),
        }


def _unique_pairs(fault, mag):
    pairs = np.stack([np.asarray(fault, float), np.asarray(mag, float)], 1)
    return [tuple(p) for p in np.unique(pairs, axis=0)]


def protocol(spec: SweepSpec) -> dict:
    """How the summary's numbers are computed, in words, with the spec's warm-up, grace
    and sampling."""
    return {
        "n_samples": spec.n_samples, "dt_s": spec.dt, "warmup_samples": spec.warmup,
        "grace_samples": spec.grace,
        "rates": "per sample, pooled over the scenarios of a cell (sums of counts, then the "
                 "ratio); TDR over scored faulty samples, FAR over scored fault-free "
                 "samples (not in the warm-up, not in the grace window)",
        "detection": "per scenario: an alarm in [k_on, k_off + grace); delay = first such "
                     "alarm - k_on; detection_probability = fraction of ok scenarios "
                     "detected; magnitude 0 (no fault): an alarm in the nominal window, "
                     "i.e. a false detection",
        "delays": "mean and 90th percentile (linear) over the detected ok scenarios",
        "isolation": "isolation_accuracy = decided true class / alarmed faulty samples, "
                     "pooled; isolated = the true class is the unique most frequent "
                     "decision over the alarmed fault samples",
        "mdf": "smallest |f| with >= 90 % of its ok scenarios detected at a per-scenario "
               "FAR <= 1 % (fdi.minimum_detectable_fault), over schedules and seeds; "
               "mdf_by_sign for each sign alone. A number when a smaller |f| was tried and "
               "missed; else {value: null, bound: 'below', smallest_tried: x} (even the "
               "smallest |f| tried passes: the MDF is at most x), {value: null, bound: "
               "'above', largest_tried: x} (no |f| tried passes) or {value: null, bound: "
               "'untested'} (no ok faulty scenario)",
        "roc": "alarm = s(k) > alpha, s the band exceedance held for the detector's "
               "n_consecutive samples (alpha = 1 is the detector itself); per-sample "
               "TDR/FAR pooled over the fault's non-zero magnitudes; AUC by the trapezoid "
               "rule with (0,0) and (1,1) added",
        "failed": "status failed = the rollout failed (solver, stalled engine) or a "
                  "non-finite value; left out of every average and counted in n_failed",
    }


def summarise(grid: ScenarioGrid, res: dict, spec: SweepSpec,
              engine: EngineSpec | None = None) -> dict:
    """The summary (`SummaryAccumulator.summary`) from the results of every scenario
    (index order); failed scenarios are counted, not averaged."""
    acc = SummaryAccumulator(grid, spec, engine)
    acc.add(np.arange(grid.size), res)
    return acc.summary()
