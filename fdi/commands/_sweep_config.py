"""The sweep config: its schema, its checks (named errors with a did-you-mean) and the
memory estimate of one chunk (`fdi.commands.sweep` documents the keys).

**Why hand-written validation.** The checks here are plain Python rather than a schema
library (msgspec 0.23 and pydantic 2.14 were prototyped on the same schema and compared).
On eight typical mistakes (a mistyped key, a wrong type, an out-of-range number, nan, an
unknown fault name, empty magnitudes, a missing key, a mistyped key inside `[schedule]`)
these messages were the clearest: they name the key as the TOML spells it
(`[[fault]] #0.name`), suggest the nearest allowed key or name, say "finite" for nan, and
raise one typed error per mistake (`UnknownKeyError`, `EmptyGridError`, ...). Either
library needed glue that parses its own error output to match that, reported union
branches twice (pydantic) or called nan "not > 0" (msgspec), accepted values these checks
refuse unless configured field by field (pydantic coerces `"2"` to 2 and allows nan by
default; msgspec lets nan/inf through unconstrained floats), and would have saved about a
fifth of this module: most of it is domain rules (per-fault magnitude ranges, onsets
inside the scored run, schedule bounds, the engine table, the memory estimate) that stay
hand-written either way. If the schema grows much, msgspec is the one to revisit.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import tomllib
from pathlib import Path

import numpy as np

DEFAULT_NOISE = 0.002  # fdi.TrainConfig.noise
DEFAULT_PRBS_AMPLITUDE = 5e-5  # kg/s, mvem_jax's default PRBS on the fuel
MAG_RANGE = (-0.99, 0.99)
LEAK_RANGE = (0.0, 0.99)
MEMORY_FRACTION = 0.8  # of the available RAM one chunk may take


# ------------------------------------------------------------------------------ errors


class SweepConfigError(ValueError):
    """Something wrong with a sweep config (the message names the key)."""


class UnknownKeyError(SweepConfigError):
    """A key the sweep config does not know (with a did-you-mean)."""


class EmptyGridError(SweepConfigError):
    """The config describes no scenario at all."""


class MagnitudeRangeError(SweepConfigError):
    """A fault magnitude outside its allowed range."""


class ChunkTooLargeError(SweepConfigError):
    """A chunk whose scenarios would not fit in the available memory."""


class ModelNotFoundError(SweepConfigError, FileNotFoundError):
    """`[detector] model` names a folder without a saved detector."""


class EngineConfigError(SweepConfigError):
    """Something wrong in the `[engine]` table (a parameter name, a std, an option)."""



# ------------------------------------------------------------------------------ the config

TOP_KEYS = ("samples", "dt", "seeds", "noise", "chunk", "seed", "warmup_samples",
            "grace_samples", "dtype", "detector", "schedule", "fault", "engine", "adapt")
ADAPT_KEYS = ("forgetting", "hold_off_samples", "learn_samples", "p0", "features")
ENGINE_KEYS = ("dispersion", "distribution", "pressure_form", "delay_mode", "sensor_lag_s",
               "sensor_resolution")
SENSOR_MAX = {"sensor_lag_s": 10.0}  # s: a sensor slower than this is no sensor
DTYPES = ("float64", "float32")
DETECTOR_KEYS = ("train", "model", "quick", "seed")
SCHEDULE_KEYS = ("kind", "low_deg", "high_deg", "hold_min_samples", "hold_max_samples",
                 "amplitude_kg_s")
FAULT_KEYS = ("name", "magnitudes", "onsets_s", "duration_s")
RANGE_KEYS = ("start", "stop", "num")
SCHEDULE_KINDS = ("staircase", "ras", "prbs")


def _check_keys(table: dict, allowed, where: str) -> None:
    for k in table:
        if k not in allowed:
            near = difflib.get_close_matches(k, allowed, n=1)
            hint = f"; did you mean {near[0]!r}?" if near else ""
            raise UnknownKeyError(f"{where}: unknown key {k!r}{hint} (allowed: "
                                  f"{', '.join(allowed)})")


def _number(v, key: str, *, integer=False, lo=None, hi=None, lo_open=False, allow_inf=False):
    ok_type = (isinstance(v, int) if integer else isinstance(v, int | float))
    if isinstance(v, bool) or not ok_type:
        kind = "an integer" if integer else "a number"
        raise SweepConfigError(f"{key} must be {kind}, got {v!r}")
    if not integer and not math.isfinite(v) and not (allow_inf and v == math.inf):
        raise SweepConfigError(f"{key} must be finite, got {v!r}")
    if lo is not None and (v < lo or (lo_open and v == lo)):
        raise SweepConfigError(f"{key} must be {'>' if lo_open else '>='} {lo}, got {v!r}")
    if hi is not None and v > hi:
        raise SweepConfigError(f"{key} must be <= {hi}, got {v!r}")
    return v


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """A checked sweep config (`load_config`)."""

    samples: int
    dt: float
    seeds: int
    noise: float
    chunk: int
    seed: int
    warmup: int | None
    grace: int | None
    detector: dict  # {"train": "reproduce", "quick": bool, "seed": int} or {"model": Path}
    schedules: tuple  # of fdi._sweep.ScheduleAxis
    faults: tuple  # of fdi._sweep.FaultAxis
    path: Path | None = None
    dtype: str = "float64"  # of the engine, the detector and the scoring
    engine: object = None  # fdi._sweep_engine.EngineSpec, or None: no [engine] table
    adapt: tuple | None = None  # (forgetting, hold_off, learn, p0, features), or None

    def as_dict(self) -> dict:
        """The normalised config (defaults filled in) as written into summary.json; an
        `engine` entry only when the config has an `[engine]` table."""
        det = {k: (str(v) if isinstance(v, Path) else v) for k, v in self.detector.items()}
        extra = {} if self.engine is None else {"engine": engine_dict(self.engine)}
        if self.adapt is not None:
            extra["adapt"] = dict(zip(ADAPT_KEYS, self.adapt))
        return {
            "samples": self.samples, "dt": self.dt, "seeds": self.seeds, "noise": self.noise,
            "chunk": self.chunk, "seed": self.seed, "warmup_samples": self.warmup,
            "grace_samples": self.grace, "dtype": self.dtype, "detector": det,
            "schedule": [dataclasses.asdict(s) for s in self.schedules],
            "fault": [{"name": f.name, "magnitudes": list(f.magnitudes),
                       "onsets_s": list(f.onsets_s),
                       "duration_s": None if math.isinf(f.duration_s) else f.duration_s}
                      for f in self.faults],
        } | extra

    @property
    def n_scenarios(self) -> int:
        return sum(len(f.magnitudes) * len(f.onsets_s) for f in self.faults) * \
            len(self.schedules) * self.seeds


def _magnitudes(v, where: str, name: str) -> tuple[float, ...]:
    if isinstance(v, dict):
        _check_keys(v, RANGE_KEYS, f"{where}.magnitudes")
        missing = [k for k in RANGE_KEYS if k not in v]
        if missing:
            raise SweepConfigError(f"{where}.magnitudes: a range needs start, stop and num; "
                                   f"missing {missing}")
        a = _number(v["start"], f"{where}.magnitudes.start")
        b = _number(v["stop"], f"{where}.magnitudes.stop")
        num = _number(v["num"], f"{where}.magnitudes.num", integer=True, lo=0)
        vals = np.linspace(a, b, num).tolist()
    elif isinstance(v, list):
        vals = [_number(x, f"{where}.magnitudes[{i}]") for i, x in enumerate(v)]
    else:
        vals = [_number(v, f"{where}.magnitudes")]
    # rounded so that a range's 0.30000000000000004 is 0.3 in the CSV and the JSON keys
    vals = [float(round(x, 10)) + 0.0 for x in vals]
    if len(set(vals)) != len(vals):
        raise SweepConfigError(f"{where}.magnitudes lists a magnitude twice: {vals}")
    lo, hi = LEAK_RANGE if name == "air_leak" else MAG_RANGE
    for x in vals:
        if not lo <= x <= hi:
            why = ("the leak is a fraction of the throttle flow" if name == "air_leak"
                   else "|f| < 1: a factor 1 + f must stay positive")
            raise MagnitudeRangeError(f"{where} ({name}): magnitude {x} is outside "
                                      f"[{lo}, {hi}] ({why})")
    return tuple(vals)


def engine_dict(engine) -> dict:
    """An `EngineSpec` as the normalised `[engine]` table (summary.json's `config`)."""
    import mvem_jax as mj

    return {"dispersion": dict(engine.dispersion), "distribution": engine.distribution,
            "pressure_form": engine.pressure_form, "delay_mode": engine.delay_mode,
            "sensor_lag_s": dict(zip(mj.OUTPUT_NAMES, engine.sensor_lag_s)),
            "sensor_resolution": dict(zip(mj.OUTPUT_NAMES, engine.sensor_resolution))}


def _sensor_table(t: dict, key: str, where: str) -> tuple[float, ...]:
    """`sensor_lag_s` / `sensor_resolution`: {speed, pressure, temperature, afr} >= 0,
    each optional (0 = off)."""
    import mvem_jax as mj

    v = t.get(key, {})
    if not isinstance(v, dict):
        raise EngineConfigError(f"{where}.{key} must be a table {{speed = .., pressure = .., "
                                f"temperature = .., afr = ..}}, got {v!r}")
    for name in v:
        if name not in mj.OUTPUT_NAMES:
            near = difflib.get_close_matches(str(name), mj.OUTPUT_NAMES, n=1)
            hint = f"; did you mean {near[0]!r}?" if near else ""
            raise EngineConfigError(f"{where}.{key}: unknown sensor {name!r}{hint} (allowed: "
                                    f"{', '.join(mj.OUTPUT_NAMES)})")
    out = []
    for name in mj.OUTPUT_NAMES:
        x = v.get(name, 0.0)
        k = f"{where}.{key}.{name}"
        if isinstance(x, bool) or not isinstance(x, int | float):
            raise EngineConfigError(f"{k} must be a number, got {x!r}")
        hi = SENSOR_MAX.get(key, math.inf)
        if not math.isfinite(x) or x < 0 or x > hi:
            rng = f"in [0, {hi}]" if math.isfinite(hi) else "finite and >= 0"
            raise EngineConfigError(f"{k} must be {rng} (0 = off), got {x!r}")
        out.append(float(x))
    return tuple(out)


def _choice(t: dict, key: str, allowed, default, where: str, error=EngineConfigError):
    v = t.get(key, default)
    if v not in allowed:
        near = difflib.get_close_matches(str(v), allowed, n=1)
        hint = f"; did you mean {near[0]!r}?" if near else ""
        raise error(f"{where}.{key} must be one of {tuple(allowed)}, got {v!r}{hint}")
    return v


def _adapt(t, samples: int, warmup: int | None, where: str = "[adapt]"):
    """The checked `[adapt]` table: (forgetting, hold_off, learn, p0, features), the
    settings of `fdi.Adaptation`, and the warm-up it implies (the learning samples are
    never scored: `warmup_samples` defaults to `learn_samples` and may not be less)."""
    from fdi._diagnosis._adapt import FEATURES, Adaptation

    if not isinstance(t, dict):
        raise SweepConfigError(f"{where} must be a table")
    _check_keys(t, ADAPT_KEYS, where)
    d = Adaptation()  # the library's defaults
    lam = float(_number(t.get("forgetting", float(d.forgetting)), f"{where}.forgetting",
                        lo=0.0, lo_open=True, hi=1.0))
    hold = _number(t.get("hold_off_samples", int(d.hold_off)), f"{where}.hold_off_samples",
                   integer=True, lo=0)
    learn = _number(t.get("learn_samples", int(d.learn)), f"{where}.learn_samples",
                    integer=True, lo=0, hi=samples - 1)
    p0 = float(_number(t.get("p0", float(d.p0)), f"{where}.p0", lo=0.0, lo_open=True))
    features = _choice(t, "features", FEATURES, d.features, where, SweepConfigError)
    if warmup is None:
        warmup = learn
    elif warmup < learn:
        raise SweepConfigError(f"warmup_samples ({warmup}) must be >= {where}.learn_samples "
                               f"({learn}): the learning samples raise no alarm and are not "
                               "scored")
    return (lam, hold, learn, p0, features), warmup


def _engine(t, where: str = "[engine]"):
    """The checked `[engine]` table (`fdi._sweep_engine.EngineSpec`)."""
    import mvem_jax as mj
    from fdi._sweep_engine import DISTRIBUTIONS, EngineSpec
    from mvem_jax._state import DELAY_MODES, PRESSURE_FORMS

    if not isinstance(t, dict):
        raise EngineConfigError(f"{where} must be a table")
    _check_keys(t, ENGINE_KEYS, where)
    disp = t.get("dispersion", {})
    if not isinstance(disp, dict):
        raise EngineConfigError(f"{where}.dispersion must be a table {{name = relative std}}, "
                                f"e.g. {{ V_i = 0.03 }}, got {disp!r}")
    rels = []
    for name, rel in disp.items():
        if name not in mj.PARAM_NAMES:
            lower = {n.lower(): n for n in mj.PARAM_NAMES}
            near = difflib.get_close_matches(name.lower(), list(lower), n=1, cutoff=0.6)
            hint = f"; did you mean {lower[near[0]]!r}?" if near else ""
            raise EngineConfigError(f"{where}.dispersion: unknown parameter {name!r}{hint} "
                                    f"(allowed: {', '.join(mj.PARAM_NAMES)})")
        key = f"{where}.dispersion.{name}"
        if isinstance(rel, bool) or not isinstance(rel, int | float):
            raise EngineConfigError(f"{key} must be a number (a relative std), got {rel!r}")
        if not math.isfinite(rel) or rel < 0:
            raise EngineConfigError(f"{key} must be finite and >= 0 (a relative std, 0.03 = "
                                    f"3 %), got {rel!r}")
        rels.append((name, float(rel)))
    return EngineSpec(
        dispersion=tuple(sorted(rels)),
        distribution=_choice(t, "distribution", DISTRIBUTIONS, "normal", where),
        pressure_form=_choice(t, "pressure_form", PRESSURE_FORMS, "isothermal", where),
        delay_mode=_choice(t, "delay_mode", DELAY_MODES, "lag", where),
        sensor_lag_s=_sensor_table(t, "sensor_lag_s", where),
        sensor_resolution=_sensor_table(t, "sensor_resolution", where))


def _schedule(t: dict, where: str):
    from fdi._sweep import ScheduleAxis

    if not isinstance(t, dict):
        raise SweepConfigError(f"{where} must be a table")
    _check_keys(t, SCHEDULE_KEYS, where)
    kind = t.get("kind", "ras")
    if kind not in SCHEDULE_KINDS:
        near = difflib.get_close_matches(str(kind), SCHEDULE_KINDS, n=1)
        hint = f"; did you mean {near[0]!r}?" if near else ""
        raise SweepConfigError(f"{where}.kind must be one of {SCHEDULE_KINDS}, got "
                               f"{kind!r}{hint}")
    d = ScheduleAxis()
    lo = float(_number(t.get("low_deg", d.low_deg), f"{where}.low_deg", lo=15.0, hi=90.0))
    hi = float(_number(t.get("high_deg", d.high_deg), f"{where}.high_deg", lo=15.0, hi=90.0))
    if lo >= hi:
        raise SweepConfigError(f"{where}: low_deg ({lo}) must be < high_deg ({hi})")
    hmin = _number(t.get("hold_min_samples", d.hold_min_samples), f"{where}.hold_min_samples",
                   integer=True, lo=1)
    hmax = _number(t.get("hold_max_samples", d.hold_max_samples), f"{where}.hold_max_samples",
                   integer=True, lo=1)
    if hmin > hmax:
        raise SweepConfigError(f"{where}: hold_min_samples ({hmin}) must be <= "
                               f"hold_max_samples ({hmax})")
    if "amplitude_kg_s" in t and kind != "prbs":
        raise SweepConfigError(f"{where}.amplitude_kg_s applies to kind = 'prbs' only "
                               f"(this schedule is {kind!r})")
    amp = float(_number(t.get("amplitude_kg_s", DEFAULT_PRBS_AMPLITUDE),
                        f"{where}.amplitude_kg_s", lo=0.0, hi=1e-3)) if kind == "prbs" else 0.0
    return ScheduleAxis(kind, lo, hi, int(hmin), int(hmax), amp)


def parse_config(raw: dict, path: Path | None = None, *, check_model: bool = True
                 ) -> SweepConfig:
    """Check a parsed TOML document and normalise it (named errors, `fdi.commands.sweep`);
    `check_model=False` skips the check that `[detector] model` exists (a process of a
    multi-process sweep other than 0 gets the detector from process 0)."""
    import mvem_jax as mj
    from fdi._sweep import FaultAxis

    where = str(path) if path else "config"
    _check_keys(raw, TOP_KEYS, where)
    samples = _number(raw.get("samples", 2070), "samples", integer=True, lo=10)
    dt = float(_number(raw.get("dt", 0.1), "dt", lo=0.0, lo_open=True, hi=10.0))
    seeds = _number(raw.get("seeds", 1), "seeds", integer=True, lo=0)
    noise = raw.get("noise", "default")
    if noise == "default":
        noise = DEFAULT_NOISE
    elif isinstance(noise, str):
        raise SweepConfigError(f"noise must be \"default\" or a number, got {noise!r}")
    noise = float(_number(noise, "noise", lo=0.0, hi=0.5))
    chunk = _number(raw.get("chunk", 1024), "chunk", integer=True, lo=1)
    seed = _number(raw.get("seed", 0), "seed", integer=True, lo=0, hi=2**31 - 1)
    warmup = raw.get("warmup_samples")
    grace = raw.get("grace_samples")
    if warmup is not None:
        warmup = _number(warmup, "warmup_samples", integer=True, lo=0, hi=samples - 1)
    if grace is not None:
        grace = _number(grace, "grace_samples", integer=True, lo=0)
    dtype = raw.get("dtype", "float64")
    if dtype not in DTYPES:
        raise SweepConfigError(f"dtype must be one of {DTYPES}, got {dtype!r}")

    det = raw.get("detector")
    if not isinstance(det, dict):
        raise SweepConfigError(f"{where}: a [detector] table is required (train = "
                               "\"reproduce\", or model = \"DIR\")")
    _check_keys(det, DETECTOR_KEYS, "[detector]")
    if ("train" in det) == ("model" in det):
        raise SweepConfigError("[detector] needs exactly one of train = \"reproduce\" and "
                               "model = \"DIR\"")
    if "train" in det:
        if det["train"] != "reproduce":
            raise SweepConfigError(f"[detector].train must be \"reproduce\", got "
                                   f"{det['train']!r}")
        quick = det.get("quick", False)
        if not isinstance(quick, bool):
            raise SweepConfigError(f"[detector].quick must be true or false, got {quick!r}")
        detector = {"train": "reproduce", "quick": quick,
                    "seed": _number(det.get("seed", 0), "[detector].seed", integer=True, lo=0)}
    else:
        for k in ("quick", "seed"):
            if k in det:
                raise SweepConfigError(f"[detector].{k} applies to train = \"reproduce\" only")
        if not isinstance(det["model"], str) or not det["model"]:
            raise SweepConfigError(f"[detector].model must be a folder name, got "
                                   f"{det['model']!r}")
        model = Path(det["model"]).expanduser()
        if not model.is_absolute() and path is not None:
            model = path.parent / model
        from fdi._detection._detector_io import read_detector_meta

        try:
            if check_model:
                read_detector_meta(model)
        except FileNotFoundError as e:
            raise ModelNotFoundError(f"[detector].model: {e}") from None
        detector = {"model": model}

    sched = raw.get("schedule", {})
    tables = sched if isinstance(sched, list) else [sched]
    if not tables:
        raise EmptyGridError("[[schedule]] lists no schedule")
    schedules = tuple(_schedule(t, "[schedule]" if not isinstance(sched, list)
                                else f"[[schedule]] #{i}") for i, t in enumerate(tables))
    kinds = {s.kind == "staircase" for s in schedules}
    if len(kinds) > 1:
        raise SweepConfigError("a sweep cannot mix staircase schedules with ras/prbs ones "
                               "(they compile differently); run two sweeps")

    faults_raw = raw.get("fault")
    if faults_raw is None or faults_raw == []:
        raise EmptyGridError(f"{where}: no [[fault]] entries: the grid is empty")
    if not isinstance(faults_raw, list):
        raise SweepConfigError("fault must be an array of tables: write [[fault]]")
    adapt = None
    if "adapt" in raw:
        adapt, warmup = _adapt(raw["adapt"], samples, warmup)
    w_eff = 0 if warmup is None else warmup
    faults = []
    for i, f in enumerate(faults_raw):
        fw = f"[[fault]] #{i}"
        if not isinstance(f, dict):
            raise SweepConfigError(f"{fw} must be a table")
        _check_keys(f, FAULT_KEYS, fw)
        missing = [k for k in FAULT_KEYS if k not in f]
        if missing:
            raise SweepConfigError(f"{fw}: missing key(s) {missing}")
        name = f["name"]
        if name not in mj.FAULT_NAMES:
            near = difflib.get_close_matches(str(name), mj.FAULT_NAMES, n=1)
            hint = f"; did you mean {near[0]!r}?" if near else ""
            raise SweepConfigError(f"{fw}.name: unknown fault {name!r}{hint} (allowed: "
                                   f"{', '.join(mj.FAULT_NAMES)})")
        mags = _magnitudes(f["magnitudes"], fw, name)
        on = f["onsets_s"] if isinstance(f["onsets_s"], list) else [f["onsets_s"]]
        onsets = tuple(float(_number(x, f"{fw}.onsets_s[{j}]", lo=0.0)) for j, x in
                       enumerate(on))
        for x in onsets:
            k = round(x / dt)
            if k < w_eff or k >= samples:
                raise SweepConfigError(
                    f"{fw}.onsets_s: onset {x} s (sample {k}) must lie in the scored run, "
                    f"samples {w_eff}..{samples - 1} (warm-up {w_eff} samples, dt {dt} s)")
        dur = float(_number(f["duration_s"], f"{fw}.duration_s", lo=0.0, lo_open=True,
                            allow_inf=True))
        if not math.isinf(dur) and round(dur / dt) < 1:
            raise SweepConfigError(f"{fw}.duration_s ({dur} s) is shorter than one sample")
        if not mags or not onsets:
            raise EmptyGridError(f"{fw} has no {'magnitudes' if not mags else 'onsets_s'}: "
                                 "the grid is empty")
        faults.append(FaultAxis(name, mags, onsets, dur))
    if seeds == 0:
        raise EmptyGridError("seeds = 0: the grid is empty")
    engine = _engine(raw["engine"]) if "engine" in raw else None
    return SweepConfig(samples, dt, seeds, noise, chunk, seed, warmup, grace, detector,
                       schedules, tuple(faults), path, dtype, engine, adapt)


def load_config(path, *, check_model: bool = True) -> SweepConfig:
    """Read and check a sweep config file (`parse_config`)."""
    path = Path(path)
    if not path.is_file():
        raise SweepConfigError(f"--config {str(path)!r}: no such file")
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise SweepConfigError(f"--config {str(path)!r} is not valid TOML: {e}") from None
    return parse_config(raw, path.resolve(), check_model=check_model)


def check_memory(chunk: int, samples: int, n_devices: int = 1, available: int | None = None,
                 itemsize: int = 8, multiple: int = 1) -> None:
    """Raise `ChunkTooLargeError` when a chunk would not fit in memory (estimate of
    `fdi._sweep.bytes_per_scenario`)."""
    from fdi import _sweep

    available = _sweep.available_memory_bytes() if available is None else available
    if available is None:
        return
    per = _sweep.bytes_per_scenario(samples, itemsize)
    size = _sweep.padded_chunk_size(chunk, n_devices, multiple)
    if size * per > MEMORY_FRACTION * available:
        most = max(int(MEMORY_FRACTION * available // per), 0)
        raise ChunkTooLargeError(
            f"chunk = {chunk}: {size} scenarios x {samples} samples need about "
            f"{size * per / 2**30:.1f} GiB ({per / 2**20:.2f} MiB each), more than "
            f"{MEMORY_FRACTION:.0%} of the {available / 2**30:.1f} GiB available; use "
            f"chunk <= {most}")

