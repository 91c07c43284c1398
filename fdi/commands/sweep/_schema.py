"""The sweep config's tables and their checks: named errors (`SweepConfigError` and its
kinds), each with the key as the TOML spells it and a did-you-mean."""

from __future__ import annotations

import difflib
import math
from pathlib import Path

import numpy as np

import fdi
import mvem_jax as mj
from fdi.sweep import EngineSpec, FaultAxis, ScheduleAxis

DEFAULT_PRBS_AMPLITUDE = 5e-5  # kg/s, mvem_jax's default PRBS on the fuel
MAG_RANGE = mj.MAGNITUDE_RANGE
LEAK_RANGE = (0.0, mj.MAGNITUDE_RANGE[1])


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


# ------------------------------------------------------------------------------ the keys

TOP_KEYS = ("samples", "dt", "seeds", "noise", "chunk", "seed", "warmup_samples",
            "grace_samples", "dtype", "controller", "detector", "schedule", "fault", "engine",
            "adapt")
ADAPT_KEYS = ("forgetting", "hold_off_samples", "learn_samples", "p0", "features")
ENGINE_KEYS = ("dispersion", "distribution", "pressure_form", "delay_mode", "sensor_lag_s",
               "sensor_resolution", "plant")
SENSOR_MAX = {"sensor_lag_s": 10.0}  # s: a sensor slower than this is no sensor
DTYPES = ("float64", "float32")
DETECTOR_KEYS = ("train", "model", "quick", "seed")
SCHEDULE_KEYS = ("kind", "low_deg", "high_deg", "hold_min_samples", "hold_max_samples",
                 "amplitude_kg_s")
FAULT_KEYS = ("name", "magnitudes", "onsets_s", "duration_s")
RANGE_KEYS = ("start", "stop", "num")


def hint(value, allowed, fold_case: bool = False) -> str:
    """"; did you mean 'x'?" for the allowed value nearest `value`, or ""."""
    names = {(a.lower() if fold_case else a): a for a in allowed}
    key = str(value).lower() if fold_case else str(value)
    near = difflib.get_close_matches(key, list(names), n=1)
    return f"; did you mean {names[near[0]]!r}?" if near else ""


def check_keys(table: dict, allowed, where: str) -> None:
    for k in table:
        if k not in allowed:
            raise UnknownKeyError(f"{where}: unknown key {k!r}{hint(k, allowed)} (allowed: "
                                  f"{', '.join(allowed)})")


def number(v, key: str, *, integer=False, lo=None, hi=None, lo_open=False, allow_inf=False):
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


# ------------------------------------------------------------------------------ the tables


def _magnitudes(v, where: str, name: str) -> tuple[float, ...]:
    if isinstance(v, dict):
        check_keys(v, RANGE_KEYS, f"{where}.magnitudes")
        missing = [k for k in RANGE_KEYS if k not in v]
        if missing:
            raise SweepConfigError(f"{where}.magnitudes: a range needs start, stop and num; "
                                   f"missing {missing}")
        a = number(v["start"], f"{where}.magnitudes.start")
        b = number(v["stop"], f"{where}.magnitudes.stop")
        num = number(v["num"], f"{where}.magnitudes.num", integer=True, lo=0)
        vals = np.linspace(a, b, num).tolist()
    elif isinstance(v, list):
        vals = [number(x, f"{where}.magnitudes[{i}]") for i, x in enumerate(v)]
    else:
        vals = [number(v, f"{where}.magnitudes")]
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


def _sensor_table(t: dict, key: str, where: str) -> tuple[float, ...]:
    """`sensor_lag_s` / `sensor_resolution`: {speed, pressure, temperature, afr} >= 0,
    each optional (0 = off)."""
    v = t.get(key, {})
    if not isinstance(v, dict):
        raise EngineConfigError(f"{where}.{key} must be a table {{speed = .., pressure = .., "
                                f"temperature = .., afr = ..}}, got {v!r}")
    for name in v:
        if name not in mj.OUTPUT_NAMES:
            raise EngineConfigError(f"{where}.{key}: unknown sensor {name!r}"
                                    f"{hint(name, mj.OUTPUT_NAMES)} (allowed: "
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
        raise error(f"{where}.{key} must be one of {tuple(allowed)}, got {v!r}"
                    f"{hint(v, allowed)}")
    return v


def adapt_table(t, samples: int, warmup: int | None, where: str = "[adapt]") -> fdi.Adaptation:
    """The checked `[adapt]` table as an `fdi.Adaptation` (its defaults the library's).
    The learning samples are never scored: an explicit `warmup_samples` may not be less
    (`resolve` makes them the warm-up otherwise)."""
    if not isinstance(t, dict):
        raise SweepConfigError(f"{where} must be a table")
    check_keys(t, ADAPT_KEYS, where)
    d = fdi.Adaptation()
    lam = float(number(t.get("forgetting", float(d.forgetting)), f"{where}.forgetting",
                        lo=0.0, lo_open=True, hi=1.0))
    hold = number(t.get("hold_off_samples", int(d.hold_off)), f"{where}.hold_off_samples",
                   integer=True, lo=0)
    learn = number(t.get("learn_samples", int(d.learn)), f"{where}.learn_samples",
                    integer=True, lo=0, hi=samples - 1)
    p0 = float(number(t.get("p0", float(d.p0)), f"{where}.p0", lo=0.0, lo_open=True))
    features = _choice(t, "features", fdi.ADAPTATION_FEATURES, d.features, where,
                       SweepConfigError)
    if warmup is not None and warmup < learn:
        raise SweepConfigError(f"warmup_samples ({warmup}) must be >= {where}.learn_samples "
                               f"({learn}): the learning samples raise no alarm and are not "
                               "scored")
    return fdi.Adaptation(lam, hold, learn, p0, features)


def _plant(t: dict, where: str) -> tuple[str, ...]:
    """`plant`: preset names of `mvem_jax.PLANT_PRESETS`, comma-separated (default
    "nominal"), checked by `mvem_jax.make_plant` (its error has the did-you-mean)."""
    v = t.get("plant", "nominal")
    if not isinstance(v, str):
        raise EngineConfigError(f"{where}.plant must be a string of preset names, e.g. "
                                f"\"mismatched\" or \"mismatched,adiabatic\", got {v!r} "
                                f"(allowed: {', '.join(mj.PLANT_NAMES)})")
    try:
        mj.make_plant(v)
    except ValueError as e:  # "plant: unknown preset 'x'; did you mean ...? (allowed: ...)"
        raise EngineConfigError(f"{where}.{e}") from None
    return tuple(n.strip() for n in v.split(","))


def _check_plant(t: dict, names: tuple[str, ...], where: str) -> None:
    """A plant that disperses the engines takes no `dispersion`; the adiabatic preset no
    explicit isothermal manifold."""
    plant = ",".join(names)
    if mj.make_plant(names).dispersion and t.get("dispersion"):
        raise EngineConfigError(
            f"{where}: plant = {plant!r} disperses the engines itself (preset "
            "'dispersion'), and dispersion is given too: give one of them (drop "
            "dispersion, or name the plant's other presets with your dispersion)")
    if "adiabatic" in names and t.get("pressure_form") == "isothermal":
        raise EngineConfigError(f"{where}: plant = {plant!r} runs the adiabatic manifold, "
                                "but pressure_form = \"isothermal\"; drop one of them")


def engine_table(t, where: str = "[engine]"):
    """The checked `[engine]` table as an `EngineSpec`."""
    if not isinstance(t, dict):
        raise EngineConfigError(f"{where} must be a table")
    check_keys(t, ENGINE_KEYS, where)
    plant = _plant(t, where)
    _check_plant(t, plant, where)
    disp = t.get("dispersion", {})
    if not isinstance(disp, dict):
        raise EngineConfigError(f"{where}.dispersion must be a table {{name = relative std}}, "
                                f"e.g. {{ V_i = 0.03 }}, got {disp!r}")
    rels = []
    for name, rel in disp.items():
        if name not in mj.PARAM_NAMES:
            raise EngineConfigError(f"{where}.dispersion: unknown parameter {name!r}"
                                    f"{hint(name, mj.PARAM_NAMES, fold_case=True)} "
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
        distribution=_choice(t, "distribution", fdi.sweep.DISTRIBUTIONS, "normal", where),
        pressure_form=_choice(t, "pressure_form", mj.PRESSURE_FORMS, "isothermal", where),
        delay_mode=_choice(t, "delay_mode", mj.DELAY_MODES, "lag", where),
        sensor_lag_s=_sensor_table(t, "sensor_lag_s", where),
        sensor_resolution=_sensor_table(t, "sensor_resolution", where), plant=plant)


def _schedule(t: dict, where: str) -> ScheduleAxis:
    if not isinstance(t, dict):
        raise SweepConfigError(f"{where} must be a table")
    check_keys(t, SCHEDULE_KEYS, where)
    kind = _choice(t, "kind", fdi.sweep.SCHEDULE_KINDS, "ras", where, SweepConfigError)
    d = ScheduleAxis()
    lo = float(number(t.get("low_deg", d.low_deg), f"{where}.low_deg", lo=15.0, hi=90.0))
    hi = float(number(t.get("high_deg", d.high_deg), f"{where}.high_deg", lo=15.0, hi=90.0))
    if lo >= hi:
        raise SweepConfigError(f"{where}: low_deg ({lo}) must be < high_deg ({hi})")
    hmin = number(t.get("hold_min_samples", d.hold_min_samples), f"{where}.hold_min_samples",
                   integer=True, lo=1)
    hmax = number(t.get("hold_max_samples", d.hold_max_samples), f"{where}.hold_max_samples",
                   integer=True, lo=1)
    if hmin > hmax:
        raise SweepConfigError(f"{where}: hold_min_samples ({hmin}) must be <= "
                               f"hold_max_samples ({hmax})")
    if "amplitude_kg_s" in t and kind != "prbs":
        raise SweepConfigError(f"{where}.amplitude_kg_s applies to kind = 'prbs' only "
                               f"(this schedule is {kind!r})")
    amp = float(number(t.get("amplitude_kg_s", DEFAULT_PRBS_AMPLITUDE),
                        f"{where}.amplitude_kg_s", lo=0.0, hi=1e-3)) if kind == "prbs" else 0.0
    return ScheduleAxis(kind, lo, hi, int(hmin), int(hmax), amp)


def detector_table(det, where: str, path: Path | None, check_model: bool) -> dict:
    """The checked `[detector]` table: `{"train": "reproduce", "quick", "seed"}` or
    `{"model": Path}` (relative to the config file's folder)."""
    if not isinstance(det, dict):
        raise SweepConfigError(f"{where}: a [detector] table is required (train = "
                               "\"reproduce\", or model = \"DIR\")")
    check_keys(det, DETECTOR_KEYS, "[detector]")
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
        return {"train": "reproduce", "quick": quick,
                "seed": number(det.get("seed", 0), "[detector].seed", integer=True, lo=0)}
    for k in ("quick", "seed"):
        if k in det:
            raise SweepConfigError(f"[detector].{k} applies to train = \"reproduce\" only")
    if not isinstance(det["model"], str) or not det["model"]:
        raise SweepConfigError(f"[detector].model must be a folder name, got "
                               f"{det['model']!r}")
    model = Path(det["model"]).expanduser()
    if not model.is_absolute() and path is not None:
        model = path.parent / model
    try:
        if check_model:
            fdi.read_detector_meta(model)
    except FileNotFoundError as e:
        raise ModelNotFoundError(f"[detector].model: {e}") from None
    return {"model": model}


def schedule_tables(sched) -> tuple[ScheduleAxis, ...]:
    """`[schedule]`, or `[[schedule]]` repeated (`schedule_id` is the index)."""
    tables = sched if isinstance(sched, list) else [sched]
    if not tables:
        raise EmptyGridError("[[schedule]] lists no schedule")
    schedules = tuple(_schedule(t, "[schedule]" if not isinstance(sched, list)
                                else f"[[schedule]] #{i}") for i, t in enumerate(tables))
    kinds = {s.kind == "staircase" for s in schedules}
    if len(kinds) > 1:
        raise SweepConfigError("a sweep cannot mix staircase schedules with ras/prbs ones "
                               "(they compile differently); run two sweeps")
    return schedules


def fault_tables(faults_raw, where: str, dt: float) -> tuple[FaultAxis, ...]:
    """The `[[fault]]` entries."""
    if faults_raw is None or faults_raw == []:
        raise EmptyGridError(f"{where}: no [[fault]] entries: the grid is empty")
    if not isinstance(faults_raw, list):
        raise SweepConfigError("fault must be an array of tables: write [[fault]]")
    faults = []
    for i, f in enumerate(faults_raw):
        fw = f"[[fault]] #{i}"
        if not isinstance(f, dict):
            raise SweepConfigError(f"{fw} must be a table")
        check_keys(f, FAULT_KEYS, fw)
        missing = [k for k in FAULT_KEYS if k not in f]
        if missing:
            raise SweepConfigError(f"{fw}: missing key(s) {missing}")
        name = f["name"]
        if name not in mj.FAULT_NAMES:
            raise SweepConfigError(f"{fw}.name: unknown fault {name!r}"
                                   f"{hint(name, mj.FAULT_NAMES)} (allowed: "
                                   f"{', '.join(mj.FAULT_NAMES)})")
        mags = _magnitudes(f["magnitudes"], fw, name)
        on = f["onsets_s"] if isinstance(f["onsets_s"], list) else [f["onsets_s"]]
        onsets = tuple(float(number(x, f"{fw}.onsets_s[{j}]", lo=0.0)) for j, x in
                       enumerate(on))
        dur = float(number(f["duration_s"], f"{fw}.duration_s", lo=0.0, lo_open=True,
                            allow_inf=True))
        if not math.isinf(dur) and round(dur / dt) < 1:
            raise SweepConfigError(f"{fw}.duration_s ({dur} s) is shorter than one sample")
        if not mags or not onsets:
            raise EmptyGridError(f"{fw} has no {'magnitudes' if not mags else 'onsets_s'}: "
                                 "the grid is empty")
        faults.append(FaultAxis(name, mags, onsets, dur))
    return tuple(faults)
