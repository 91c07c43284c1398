"""`mvem-fdi diagnose` and `fdi.diagnose_log`: bad logs give a one-line error naming the
column or row and leave nothing behind; the command's per-sample output is the library's
`fdi.diagnose` / `fdi.diagnose_adaptive` on the same log; events and the false-alarm
coverage by hand. The default tests use a small saved detector and log (tests/data); the
logs of engines that are not the model are in tests/test_diagnose_mismatch.py."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

import fdi
import mvem_jax as mj
from fdi.commands import cli

DATA = Path(__file__).parent / "data"
DETECTOR = DATA / "detector_quick"
LOG = DATA / "diagnose_log.csv"


@pytest.fixture(scope="module")
def det():
    return fdi.load_detector(DETECTOR)


@pytest.fixture(scope="module")
def log():
    return mj.read_log(LOG)


def _write(path, cols):
    names = list(cols)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(names)
        for k in range(len(cols[names[0]])):
            w.writerow([cols[n][k] for n in names])
    return path


def _run(argv, capsys):
    rc = cli.main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _bad(log, case):
    cols = {k: np.array(v, dtype=object) if k == "fault" else np.array(v, float).copy()
            for k, v in log.items()}
    if case == "missing":
        del cols["afr"]
    elif case == "nan":
        cols["speed_rpm"][123] = np.nan
    elif case == "time":
        cols["time_s"][200] = cols["time_s"][199]
    elif case == "spacing":
        cols["time_s"] = cols["time_s"] * 2.0
    elif case == "kpa":
        cols["pressure_bar"] = cols["pressure_bar"] * 100.0
    elif case == "rad_s":
        cols["speed_rpm"] = cols["speed_rpm"] * 2 * np.pi / 60
    elif case == "short":
        cols = {k: v[:250] for k, v in cols.items()}
    return cols


BAD = {  # case: (words the message must hold, commission_s)
    "missing": (["missing column", "'afr'"], 0.0),
    "nan": (["'speed_rpm'", "row 123"], 0.0),
    "time": (["time_s", "row 200"], 0.0),
    "spacing": (["time_s", "0.2", "0.1"], 0.0),
    "kpa": (["'pressure_bar'", "row 0", "kPa"], 0.0),
    "rad_s": (["'speed_rpm'", "rad/s"], 0.0),
    "short": (["250 rows", "commissioning 300"], 30.0),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_log_one_line_error_and_nothing_written(case, log, tmp_path, capsys):
    path = _write(tmp_path / "log.csv", _bad(log, case))
    out = tmp_path / "out"
    words, comm = BAD[case]
    rc, stdout, err = _run(["diagnose", "--data", str(path), "--detector", str(DETECTOR),
                            "--out", str(out), "--commission-s", str(comm)], capsys)
    assert rc == 2
    # the first command of a process also says once which JAX devices it runs on
    lines = [x for x in err.strip().splitlines() if "host (CPU) device" not in x]
    assert len(lines) == 1, err
    line = lines[0]
    assert line.startswith("mvem-fdi diagnose: error:")
    for w in words:
        assert w in line, (w, line)
    assert not out.exists() or not any(out.iterdir())


def test_library_errors_name_the_column(det, log):
    d, _ = det
    bad = dict(log)
    bad["fuel_kg_s"] = np.asarray(log["fuel_kg_s"]) * 1000.0  # g/s
    with pytest.raises(fdi.LogError, match="'fuel_kg_s'.*g/s"):
        fdi.diagnose_log(d, bad, dt=0.1)
    with pytest.raises(ValueError, match="commission_s"):
        fdi.diagnose_log(d, log, dt=0.1, commission_s=-1.0)


def _u_y(log):
    u = np.stack([log["throttle_deg"], log["fuel_kg_s"]], axis=1)
    y = np.stack([log[c] for c in ("speed_rpm", "pressure_bar", "temperature_k", "afr")],
                 axis=1)
    return u, y


def test_without_commissioning_it_is_diagnose(det, log):
    d, _ = det
    res = fdi.diagnose_log(d, log, dt=0.1)
    u, y = _u_y(log)
    ref = fdi.diagnose(d, u, y)
    np.testing.assert_allclose(res.filtered, np.asarray(ref.filtered), rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.raw, np.asarray(ref.raw), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(res.alarm, np.asarray(ref.alarm))
    np.testing.assert_array_equal(res.decision, np.asarray(ref.decision))
    assert res.adaptation is None and res.frozen.all()


def test_command_per_sample_output_is_diagnose_adaptive(det, log, tmp_path, capsys):
    d, _ = det
    out = tmp_path / "out"
    rc, stdout, err = _run(["diagnose", "--data", str(LOG), "--detector", str(DETECTOR),
                            "--out", str(out), "--commission-s", "30", "--no-estimate"],
                           capsys)
    assert rc == 0, err
    assert sorted(p.name for p in out.iterdir()) == ["diagnosis.csv", "diagnosis.json",
                                                     "diagnosis.png"]
    u, y = _u_y(log)
    ad = fdi.Adaptation(forgetting=0.999, hold_off=50, learn=300, p0=10.0)
    ref = fdi.diagnose_adaptive(d, ad, u, y)
    rows = list(csv.DictReader(open(out / "diagnosis.csv")))
    assert len(rows) == y.shape[0]
    for i, o in enumerate(mj.OUTPUT_NAMES):
        np.testing.assert_allclose([float(r[f"filtered_{o}"]) for r in rows],
                                   np.asarray(ref.filtered)[:, i], rtol=0, atol=1e-12)
        np.testing.assert_allclose([float(r[f"residual_{o}"]) for r in rows],
                                   np.asarray(ref.raw)[:, i], rtol=0, atol=1e-12)
    np.testing.assert_array_equal([int(r["alarm"]) for r in rows], np.asarray(ref.alarm))
    np.testing.assert_array_equal([fdi.fault_index(r["decision"]) for r in rows],
                                  np.asarray(ref.decision))
    for j, c in enumerate(fdi.FAULT_CLASSES):
        np.testing.assert_allclose([float(r[f"score_{c}"]) for r in rows],
                                   np.asarray(ref.scores_filtered)[:, j], atol=1e-12)
    # no alarm while commissioning; the AFR-sensor fault at 70 s is found and named
    alarm = np.asarray(ref.alarm)
    assert not alarm[:300].any()
    rep = json.loads((out / "diagnosis.json").read_text())
    assert rep["n_samples"] == 900 and rep["commission_s"] == pytest.approx(30.0)
    assert {"events", "first_alarm_s", "false_alarm", "commission_s"} <= set(rep)
    ev = [e for e in rep["events"] if e["start_s"] >= 70.0]
    assert ev and ev[0]["fault"] == "afr_sensor" and ev[0]["start_s"] <= 72.0
    assert ev[0]["estimate"] is None  # --no-estimate
    assert rep["false_alarm"]["covered"] is False  # commissioning adapts: not covered
    # a second run into the same folder is refused, and leaves the files as they were
    before = (out / "diagnosis.json").read_bytes()
    rc, _, err = _run(["diagnose", "--data", str(LOG), "--detector", str(DETECTOR),
                       "--out", str(out)], capsys)
    assert rc == 2 and "already holds" in err
    assert (out / "diagnosis.json").read_bytes() == before


def test_events_by_hand():
    t = np.arange(40) * 0.1
    alarm = np.zeros(40, bool)
    alarm[5:10] = alarm[12:15] = True  # a 2-sample gap: merged at 0.5 s
    alarm[30:] = True  # still up at the end
    dec = np.zeros(40, int)
    dec[6:10] = 5
    dec[13] = 2
    ev = fdi.log_events(alarm, dec, t, 0.1, merge_gap_s=0.5)
    assert len(ev) == 2
    assert (ev[0].start, ev[0].stop, ev[0].fault) == (5, 15, "air_leak")
    assert ev[0].share == pytest.approx(4 / 10) and ev[0].end_s == pytest.approx(1.5)
    assert ev[1].fault == "unknown" and ev[1].end_s is None and ev[1].share == 1.0
    assert len(fdi.log_events(alarm, dec, t, 0.1, merge_gap_s=0.1)) == 3


def test_false_alarm_coverage_by_length():
    cal = {"run_bound": 1 / 1001, "warmup": 50, "run_length_samples": 2070}
    assert fdi.log_false_alarm(cal, 2070, 0, 0.1)["covered"] is True
    far = fdi.log_false_alarm(cal, 2071, 0, 0.1)
    assert far["covered"] is False and "51..2070" in far["why_not"]
    assert fdi.log_false_alarm(cal, 1000, 600, 0.1)["covered"] is False
    assert fdi.log_false_alarm(None, 1000, 0, 0.1)["covered"] is False


@pytest.mark.slow
def test_train_then_diagnose_a_simulate_log_with_estimate(tmp_path, capsys):
    """The README's two commands (a saved detector in place of `train`), with the
    estimate: `simulate` with a fault, then `diagnose`."""
    log = tmp_path / "log.csv"
    rc, _, err = _run(["simulate", "--samples", "1500", "--noise", "0.002", "--seed", "3",
                       "--fault", "air_leak:0.1@100-130", "--out", str(log)], capsys)
    assert rc == 0, err
    out = tmp_path / "diag"
    rc, _, err = _run(["diagnose", "--data", str(log), "--detector", str(DETECTOR),
                       "--out", str(out)], capsys)
    assert rc == 0, err
    rep = json.loads((out / "diagnosis.json").read_text())
    ev = rep["events"]
    assert len(ev) == 1 and ev[0]["fault"] == "air_leak"
    assert 100.0 <= ev[0]["start_s"] <= 102.0
    lo, hi = ev[0]["estimate"]["ci95"]
    assert lo - 0.01 <= 0.1 <= hi + 0.01
