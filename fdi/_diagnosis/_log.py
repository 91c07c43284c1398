"""Diagnose a recorded engine log: the detector on the log, optionally adapted to the
engine on a fault-free commissioning stretch at its start, and the alarm events with the
fault each one names.

**Commissioning.** With `commission_s` = S > 0 the first S seconds are taken as fault-free
operation of the user's engine. The detector runs `diagnose_adaptive` with `learn` = the
commissioning samples: during them the output-layer correction of the independent model
is fitted by RLS and no alarm is raised; afterwards it keeps adapting online with
forgetting λ, frozen while an alarm is up, while any channel is outside its band and for
`hold_off` samples after an alarm (`fdi.Adaptation`). With S = 0 the detector runs as
trained (`diagnose`). The comparison behind this choice is in `docs/howto/diagnose.md`.

**Events.** An event is a maximal run of alarm samples, runs closer than `merge_gap_s`
merged into one. Its fault is the class the isolation decided most often over the
event's samples (`unknown` if it decided none); its share is the fraction of the event's
samples decided as that class.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import equinox as eqx
import numpy as np

import mvem_jax as mj

from .._detection._detector import Detector, diagnose
from .._labels import FAULT_CLASSES
from ._adapt import Adaptation, diagnose_adaptive
from ._estimate import estimate_fault
from ._log_checks import check_log, commission_samples

# the adaptation after commissioning (its `learn` becomes the commissioning samples)
COMMISSION_ADAPTATION = {"forgetting": 0.999, "hold_off": 50, "p0": 10.0,
                         "features": "output_layer"}
_diagnose = eqx.filter_jit(diagnose)
_diagnose_adaptive = eqx.filter_jit(diagnose_adaptive)


@dataclasses.dataclass(frozen=True)
class LogEvent:
    """One alarm event: samples [start, stop) of the log."""

    start: int
    stop: int
    start_s: float
    end_s: float | None  # None: the alarm is still up at the end of the log
    fault: str  # one of `mj.FAULT_NAMES` or "unknown"
    share: float  # fraction of the event's samples decided as `fault`

    def summary(self) -> dict:
        return {"start_s": self.start_s, "end_s": self.end_s, "fault": self.fault,
                "share": self.share}


@dataclasses.dataclass(frozen=True)
class LogDiagnosis:
    """The detector's per-sample outputs on a log (N samples) and its events.

    Arrays (NumPy): `time_s` (N,) [s]; `u` (N, 2) throttle [deg] and fuel command
    [kg/s]; `y` (N, 4) measured outputs and `y_hat` (N, 4) the (corrected) model
    prediction in their units (rpm, bar, K, -); `raw`, `filtered` (N, 4) residuals in the
    detector's units (scaled, eq. 14); `alarm` (N,); `flags` (N, 4); `scores_filtered`
    (N, 7) the filtered class scores; `decision` (N,) the isolated class (0 = none);
    `frozen` (N,) where the adaptation did not update (all True without commissioning).
    """

    time_s: np.ndarray
    u: np.ndarray
    y: np.ndarray
    y_hat: np.ndarray
    raw: np.ndarray
    filtered: np.ndarray
    alarm: np.ndarray
    flags: np.ndarray
    scores_filtered: np.ndarray
    decision: np.ndarray
    frozen: np.ndarray
    dt: float
    commission_samples: int
    adaptation: Adaptation | None
    events: tuple[LogEvent, ...]

    @property
    def n_samples(self) -> int:
        return int(self.time_s.shape[0])

    @property
    def first_alarm_s(self) -> float | None:
        k = np.flatnonzero(self.alarm)
        return float(self.time_s[k[0]]) if k.size else None


def log_events(alarm, decision, time_s, dt: float, *, merge_gap_s: float = 1.0
               ) -> tuple[LogEvent, ...]:
    """The alarm events of a log (module docstring)."""
    alarm = np.asarray(alarm, bool)
    decision = np.asarray(decision, int)
    gap = int(round(float(merge_gap_s) / dt))
    k_on = np.flatnonzero(alarm & ~np.concatenate([[False], alarm[:-1]]))
    k_off = np.flatnonzero(alarm & ~np.concatenate([alarm[1:], [False]])) + 1
    runs: list[list[int]] = []
    for a, b in zip(k_on.tolist(), k_off.tolist()):
        if runs and a - runs[-1][1] < gap:
            runs[-1][1] = b
        else:
            runs.append([a, b])
    n = alarm.shape[0]
    out = []
    for a, b in runs:
        d = decision[a:b]
        counts = np.bincount(d, minlength=len(FAULT_CLASSES))
        if counts[1:].sum() == 0:
            fault, share = "unknown", float(counts[0] / (b - a))
        else:
            c = int(np.argmax(counts[1:])) + 1
            fault, share = FAULT_CLASSES[c], float(counts[c] / (b - a))
        end = None if b >= n else float(time_s[b])
        out.append(LogEvent(a, b, float(time_s[a]), end, fault, share))
    return tuple(out)


def diagnose_log(det: Detector, log: Mapping, *, dt: float = 0.1, commission_s: float = 0.0,
                 adaptation: Adaptation | None = None, merge_gap_s: float = 1.0
                 ) -> LogDiagnosis:
    """Run the detector on a recorded log (module docstring).

    **Arguments:**
    - `det`: a trained `Detector`; `dt` [s]: its sample period (the log's must match).
    - `log`: the columns (`fdi._diagnosis._log_checks.LOG_COLUMNS`), e.g. from
      `mvem_jax.read_log`; other columns are ignored.
    - `commission_s` [s] (>= 0): the fault-free commissioning stretch at the log's start.
    - `adaptation`: the settings of the adaptation after commissioning (its `learn` is
      replaced by the commissioning samples); default `COMMISSION_ADAPTATION`
      (forgetting 0.999, hold-off 50 samples, p0 10, output-layer features).
    - `merge_gap_s` [s]: alarm runs closer than this form one event.

    **Returns:** a `LogDiagnosis`. **Raises:** `LogError` (a `ValueError`) naming the
    column or row of a log the detector cannot read (`check_log`).
    """
    dt = float(dt)
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a finite number > 0, got {dt!r}")
    if not (math.isfinite(float(merge_gap_s)) and merge_gap_s >= 0):
        raise ValueError(f"merge_gap_s must be a finite number >= 0, got {merge_gap_s!r}")
    t, u, y = check_log(log, det, dt=dt, commission_s=commission_s)
    n_comm = commission_samples(commission_s, dt)
    dtype = det.model.net.weights.dtype
    ua, ya = np.asarray(u, dtype), np.asarray(y, dtype)
    if adaptation is None:
        adaptation = Adaptation(**COMMISSION_ADAPTATION)
    if n_comm > 0:
        ad = Adaptation(adaptation.forgetting, adaptation.hold_off, n_comm, adaptation.p0,
                        adaptation.features)
        d = _diagnose_adaptive(det, ad, ua, ya)
        frozen = np.asarray(d.frozen)
    else:
        ad = None
        d = _diagnose(det, ua, ya)
        frozen = np.ones(t.shape[0], bool)
    alarm, decision = np.asarray(d.alarm), np.asarray(d.decision)
    events = log_events(alarm, decision, t, dt, merge_gap_s=merge_gap_s)
    return LogDiagnosis(time_s=t, u=u, y=y, y_hat=np.asarray(d.y_hat), raw=np.asarray(d.raw),
                        filtered=np.asarray(d.filtered), alarm=alarm,
                        flags=np.asarray(d.flags), scores_filtered=np.asarray(d.scores_filtered),
                        decision=decision, frozen=frozen, dt=dt, commission_samples=n_comm,
                        adaptation=ad, events=events)


def estimate_events(diag: LogDiagnosis, params: mj.EngineParams | None = None,
                    controller: mj.Controller | None = None, *, max_window_s: float = 10.0,
                    end_trim_s: float = 1.5) -> list[dict | None]:
    """The size of each named event's fault by `estimate_fault` (start from the measured
    outputs, the record's fuel command, the onset profiled within 1 s of the alarm's
    start), with its 95 % interval; `None` for an `unknown` event or one the estimate
    cannot be made for (too short, too near the log's start).

    `params`, `controller`: the engine model and ECU (default: the nominal engine and the
    paper's ECU); the fitted window starts at the alarm and is at most `max_window_s`
    long, and ends `end_trim_s` before the alarm does (the alarm outlasts the fault by
    the residual filter's settling, about 1 s at μ = 0.9).
    """
    if params is None:
        params = mj.EngineParams()
    if controller is None:
        controller = mj.Controller(mj.calibrate_feedforward(params), mj.paper_gains())
    out: list[dict | None] = []
    t0 = float(diag.time_s[0])
    for ev in diag.events:
        if ev.fault == "unknown":
            out.append(None)
            continue
        end = ev.start_s + float(max_window_s)
        if ev.end_s is not None:
            end = min(end, ev.end_s - float(end_trim_s))
        try:
            est = estimate_fault(params, controller, diag.u[:, 0], diag.y, ev.fault,
                                 ev.start_s, end, dt=diag.dt, t0=t0,
                                 fuel_kg_s=diag.u[:, 1], decisions=diag.decision,
                                 start="measured", estimate_onset=True)
        except ValueError:
            out.append(None)
            continue
        m, s = float(est.magnitude), float(est.magnitude_std)
        if not (math.isfinite(m) and math.isfinite(s)):
            out.append(None)
            continue
        out.append({"magnitude": m, "std": s, "ci95": [m - 1.96 * s, m + 1.96 * s],
                    "onset_s": float(est.onset_s), "window_s": [ev.start_s, end],
                    "converged": bool(est.success)})
    return out


def log_false_alarm(calibration: Mapping | None, n_samples: int, n_commission: int,
                    dt: float) -> dict:
    """What the detector's false-alarm statement covers for a log of `n_samples` samples
    (`calibration`: `BandCalibration.summary()` as saved with the detector, or None)."""
    if not calibration or calibration.get("run_bound") is None:
        return {"covered": False, "why_not": "the detector carries no per-run false-alarm "
                "statement (no conformal calibration at the calibration maximum)"}
    W, L = int(calibration["warmup"]), int(calibration["run_length_samples"])
    out = {"per_run_bound": float(calibration["run_bound"]),
           "covered_run_samples": [W + 1, L], "covered_run_s": [(W + 1) * dt, L * dt],
           "n_samples": int(n_samples),
           "applies_to": "fault-free runs of the calibration closed loop (the simulator's "
                         "engine, ECU, noise and schedules), started as the calibration "
                         "runs were; not another engine"}
    if n_commission > 0:
        out.update(covered=False, why_not="commissioning adapted the detector to this engine "
                   "and log: the statement was proven for the trained detector unadapted")
    elif not W < n_samples <= L:
        out.update(covered=False, why_not=f"the log has {n_samples} samples; the statement "
                   f"covers runs of {W + 1}..{L} samples")
    else:
        out.update(covered=True, statement=f"P(any false alarm in a fault-free run of at most "
                   f"{L} samples) <= {calibration['run_bound']:.3g}, for the closed loop of "
                   "the calibration runs")
    return out


