"""The sweep config: the checked TOML (`load_config`; `fdi.commands.sweep` documents the
keys), the one step that resolves it into a `fdi.sweep.SweepSpec` once the detector is
known (`resolve`), and the memory estimate of one chunk (`check_memory`)."""

from __future__ import annotations

import dataclasses
import functools
import math
import tomllib
from pathlib import Path

import fdi
import mvem_jax as mj
from fdi.sweep import EngineSpec, FaultAxis, ScheduleAxis, SweepSpec

from ._schema import (
    DTYPES,
    TOP_KEYS,
    ChunkTooLargeError,
    EmptyGridError,
    SweepConfigError,
    adapt_table,
    check_keys,
    detector_table,
    engine_table,
    fault_tables,
    hint,
    number,
    schedule_tables,
)

DEFAULT_NOISE = fdi.TrainConfig.noise  # the noise the `reproduce` detector is trained with
DEFAULT_WARMUP = DEFAULT_GRACE = 50  # samples, when neither the config nor the detector says
MEMORY_FRACTION = 0.8  # of the available RAM one chunk may take


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """A checked sweep config (`load_config`): the TOML's values with the library's types
    (`FaultAxis`, `ScheduleAxis`, `EngineSpec`, `fdi.Adaptation`); `warmup` and `grace`
    are None where the config leaves them to `resolve`."""

    samples: int
    dt: float
    seeds: int
    noise: float
    chunk: int
    seed: int
    warmup: int | None
    grace: int | None
    detector: dict  # {"train": "reproduce", "quick": bool, "seed": int} or {"model": Path}
    schedules: tuple[ScheduleAxis, ...]
    faults: tuple[FaultAxis, ...]
    path: Path | None = None
    dtype: str = "float64"  # of the engine, the detector and the scoring
    engine: EngineSpec | None = None  # None: no [engine] table
    adapt: fdi.Adaptation | None = None  # None: no [adapt] table
    controller: str = "paper"  # the ECU's PID (mvem_jax.controller_gains): "paper" | "tuned"

    def as_dict(self) -> dict:
        """The normalised config (defaults filled in) as written into summary.json; an
        `engine` (`adapt`) entry only when the config has an `[engine]` (`[adapt]`) table.
        Computed once per config (the same dict on every call: do not modify it)."""
        return self._dict

    @functools.cached_property
    def _dict(self) -> dict:
        det = {k: (str(v) if isinstance(v, Path) else v) for k, v in self.detector.items()}
        extra = {} if self.engine is None else {"engine": self.engine.as_dict()}
        if self.adapt is not None:
            a = self.adapt
            extra["adapt"] = {"forgetting": float(a.forgetting),
                              "hold_off_samples": int(a.hold_off),
                              "learn_samples": int(a.learn), "p0": float(a.p0),
                              "features": a.features}
        return {
            "samples": self.samples, "dt": self.dt, "seeds": self.seeds, "noise": self.noise,
            "chunk": self.chunk, "seed": self.seed, "warmup_samples": self.warmup,
            "grace_samples": self.grace, "dtype": self.dtype,
            "controller": self.controller, "detector": det,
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


def parse_config(raw: dict, path: Path | None = None, *, check_model: bool = True
                 ) -> SweepConfig:
    """Check a parsed TOML document and normalise it (named errors, `fdi.commands.sweep`);
    `check_model=False` skips the check that `[detector] model` exists (a process of a
    multi-process sweep other than 0 gets the detector from process 0)."""
    where = str(path) if path else "config"
    check_keys(raw, TOP_KEYS, where)
    samples = number(raw.get("samples", 2070), "samples", integer=True, lo=10)
    dt = float(number(raw.get("dt", 0.1), "dt", lo=0.0, lo_open=True, hi=10.0))
    seeds = number(raw.get("seeds", 1), "seeds", integer=True, lo=0)
    noise = raw.get("noise", "default")
    if noise == "default":
        noise = DEFAULT_NOISE
    elif isinstance(noise, str):
        raise SweepConfigError(f"noise must be \"default\" or a number, got {noise!r}")
    noise = float(number(noise, "noise", lo=0.0, hi=0.5))
    chunk = number(raw.get("chunk", 1024), "chunk", integer=True, lo=1)
    seed = number(raw.get("seed", 0), "seed", integer=True, lo=0, hi=2**31 - 1)
    warmup = raw.get("warmup_samples")
    grace = raw.get("grace_samples")
    if warmup is not None:
        warmup = number(warmup, "warmup_samples", integer=True, lo=0, hi=samples - 1)
    if grace is not None:
        grace = number(grace, "grace_samples", integer=True, lo=0)
    dtype = raw.get("dtype", "float64")
    if dtype not in DTYPES:
        raise SweepConfigError(f"dtype must be one of {DTYPES}, got {dtype!r}")

    controller = raw.get("controller", "paper")
    if controller not in mj.CONTROLLERS:
        raise SweepConfigError(f"controller must be one of {mj.CONTROLLERS}, got "
                               f"{controller!r}{hint(controller, mj.CONTROLLERS)}")
    detector = detector_table(raw.get("detector"), where, path, check_model)

    schedules = schedule_tables(raw.get("schedule", {}))
    adapt = adapt_table(raw["adapt"], samples, warmup) if "adapt" in raw else None
    faults = fault_tables(raw.get("fault"), where, dt)
    if seeds == 0:
        raise EmptyGridError("seeds = 0: the grid is empty")
    engine = engine_table(raw["engine"]) if "engine" in raw else None
    return SweepConfig(samples, dt, seeds, noise, chunk, seed, warmup, grace, detector,
                       schedules, faults, path, dtype, engine, adapt, controller)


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


def resolve(cfg: SweepConfig, detector_meta: dict) -> SweepSpec:
    """The `SweepSpec` of `cfg` for a detector saved with `detector_meta` (its
    `fdi.save_detector` meta). The warm-up is `warmup_samples`, else `[adapt]
    learn_samples`, else the warm-up the detector was trained with (`config.warmup` of
    its meta), else `DEFAULT_WARMUP`; the grace likewise (no `[adapt]` step). Every onset
    must lie in the scored run, samples warm-up .. samples - 1 (a `SweepConfigError`)."""
    trained = detector_meta.get("config", {}) if isinstance(detector_meta, dict) else {}
    warmup = cfg.warmup
    if warmup is None:
        warmup = (int(cfg.adapt.learn) if cfg.adapt is not None
                  else int(trained.get("warmup", DEFAULT_WARMUP)))
    grace = cfg.grace if cfg.grace is not None else int(trained.get("grace", DEFAULT_GRACE))
    for i, f in enumerate(cfg.faults):
        for x in f.onsets_s:
            k = round(x / cfg.dt)
            if k < warmup or k >= cfg.samples:
                raise SweepConfigError(
                    f"[[fault]] #{i}.onsets_s: onset {x} s (sample {k}) must lie in the "
                    f"scored run, samples {warmup}..{cfg.samples - 1} (warm-up {warmup} "
                    f"samples, dt {cfg.dt} s)")
    engine = {} if cfg.engine is None else {"options": cfg.engine.options,
                                            "sensors": cfg.engine.sensors,
                                            "plant": cfg.engine.plant}
    return SweepSpec(n_samples=cfg.samples, dt=cfg.dt, warmup=warmup, grace=grace,
                     seed=cfg.seed, noise=cfg.noise,
                     staircase=cfg.schedules[0].kind == "staircase", **engine)


def check_memory(chunk: int, samples: int, n_devices: int = 1, available: int | None = None,
                 itemsize: int = 8, multiple: int = 1) -> None:
    """Raise `ChunkTooLargeError` when a chunk would not fit in memory (estimate of
    `fdi.sweep.bytes_per_scenario`)."""
    available = fdi.sweep.available_memory_bytes() if available is None else available
    if available is None:
        return
    per = fdi.sweep.bytes_per_scenario(samples, itemsize)
    size = fdi.sweep.padded_chunk_size(chunk, n_devices, multiple)
    if size * per > MEMORY_FRACTION * available:
        most = max(int(MEMORY_FRACTION * available // per), 0)
        raise ChunkTooLargeError(
            f"chunk = {chunk}: {size} scenarios x {samples} samples need about "
            f"{size * per / 2**30:.1f} GiB ({per / 2**20:.2f} MiB each), more than "
            f"{MEMORY_FRACTION:.0%} of the {available / 2**30:.1f} GiB available; use "
            f"chunk <= {most}")

