"""The sweep's output files: `scenarios.csv` (one row per scenario, deterministic
formatting), `summary.json` (the library's streaming summary with the config, the
detector and the timings) and the figures, all from the chunk store, one chunk in memory
at a time."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

import mvem_jax as mj
from fdi.sweep import SummaryAccumulator, param_columns, param_values

from ._figures import write_figures

CSV_COLUMNS = ("fault", "magnitude", "onset_s", "seed", "schedule_id", "status", "detected",
               "delay_s", "tdr", "far", "isolated_as", "isolated", "isolation_delay_s",
               "duration_s", "noise", "peak_score", "scenario")
CSV_AUTO_MAX = 200_000  # --csv auto: scenarios.csv up to this many scenarios
FORMAT_VERSION = 2  # of summary.json (2: mdf is a number or an explicit bound; chunks/)


class PartsIncompleteError(RuntimeError):
    """The chunk store of a sweep is missing chunks (`--merge` before the run finished)."""


def _f(x) -> str:
    x = float(x)
    return "" if math.isnan(x) else repr(x)


def _d(x) -> str:
    """A delay: a multiple of dt, rounded to 1e-9 s (so 1.2000000000000002 reads 1.2)."""
    x = float(x)
    return "" if math.isnan(x) else repr(round(x, 9))


def _b(x) -> str:
    return "true" if bool(x) else "false"


def csv_columns(grid) -> tuple[str, ...]:
    """The `scenarios.csv` header: `CSV_COLUMNS`, then one `param_<name>` column per
    dispersed parameter of the plants (`param_<name>_<i>` per component of a vector)."""
    return CSV_COLUMNS + tuple(c for c, _, _ in param_columns(grid.engine))


def csv_rows(grid, index: np.ndarray, res: dict, spec) -> list[list[str]]:
    """The `scenarios.csv` rows of the scenarios `index` (deterministic formatting)."""
    classes = ("no_fault", *mj.FAULT_NAMES)
    rows = []
    for r, i in enumerate(index):
        ok = bool(res["ok"][r])
        mag = float(grid.magnitude[i])
        k_on, k_off = int(grid.k_on[i]), int(grid.k_off[i])
        faulty = mag != 0
        rows.append([
            mj.FAULT_NAMES[int(grid.fault[i])], repr(mag), repr(round(k_on * spec.dt, 9)),
            str(int(grid.seed[i])), str(int(grid.schedule_id[i])),
            "ok" if ok else "failed",
            _b(res["detected"][r]) if ok else "",
            _d(res["delay_s"][r]), _f(res["tdr"][r]), _f(res["far"][r]),
            classes[int(res["isolated_as"][r])] if ok else "",
            _b(res["isolated"][r]) if ok and faulty else "",
            _d(res["isolation_delay_s"][r]),
            repr(round((k_off - k_on) * spec.dt, 9)), repr(float(grid.noise[i])),
            _f(res["peak_score"][r]), str(int(i)),
            *(repr(v) for v in param_values(grid.engine, int(i))),
        ])
    return rows


def finish(out: Path, cfg, grid, spec, store, extra: dict, *, write_csv: bool | None = None,
           verbose: bool = True) -> dict:
    """`scenarios.csv` (streamed, when `write_csv` or, for None, up to `CSV_AUTO_MAX`
    scenarios), `summary.json` (streaming aggregates, the config `cfg` and `extra`) and the
    figures, from the chunk store `store`, one chunk in memory at a time."""
    missing = store.missing()
    if missing:
        raise PartsIncompleteError(
            f"{store.dir}: {len(missing)} of {store.n_chunks} chunks are missing (first: "
            f"{missing[:5]}); finish the sweep with --resume")
    write_csv = grid.size <= CSV_AUTO_MAX if write_csv is None else bool(write_csv)
    acc = SummaryAccumulator(grid, spec, cfg.engine)

    def each_chunk(w=None):
        for i in range(store.n_chunks):
            index, res = store.read(i)
            acc.add(index, res)
            if w is not None:
                w.writerows(csv_rows(grid, index, res, spec))

    csv_path = out / "scenarios.csv"
    if write_csv:
        def write(tmp):
            with open(tmp, "w", newline="") as f:
                w = csv.writer(f, lineterminator="\n")
                w.writerow(csv_columns(grid))
                each_chunk(w)

        mj.atomic_write(csv_path, write)
    else:
        csv_path.unlink(missing_ok=True)  # never a stale one from another run
        each_chunk()
    summary = acc.summary()
    summary["config"] = cfg.as_dict()
    summary.update(extra)
    summary["version"] = mj.__version__
    summary["format_version"] = FORMAT_VERSION
    summary["results"] = {"chunks": f"{store.dir.name}/", "format": "npz",
                          "n_chunks": store.n_chunks, "chunk": store.chunk,
                          "scenarios_csv": write_csv}
    summary["figures"] = write_figures(out, summary)
    mj.write_json(out / "summary.json", summary)  # last: its presence marks a complete run
    if verbose:
        print(f"wrote {csv_path if write_csv else store.dir} ({summary['n_scenarios']} "
              f"scenarios, {summary['n_failed']} failed), {out / 'summary.json'} and "
              f"{len(summary['figures'])} figures", flush=True)
    return summary
