"""`mvem-fdi diagnose`: a saved detector on a recorded engine log (`fdi.diagnose_log`),
optionally adapted on a fault-free commissioning stretch at the log's start; writes
`diagnosis.json` (events, first alarm, false-alarm coverage), `diagnosis.csv` (per sample)
and `diagnosis.png`, all or none, and nothing at all for a log it cannot read."""

from __future__ import annotations

import argparse
import csv
import io
import json
from pathlib import Path

import numpy as np

import fdi
import mvem_jax as mj

from ._argtypes import real
from ._runtime import configure

FILES = ("diagnosis.json", "diagnosis.csv", "diagnosis.png")


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register `mvem-fdi diagnose` on an `argparse` subparsers object."""
    d = subparsers.add_parser(
        "diagnose", help="run a saved detector on a recorded engine log",
        description="Run a detector saved by `mvem-fdi train` on a recorded log (the "
                    "columns `simulate` writes: time_s, throttle_deg, fuel_kg_s (the ECU's "
                    "fuel command), speed_rpm, pressure_bar, temperature_k, afr; others are "
                    "ignored). With --commission-s S the first S seconds are taken as "
                    "fault-free operation of this engine: the detector adapts to it there "
                    "(online output-layer correction, fdi.diagnose_adaptive), raises no "
                    "alarm there, and keeps adapting afterwards except while an alarm is "
                    "up. Writes diagnosis.json, diagnosis.csv and diagnosis.png into --out; "
                    "a log it cannot read gives a one-line error and writes nothing.")
    d.add_argument("--data", required=True, help="the log, FILE.csv or FILE.npz")
    d.add_argument("--detector", required=True, help="folder written by `mvem-fdi train`")
    d.add_argument("--out", required=True, help="output directory (created if missing)")
    d.add_argument("--commission-s", type=real(0.0), default=0.0,
                   help="seconds of fault-free commissioning at the log's start (>= 0)")
    d.add_argument("--merge-gap-s", type=real(0.0), default=1.0,
                   help="alarm runs closer than this many seconds form one event")
    d.add_argument("--no-estimate", action="store_true",
                   help="skip the fault-size estimate of each event (fdi.estimate_fault)")
    d.set_defaults(func=run)
    return d


def _check_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {str(out)!r} exists and is not a directory")
    clash = [f for f in FILES if (out / f).exists()]
    if clash:
        raise ValueError(f"--out {str(out)!r} already holds {clash}; choose an empty folder")


def _columns(diag: fdi.LogDiagnosis) -> dict[str, np.ndarray]:
    cols = {"time_s": diag.time_s}
    for i, o in enumerate(mj.OUTPUT_NAMES):
        cols[f"y_hat_{o}"] = diag.y_hat[:, i]
    for i, o in enumerate(mj.OUTPUT_NAMES):
        cols[f"residual_{o}"] = diag.raw[:, i]
    for i, o in enumerate(mj.OUTPUT_NAMES):
        cols[f"filtered_{o}"] = diag.filtered[:, i]
    cols["alarm"] = diag.alarm.astype(int)
    cols["decision"] = np.array([fdi.FAULT_CLASSES[k] for k in diag.decision])
    for j, c in enumerate(fdi.FAULT_CLASSES):
        cols[f"score_{c}"] = diag.scores_filtered[:, j]
    cols["adapting"] = (~diag.frozen).astype(int)
    return cols


def _csv_writer(cols):
    def write(tmp):
        names = list(cols)
        with open(tmp, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(names)
            for k in range(len(cols["time_s"])):
                w.writerow([cols[n][k] if cols[n].dtype.kind in "iUSO" else
                            repr(float(cols[n][k])) for n in names])
    return write


def _figure(diag: fdi.LogDiagnosis, det: fdi.Detector):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = diag.time_s
    units = ("rpm", "bar", "K", "-")
    fig = plt.figure(figsize=(13, 10))
    gs = fig.add_gridspec(5, 2, height_ratios=(1, 1, 1, 1, 0.7), hspace=0.45)
    lo, hi = np.asarray(det.thresholds.lower), np.asarray(det.thresholds.upper)
    t_comm = t[0] + diag.commission_samples * diag.dt
    for i, (o, unit) in enumerate(zip(mj.OUTPUT_NAMES, units)):
        a = fig.add_subplot(gs[i, 0])
        a.plot(t, diag.y[:, i], lw=0.7, label="measured")
        a.plot(t, diag.y_hat[:, i], lw=0.7, label="model")
        a.set_ylabel(f"{o} [{unit}]")
        b = fig.add_subplot(gs[i, 1])
        b.plot(t, diag.filtered[:, i], lw=0.7, color="k", label="filtered residual")
        b.axhline(lo[i], color="r", lw=0.8, ls="--")
        b.axhline(hi[i], color="r", lw=0.8, ls="--", label="band")
        b.set_ylabel(f"{o} residual")
        for ax in (a, b):
            if diag.commission_samples:
                ax.axvspan(t[0], t_comm, color="0.9", zorder=0)
        if i == 0:
            a.legend(loc="upper right", fontsize=7)
            b.legend(loc="upper right", fontsize=7)
            a.set_title("outputs and the model's prediction (grey: commissioning)")
            b.set_title("filtered residuals and their bands")
    s = fig.add_subplot(gs[4, :])
    s.fill_between(t, 0, 0.6 * diag.alarm.astype(float), step="post", color="r", alpha=0.3,
                   label="alarm")
    dec = np.where(diag.decision > 0, diag.decision, np.nan)
    s.plot(t, dec, ".", ms=2, color="b", label="isolated class")
    s.set_yticks(range(len(fdi.FAULT_CLASSES)), ["alarm / none", *fdi.FAULT_CLASSES[1:]],
                 fontsize=7)
    s.set_ylim(-0.5, len(fdi.FAULT_CLASSES) - 0.5)
    for ev in diag.events:
        s.annotate(ev.fault, (ev.start_s, len(fdi.FAULT_CLASSES) - 0.9), fontsize=7)
    s.set_xlabel("time [s]")
    s.set_title("alarm and isolation")
    s.legend(loc="upper left", fontsize=7)
    buf = io.BytesIO()
    fig.savefig(buf, dpi=100, bbox_inches="tight", format="png")
    plt.close(fig)
    return buf.getvalue()


def run(args) -> int:
    configure()
    out = Path(args.out)
    _check_out(out)  # before any work: an unusable --out fails first
    try:
        det, meta = fdi.load_detector(args.detector)
    except FileNotFoundError as e:
        raise ValueError(f"--detector: {e}") from None
    dt = float(meta.get("dt", 0.1))
    log = mj.read_log(args.data)
    diag = fdi.diagnose_log(det, log, dt=dt, commission_s=args.commission_s,
                            merge_gap_s=args.merge_gap_s)
    estimates = ([None] * len(diag.events) if args.no_estimate
                 else fdi.estimate_events(diag))
    events = [dict(ev.summary(), estimate=e) for ev, e in zip(diag.events, estimates)]
    ad = diag.adaptation
    report = {
        "version": mj.__version__,
        "data": str(args.data),
        "detector": str(args.detector),
        "dt": dt,
        "n_samples": diag.n_samples,
        "commission_s": diag.commission_samples * dt,
        "adaptation": None if ad is None else {
            "kind": f"online, {ad.features} correction (fdi.diagnose_adaptive)",
            "forgetting": float(ad.forgetting), "hold_off_samples": int(ad.hold_off),
            "learn_samples": int(ad.learn), "p0": float(ad.p0)},
        "first_alarm_s": diag.first_alarm_s,
        "events": events,
        "false_alarm": fdi.log_false_alarm(meta.get("band_calibration"), diag.n_samples,
                                           diag.commission_samples, dt),
        "fault_classes": list(fdi.FAULT_CLASSES),
    }
    text = json.dumps(report, indent=2, allow_nan=False) + "\n"
    png = _figure(diag, det)
    out = mj.output_dir(out)
    mj.atomic_write_all([
        (out / FILES[0], lambda tmp: Path(tmp).write_text(text)),
        (out / FILES[1], _csv_writer(_columns(diag))),
        (out / FILES[2], lambda tmp: Path(tmp).write_bytes(png)),
    ])
    named = ", ".join(f"{e['fault']} at {e['start_s']:g} s" for e in events) or "none"
    print(f"{len(events)} event(s): {named}; wrote {out / FILES[0]}, {out / FILES[1]} and "
          f"{out / FILES[2]}")
    return 0
