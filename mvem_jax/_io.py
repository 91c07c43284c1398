"""Datasets on disk: input traces in, trajectories out (CSV or NPZ, written atomically).

Column order (docs/architecture.md): time_s, throttle_deg, fuel_kg_s, speed_rpm,
pressure_bar, temperature_k, afr, true_speed_rpm, true_pressure_bar,
true_temperature_k, true_afr, fault; then extras (afr_instant, the PID terms).
"""

from __future__ import annotations

import csv
import json
import os
import tempfile
from pathlib import Path

import numpy as np

from ._faults import FAULT_NAMES
from ._trajectory import Trajectory

MEASURED_COLUMNS = ("speed_rpm", "pressure_bar", "temperature_k", "afr")
TRUE_COLUMNS = tuple("true_" + c for c in MEASURED_COLUMNS)
DATASET_COLUMNS = ("time_s", "throttle_deg", "fuel_kg_s", *MEASURED_COLUMNS, *TRUE_COLUMNS,
                   "fault")
LABEL_NAMES = ("no_fault", *FAULT_NAMES)


def atomic_write(path: str | os.PathLike, write) -> Path:
    """Call `write(tmp_path)` and rename the result onto `path`, so a reader never sees
    a half-written file (and an interrupted run leaves the old file intact). The file
    gets the usual permissions (0666 less the user's umask)."""
    return atomic_write_all([(path, write)])[0]


def atomic_write_all(items) -> list[Path]:
    """Write several files as one unit: `items` is `[(path, write), ...]`; every
    `write(tmp_path)` runs first, and only when all succeeded are the files renamed into
    place (if a rename fails, the files already renamed are removed): all or none."""
    paths = [Path(p) for p, _ in items]
    for path in paths:
        directory = path.parent if str(path.parent) else Path(".")
        if not directory.exists():
            raise ValueError(f"output directory {str(directory)!r} does not exist")
        if not os.access(directory, os.W_OK):
            raise ValueError(f"output directory {str(directory)!r} is not writable")
    umask = _umask()
    tmps: list[str] = []
    done: list[Path] = []
    try:
        for path, (_, write) in zip(paths, items):
            fd, tmp = tempfile.mkstemp(prefix="." + path.name + ".", suffix=".tmp",
                                       dir=path.parent if str(path.parent) else ".")
            os.close(fd)
            tmps.append(tmp)
            write(tmp)
            os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the usual permissions
        for path, tmp in zip(paths, tmps):
            os.replace(tmp, path)
            done.append(path)
    except BaseException:
        for tmp in tmps:
            if os.path.exists(tmp):
                os.unlink(tmp)
        for path in done:  # a later rename failed: undo the earlier ones
            path.unlink(missing_ok=True)
        raise
    return paths


def output_dir(out_dir, flag: str = "--out") -> Path:
    """`out_dir` as a writable directory (created if missing), or a `ValueError` naming the
    flag."""
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValueError(f"{flag} {str(out)!r}: cannot create the output directory ({e})") \
            from None
    if not out.is_dir():
        raise ValueError(f"{flag} {str(out)!r} is not a directory")
    probe = out / ".write-test"
    try:
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise ValueError(f"{flag} {str(out)!r}: the output directory is not writable "
                         f"({e})") from None
    return out


def save_figure(fig, path, arrays: dict | None = None, *, dpi: int = 110) -> Path:
    """Save a Matplotlib figure as PNG at `path` and, when `arrays` is given, the plotted
    arrays beside it (`path` with `.npz`), as one unit (both or neither); closes the figure.

    **Returns:** the PNG's path."""
    path = Path(path)
    items = [(path, lambda tmp: fig.savefig(tmp, dpi=dpi, bbox_inches="tight", format="png"))]
    if arrays is not None:
        def write_npz(tmp):
            with open(tmp, "wb") as f:
                np.savez(f, **{k: np.asarray(v) for k, v in arrays.items()})

        items.append((path.with_suffix(".npz"), write_npz))
    try:
        atomic_write_all(items)
    finally:
        import matplotlib.pyplot as plt

        plt.close(fig)
    return path


def _umask() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return umask


def write_json(path, obj) -> Path:
    """Write `obj` as JSON (atomically); non-finite floats are an error naming the file."""
    return atomic_write(path, _json_writer(path, obj))


def _json_writer(path, obj):
    try:  # fail before any file is touched (NaN/inf, unknown types)
        text = json.dumps(obj, indent=2, allow_nan=False, default=_json_default) + "\n"
    except ValueError as e:
        raise ValueError(f"{str(path)!r}: {e} (JSON holds no NaN or inf; store null or a "
                         "string instead)") from None

    def write(tmp):
        with open(tmp, "w") as f:
            f.write(text)
    return write


def _json_default(x):
    if isinstance(x, np.generic | np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON-serialisable: {type(x)}")


def read_inputs_csv(path) -> dict[str, np.ndarray | float]:
    """Read an input trace: columns `time_s,throttle_deg` (closed loop) or
    `time_s,throttle_deg,fuel_kg_s` (open loop), equally spaced in time.

    **Returns:** `{"time_s", "throttle_deg", "fuel_kg_s" (or None), "dt"}`.
    """
    path = Path(path)
    if not path.exists():
        raise ValueError(f"inputs file {str(path)!r} does not exist")
    with open(path, newline="") as f:
        reader = csv.reader(f)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise ValueError(f"inputs file {str(path)!r} is empty") from None
        rows = [r for r in reader if r and any(c.strip() for c in r)]
    missing = [c for c in ("time_s", "throttle_deg") if c not in header]
    if missing:
        raise ValueError(f"inputs file {str(path)!r} is missing column(s) {missing}; "
                         "expected time_s,throttle_deg[,fuel_kg_s]")
    try:
        data = np.array([[float(c) for c in r] for r in rows], dtype=float)
    except ValueError as e:
        raise ValueError(f"inputs file {str(path)!r}: non-numeric value ({e})") from None
    if data.ndim != 2 or data.shape[0] < 2 or data.shape[1] != len(header):
        raise ValueError(f"inputs file {str(path)!r} needs >= 2 rows with {len(header)} "
                         "values each")
    col = {h: data[:, i] for i, h in enumerate(header)}
    t = col["time_s"]
    steps = np.diff(t)
    dt = float(np.round((t[-1] - t[0]) / (len(t) - 1), 12))
    if not np.all(np.isfinite(t)) or dt <= 0 or np.max(np.abs(steps - dt)) > 1e-6 * max(dt, 1):
        raise ValueError(f"inputs file {str(path)!r}: time_s must be increasing and equally "
                         f"spaced (got steps between {steps.min()} and {steps.max()} s)")
    return {"time_s": t, "throttle_deg": col["throttle_deg"],
            "fuel_kg_s": col.get("fuel_kg_s"), "dt": dt}


def trajectory_columns(traj: Trajectory) -> dict[str, np.ndarray]:
    """The dataset columns of one trajectory (no batch axis) as NumPy arrays."""
    y_meas, y_true = np.asarray(traj.y_meas), np.asarray(traj.y_true)
    if y_meas.ndim != 2:
        raise ValueError("write one trajectory at a time (got a batch)")
    cols = {"time_s": np.asarray(traj.time_s), "throttle_deg": np.asarray(traj.throttle_deg),
            "fuel_kg_s": np.asarray(traj.fuel_kg_s)}
    cols.update({c: y_meas[:, i] for i, c in enumerate(MEASURED_COLUMNS)})
    cols.update({c: y_true[:, i] for i, c in enumerate(TRUE_COLUMNS)})
    cols["fault"] = np.array([LABEL_NAMES[i] for i in np.asarray(traj.label)])
    cols["afr_instant"] = np.asarray(traj.afr_instant)
    if traj.controller is not None:
        for name, value in traj.controller._asdict().items():
            cols["pid_" + name] = np.asarray(value)
    return cols


def write_dataset(path, traj: Trajectory, meta: dict | None = None) -> Path:
    """Write a trajectory as CSV or NPZ (by suffix), plus `PATH.json` with `meta`; the two
    files are written as one unit (both or neither, `atomic_write_all`)."""
    path = Path(path)
    cols = trajectory_columns(traj)
    if path.suffix == ".csv":
        def write(tmp):
            names = list(cols)
            with open(tmp, "w", newline="") as f:
                w = csv.writer(f)
                w.writerow(names)
                for k in range(len(cols["time_s"])):
                    w.writerow([cols[n][k] if n == "fault" else repr(float(cols[n][k]))
                                for n in names])
    elif path.suffix == ".npz":
        def write(tmp):
            with open(tmp, "wb") as f:
                np.savez(f, **cols)
    else:
        raise ValueError(f"output file {str(path)!r}: suffix must be .csv or .npz")
    items = [(path, write)]
    if meta is not None:  # the data and its side-car land together or not at all
        side = path.with_name(path.name + ".json")
        items.append((side, _json_writer(side, meta)))
    atomic_write_all(items)
    return path


def read_dataset(path) -> dict[str, np.ndarray]:
    """Read back a dataset written by `write_dataset` (CSV or NPZ)."""
    path = Path(path)
    if not path.exists():
        raise ValueError(f"dataset {str(path)!r} does not exist")
    if path.suffix == ".npz":
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
        names = reader.fieldnames or []
    missing = [c for c in DATASET_COLUMNS if c not in names]
    if missing:
        raise ValueError(f"dataset {str(path)!r} is missing column(s) {missing}")
    return {n: (np.array([r[n] for r in rows]) if n == "fault"
                else np.array([float(r[n]) for r in rows])) for n in names}
