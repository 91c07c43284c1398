"""Throttle schedules and fuel excitation as data: seeded, pure, `jit`/`vmap`-able.

The seed paper (section 1) excites the open-loop engine with a random amplitude sequence
(RAS) on the throttle, and recommends a pseudo-random binary sequence (PRBS) superimposed
on the control signal for persistent excitation of the closed loop; its section 4.2 uses a
staircase, 20 -> 60 deg by 5 deg, each level held 20 samples of 0.1 s (its Fig. 11).

Conventions shared by every function here:

- Time is in samples (the controller period, 0.1 s by default); one value per sample,
  held between samples (zero-order hold) by the rollout.
- Integers that fix an output shape (`n_samples`, `clock_samples`, `order`) are static
  Python ints. Levels, bounds, hold lengths and amplitudes may be traced arrays, so `vmap`
  over them works and new values do not recompile.
- A `jax.random` key is the seed: the same key gives the same schedule, and `vmap` over a
  batch of keys gives a batch of realisations.
- Bad concrete values raise a `ValueError` naming the argument and its allowed range before
  anything is traced; traced values are checked with `eqx.error_if`, whose return value is
  threaded into the result.
"""

from __future__ import annotations

import operator
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from ._checks import check_noise_key
from ._checks import concrete as _concrete

THROTTLE_MIN_DEG = 15.0  # closed plate (docs/engine.md: alpha_0 = 15 deg); beta_1 is invalid below
THROTTLE_MAX_DEG = 90.0  # wide open
PAPER_STAIRCASE_LEVELS_DEG = (20.0, 25.0, 30.0, 35.0, 40.0, 45.0, 50.0, 55.0, 60.0)
DEFAULT_PRBS_AMPLITUDE_KG_S = 5e-5
SCHEDULE_KINDS = ("staircase", "ras", "prbs", "trace")

# Feedback taps of maximal-length Fibonacci LFSRs (Xilinx XAPP052 table): the register of
# order n with these taps runs through all 2**n - 1 non-zero states. tests/test_schedules.py
# checks that each polynomial is primitive over GF(2).
_LFSR_TAPS = {
    2: (2, 1), 3: (3, 2), 4: (4, 3), 5: (5, 3), 6: (6, 5), 7: (7, 6), 8: (8, 6, 5, 4),
    9: (9, 5), 10: (10, 7), 11: (11, 9), 12: (12, 11, 10, 4), 13: (13, 12, 11, 8),
    14: (14, 13, 12, 2), 15: (15, 14), 16: (16, 15, 13, 4), 17: (17, 14), 18: (18, 11),
    19: (19, 18, 17, 14), 20: (20, 17), 21: (21, 19), 22: (22, 21), 23: (23, 18),
    24: (24, 23, 22, 17), 25: (25, 22), 26: (26, 6, 2, 1), 27: (27, 5, 2, 1), 28: (28, 25),
    29: (29, 27), 30: (30, 6, 4, 1), 31: (31, 28), 32: (32, 22, 2, 1),
}  # fmt: skip
_RANGE = f"[{THROTTLE_MIN_DEG:g}, {THROTTLE_MAX_DEG:g}] deg"


# --------------------------------------------------------------------------- helpers


def _as_float(x) -> Array:
    """A floating array, never weak-typed (so Python floats and arrays share one compile)."""
    x = jnp.asarray(x)
    return x.astype(x.dtype if jnp.issubdtype(x.dtype, jnp.floating) else float)


def _static_int(name: str, value, minimum: int = 1) -> int:
    """A shape-fixing integer: must be a concrete Python int >= `minimum`."""
    try:
        if isinstance(value, bool):
            raise TypeError
        value = operator.index(value)
    except TypeError:
        raise TypeError(
            f"`{name}` must be a static Python int (it fixes an array shape), got {value!r}"
        ) from None
    if value < minimum:
        raise ValueError(f"`{name}` must be an int >= {minimum}, got {value}")
    return value


def _check_throttle(name: str, x) -> Array:
    """`x` as a floating array; every element finite and within the throttle range."""
    msg = f"`{name}` must be finite and within the throttle range {_RANGE}"
    c = _concrete(x)  # before any jnp op: inside `jit` even a constant's result is traced
    x = _as_float(x)
    if c is not None:
        c = c.astype(float)
        bad = ~(np.isfinite(c) & (c >= THROTTLE_MIN_DEG) & (c <= THROTTLE_MAX_DEG))
        if np.any(bad):
            raise ValueError(f"{msg}; got {c[bad] if c.ndim else c}")
        return x
    ok = jnp.isfinite(x) & (x >= THROTTLE_MIN_DEG) & (x <= THROTTLE_MAX_DEG)
    return eqx.error_if(x, ~jnp.all(ok), msg)


def _check_hold(name: str, x) -> Array:
    """Hold length(s) in samples: integers >= 1."""
    c = _concrete(x)
    if c is not None:
        if not np.issubdtype(c.dtype, np.number) or np.any(c != np.round(c)) or np.any(c < 1):
            raise ValueError(f"`{name}` must be integer hold length(s) >= 1 sample, got {c}")
        return jnp.asarray(c.astype(np.int64) if c.dtype.kind == "f" else c)
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.integer):
        raise TypeError(f"`{name}` must have an integer dtype when traced, got {x.dtype}")
    return eqx.error_if(x, jnp.any(x < 1), f"`{name}` must be hold length(s) >= 1 sample")


# The numerical cores are jitted (shape-fixing ints static) so that eager calls compile once
# per shape instead of dispatching op by op; inside an outer `jit`/`vmap` they just inline.
@eqx.filter_jit
def _hold_levels(levels: Array, holds: Array, n_samples: int) -> Array:
    """Level k held for holds[k] samples, back to back from sample 0; past the last
    segment the last level is held; truncated to `n_samples`. No Python loop over traced
    values: the segment of sample i is the number of segment ends <= i, i.e.
    `searchsorted(ends, i, side="right")`, done as an O(n) scatter of the ends and a
    cumsum (cheaper to compile than searchsorted's loop)."""
    ends = jnp.cumsum(holds)
    idx = jnp.cumsum(jnp.zeros(n_samples, ends.dtype).at[ends].add(1, mode="drop"))
    return levels[jnp.minimum(idx, levels.shape[0] - 1)]


def _check_key(key) -> None:
    if key is None:
        raise ValueError("`key` must be a jax.random key (the schedule's seed), got None")
    check_noise_key(0.0, key, "`key`")


# --------------------------------------------------------------------------- throttle


def staircase(
    levels_deg: ArrayLike | Sequence[float] = PAPER_STAIRCASE_LEVELS_DEG,
    hold_samples: int | ArrayLike = 20,
    n_samples: int | None = None,
) -> Float[Array, " n_samples"]:
    """A staircase of throttle levels, each held a number of samples.

    The defaults are the paper's Fig. 11: 20, 25, ..., 60 deg, each held 20 samples
    (2 s at 0.1 s), 180 samples in all.

    **Arguments:**

    - `levels_deg`: the levels in order, shape `(L,)`, deg, within [15, 90]. May be traced.
    - `hold_samples`: samples per level, an int or one int per level (shape `(L,)`),
      each >= 1. May be traced if `n_samples` is given.
    - `n_samples`: static output length. `None` gives exactly the sum of the holds; a
      longer length holds the last level, a shorter one truncates.

    **Returns:** throttle angle per sample, deg, shape `(n_samples,)`.
    """
    shape = np.shape(levels_deg)
    if len(shape) != 1 or shape[0] == 0:
        raise ValueError(f"`levels_deg` must be a non-empty 1-D sequence, got shape {shape}")
    levels = _check_throttle("levels_deg", levels_deg)
    holds = _check_hold("hold_samples", hold_samples)
    if holds.ndim > 1 or (holds.ndim == 1 and holds.shape != levels.shape):
        raise ValueError(
            f"`hold_samples` must be an int or have the shape of `levels_deg` {levels.shape}, "
            f"got shape {holds.shape}"
        )
    holds = jnp.broadcast_to(holds, levels.shape)
    if n_samples is None:
        c = _concrete(hold_samples)
        if c is None:
            raise ValueError("`n_samples` must be given when `hold_samples` is traced")
        n_samples = int(np.broadcast_to(c, levels.shape).sum())
    n_samples = _static_int("n_samples", n_samples)
    return _hold_levels(levels, holds, n_samples)


def random_amplitude_sequence(
    key: PRNGKeyArray,
    n_samples: int,
    low_deg: float | ArrayLike = 20.0,
    high_deg: float | ArrayLike = 60.0,
    hold_min_samples: int | ArrayLike = 10,
    hold_max_samples: int | ArrayLike = 40,
) -> Float[Array, " n_samples"]:
    """A random amplitude sequence (RAS): random levels held for random lengths.

    Segment levels are i.i.d. uniform on `[low_deg, high_deg]`; segment lengths are
    i.i.d. uniform integers on `[hold_min_samples, hold_max_samples]` (both ends
    included). Segments follow each other from sample 0 and the last one is cut at
    `n_samples`. `n_samples` levels and lengths are always drawn (enough, since every
    length is >= 1), so a realisation depends only on the key, `n_samples` and the
    bounds, whether the bounds are concrete or traced.

    **Arguments:**

    - `key`: a `jax.random` key, the seed.
    - `n_samples`: static output length, >= 1.
    - `low_deg`, `high_deg`: level bounds, deg, within [15, 90] and `low_deg < high_deg`.
      May be traced.
    - `hold_min_samples`, `hold_max_samples`: hold-length bounds in samples, integers
      with `1 <= hold_min_samples <= hold_max_samples`. May be traced (integer dtype).

    **Returns:** throttle angle per sample, deg, shape `(n_samples,)`.
    """
    _check_key(key)
    n_samples = _static_int("n_samples", n_samples)
    if np.ndim(low_deg) or np.ndim(high_deg):
        raise ValueError("`low_deg` and `high_deg` must be scalars")
    lo_c, hi_c = _concrete(low_deg), _concrete(high_deg)
    low = _check_throttle("low_deg", low_deg)
    high = _check_throttle("high_deg", high_deg)
    msg = "`low_deg` must be < `high_deg`"
    if lo_c is not None and hi_c is not None:
        if lo_c >= hi_c:
            raise ValueError(f"{msg}, got low_deg={lo_c:g}, high_deg={hi_c:g}")
    else:
        low = eqx.error_if(low, low >= high, msg)
    if np.ndim(hold_min_samples) or np.ndim(hold_max_samples):
        raise ValueError("`hold_min_samples` and `hold_max_samples` must be scalars")
    hmin_c, hmax_c = _concrete(hold_min_samples), _concrete(hold_max_samples)
    hmin = _check_hold("hold_min_samples", hold_min_samples)
    hmax = _check_hold("hold_max_samples", hold_max_samples)
    msg = "`hold_min_samples` must be <= `hold_max_samples`"
    if hmin_c is not None and hmax_c is not None:
        if hmin_c > hmax_c:
            raise ValueError(f"{msg}, got {int(hmin_c)} > {int(hmax_c)}")
    else:
        hmin = eqx.error_if(hmin, hmin > hmax, msg)

    return _ras_core(key, n_samples, low, high, hmin, hmax)


@eqx.filter_jit
def _ras_core(key, n_samples: int, low, high, hmin, hmax) -> Array:
    # One uniform draw serves levels and lengths (one random kernel to compile, not the
    # five of split + uniform + randint). floor(u * span) is uniform on {0..span-1} up to
    # the float grid of u (2**-52 in float64); the minimum guards float rounding.
    u = jax.random.uniform(key, (2, n_samples), jnp.result_type(low, high))
    levels = low + (high - low) * u[0]
    span = hmax - hmin + 1
    holds = jnp.minimum(hmin + jnp.floor(u[1] * span).astype(hmin.dtype), hmax)
    return _hold_levels(levels, holds, n_samples)


def from_trace(throttle_deg: ArrayLike) -> Float[Array, " n_samples"]:
    """A user-supplied throttle trace, validated.

    **Arguments:**

    - `throttle_deg`: one angle per sample, deg, 1-D and non-empty, every value finite
      and within [15, 90]. May be traced (checked with `eqx.error_if`).

    **Returns:** the trace as a floating JAX array, shape `(n_samples,)`.
    """
    shape = np.shape(throttle_deg)
    if len(shape) != 1 or shape[0] == 0:
        raise ValueError(f"`throttle_deg` must be a non-empty 1-D trace, got shape {shape}")
    return _check_throttle("throttle_deg", throttle_deg)


# --------------------------------------------------------------------------- fuel PRBS


def _lfsr_bits(state: Array, taps_mask: Array, register_mask: Array, n_bits: int) -> Array:
    """`n_bits` output bits of a Fibonacci LFSR started at `state` (uint32, non-zero).

    The feedback bit is the parity of the tapped bits, a_k = XOR_t a_{k-t}; it is shifted
    in at bit 0 and is the output. Taps and register length are data, not code, so one
    compilation serves every order."""

    def step(s, _):
        fb = lax.population_count(s & taps_mask) & 1
        return ((s << 1) | fb) & register_mask, fb

    _, bits = lax.scan(step, state, None, length=n_bits)
    return bits


def prbs(
    key: PRNGKeyArray,
    n_samples: int,
    amplitude: float | ArrayLike,
    clock_samples: int = 1,
    order: int | None = None,
    method: str = "lfsr",
) -> Float[Array, " n_samples"]:
    """A pseudo-random binary sequence of +/-`amplitude`, changing only on clock edges.

    With `method="lfsr"` (default) this is the classic PRBS: the output bit of a
    maximal-length linear-feedback shift register of `order` bits (period
    `2**order - 1` clock periods; over one period it is +amplitude once more often than
    -amplitude, mean `amplitude / (2**order - 1)`). The key draws the register's non-zero
    start state, so different keys give cyclic shifts (random phases) of the same
    m-sequence. With `method="random"` the bit of each clock period is an independent fair
    coin flip instead (independent realisations, no period).

    Sample i takes the bit of clock period `i // clock_samples`, so switches happen only
    at samples that are multiples of `clock_samples`.

    Meant to be added to the fuel command (kg/s), the paper's recipe for persistent
    excitation under closed-loop control; see `prbs_fuel_check` for keeping the fuel
    positive.

    **Arguments:**

    - `key`: a `jax.random` key, the seed.
    - `n_samples`: static output length, >= 1.
    - `amplitude`: the half-height, >= 0, in the unit of the signal it perturbs (kg/s for
      fuel). May be traced.
    - `clock_samples`: static samples per clock period (bit), >= 1.
    - `order`: static register length, 2..32. `None` picks the shortest register whose
      period covers the record (`2**order - 1 >= ceil(n_samples / clock_samples)`), so no
      pattern repeats within it. Ignored by `method="random"`.
    - `method`: `"lfsr"` or `"random"`.

    **Returns:** the sequence, shape `(n_samples,)`.
    """
    _check_key(key)
    n_samples = _static_int("n_samples", n_samples)
    clock_samples = _static_int("clock_samples", clock_samples)
    if np.ndim(amplitude):
        raise ValueError(f"`amplitude` must be a scalar, got shape {np.shape(amplitude)}")
    msg = "`amplitude` must be finite and >= 0"
    c = _concrete(amplitude)
    amp = _as_float(amplitude)
    if c is not None:
        if not (np.isfinite(c) and c >= 0):
            raise ValueError(f"{msg}, got {c}")
    else:
        amp = eqx.error_if(amp, ~(jnp.isfinite(amp) & (amp >= 0)), msg)
    n_clocks = -(-n_samples // clock_samples)
    if method == "lfsr":
        if order is None:
            order = max(2, min(32, int(n_clocks).bit_length()))  # 2**order - 1 >= n_clocks
        order = _static_int("order", order, minimum=2)
        if order not in _LFSR_TAPS:
            raise ValueError(f"`order` must be an int in [2, 32], got {order}")
        taps_mask = np.uint32(sum(1 << (t - 1) for t in _LFSR_TAPS[order]))
        register_mask = np.uint32((1 << order) - 1)
    elif method == "random":
        taps_mask = register_mask = np.uint32(0)
    else:
        raise ValueError(f"`method` must be one of 'lfsr', 'random', got {method!r}")
    taps_mask, register_mask = (jnp.asarray(m, jnp.uint32) for m in (taps_mask, register_mask))
    clock = jnp.asarray(clock_samples)
    return _prbs_core(key, amp, clock, taps_mask, register_mask, n_samples, method)


@eqx.filter_jit
def _prbs_core(key, amp, clock, taps_mask, register_mask, n_samples: int, method: str):
    # One bit per sample is drawn (at least one per clock period) and sample i takes bit
    # i // clock: the clock length is data, so it does not recompile either.
    if method == "lfsr":
        # uniform-ish non-zero start state in [1, 2**order - 1]
        state = jax.random.bits(key, (), jnp.uint32) % register_mask + 1
        bits = _lfsr_bits(state, taps_mask, register_mask, n_samples)
    else:
        bits = jax.random.bernoulli(key, 0.5, (n_samples,)).astype(jnp.uint32)
    bits = bits[jnp.arange(n_samples) // clock]
    return amp * (2.0 * bits.astype(amp.dtype) - 1.0)


def prbs_fuel_check(amplitude: float | ArrayLike, min_fuel: float | ArrayLike) -> Array:
    """Check that a fuel PRBS cannot drive the feed-forward fuel negative.

    Clamp semantics: the closed loop clamps the final fuel command at >= 0 (with
    anti-windup), so a too-large PRBS would not crash a rollout, but the clipped
    excitation would no longer be the binary signal asked for. This check rejects it:
    `amplitude` must not exceed the smallest feed-forward fuel the schedule visits.

    **Arguments:**

    - `amplitude`: PRBS half-height, kg/s, >= 0.
    - `min_fuel`: the minimum feed-forward fuel over the schedule, kg/s (a scalar, or a
      fuel trace whose minimum is taken).

    **Returns:** `amplitude` as an array; when either input is traced it carries an
    `eqx.error_if` check, so use the returned value.

    **Raises:** `ValueError` naming `amplitude` if both are concrete and
    `amplitude > min(min_fuel)` or `amplitude < 0`.
    """
    msg = "`amplitude` must be >= 0 and <= `min_fuel` (the smallest feed-forward fuel, kg/s)"
    a_c, f_c = _concrete(amplitude), _concrete(min_fuel)
    amp = _as_float(amplitude)
    fmin = jnp.min(_as_float(min_fuel))
    if a_c is not None and f_c is not None:
        f_c = np.min(f_c)
        if not (np.all(a_c >= 0) and np.all(a_c <= f_c)):
            raise ValueError(
                f"{msg}: a larger PRBS drives the fuel negative; got amplitude={a_c}, "
                f"min_fuel={f_c}"
            )
        return amp
    return eqx.error_if(amp, jnp.any((amp < 0) | (amp > fmin)), msg)


# --------------------------------------------------------------------------- bundle


class Schedule(eqx.Module):
    """The inputs a closed-loop rollout is driven by, one value per sample.

    Build one with `make_schedule`, or directly from two traces of equal shape.
    """

    throttle_deg: Float[Array, " n_samples"] = eqx.field(converter=_as_float)
    """Throttle plate angle, deg, within [15, 90]."""
    fuel_offset_kg_s: Float[Array, " n_samples"] = eqx.field(converter=_as_float)
    """Added to the controller's fuel command, kg/s; zeros unless a PRBS excites it."""

    def __check_init__(self):
        if self.throttle_deg.ndim < 1 or self.throttle_deg.shape != self.fuel_offset_kg_s.shape:
            raise ValueError(
                "`throttle_deg` and `fuel_offset_kg_s` must be traces of equal shape, got "
                f"{self.throttle_deg.shape} and {self.fuel_offset_kg_s.shape}"
            )

    @property
    def n_samples(self) -> int:
        return self.throttle_deg.shape[-1]


_PARAMS = {
    "staircase": ("levels_deg", "hold_samples"),
    "ras": ("low_deg", "high_deg", "hold_min_samples", "hold_max_samples"),
    "prbs": ("low_deg", "high_deg", "hold_min_samples", "hold_max_samples",
             "amplitude_kg_s", "clock_samples", "order", "method", "min_fuel"),
    "trace": ("throttle_deg",),
}  # fmt: skip
_RAS_PARAMS = _PARAMS["ras"]


def make_schedule(
    kind: str, key: PRNGKeyArray | None = None, n_samples: int | None = None, **params
) -> Schedule:
    """Build a `Schedule` of a named kind.

    - `"staircase"`: `staircase(**params)` (key unused; `n_samples=None` gives its natural
      length, 180 samples for the paper's Fig. 11). Params: `levels_deg`, `hold_samples`.
    - `"ras"`: a random amplitude sequence on the throttle, no fuel offset. Params:
      `low_deg`, `high_deg`, `hold_min_samples`, `hold_max_samples`.
    - `"prbs"`: the paper's closed-loop excitation, a RAS throttle plus a PRBS on the
      fuel. Params: the RAS ones, and `amplitude_kg_s` (default 5e-5 kg/s: about 8 % of
      the model's steady fuel at 20 deg, 6.2e-4 kg/s, and 1.6 % at 60 deg),
      `clock_samples` (default 1, a new bit every sample), `order`, `method` (see `prbs`)
      and optionally `min_fuel` (kg/s) to run `prbs_fuel_check`.
    - `"trace"`: a user trace, `throttle_deg` (validated by `from_trace`), no fuel offset.

    The key is split into a throttle key and a fuel key in the same way for `"ras"` and
    `"prbs"`, so the same key gives the same throttle trace with and without the PRBS.

    **Arguments:**

    - `kind`: one of `"staircase"`, `"ras"`, `"prbs"`, `"trace"` (static).
    - `key`: a `jax.random` key (required for `"ras"` and `"prbs"`).
    - `n_samples`: static length (required for `"ras"` and `"prbs"`).
    - `**params`: per kind, as above; unknown names are an error.

    **Returns:** a `Schedule`.
    """
    if kind not in _PARAMS:
        raise ValueError(f"`kind` must be one of {SCHEDULE_KINDS}, got {kind!r}")
    unknown = sorted(set(params) - set(_PARAMS[kind]))
    if unknown:
        raise ValueError(
            f"unknown parameter(s) {unknown} for schedule kind {kind!r}; allowed: {_PARAMS[kind]}"
        )
    if kind == "staircase":
        throttle = staircase(n_samples=n_samples, **params)
        return Schedule(throttle, jnp.zeros_like(throttle))
    if kind == "trace":
        if "throttle_deg" not in params:
            raise ValueError("schedule kind 'trace' needs the parameter `throttle_deg`")
        throttle = from_trace(params["throttle_deg"])
        if n_samples is not None and _static_int("n_samples", n_samples) != throttle.shape[0]:
            raise ValueError(
                f"`n_samples`={n_samples} disagrees with the trace length {throttle.shape[0]}"
            )
        return Schedule(throttle, jnp.zeros_like(throttle))

    _check_key(key)
    if n_samples is None:
        raise ValueError(f"`n_samples` must be given for schedule kind {kind!r}")
    amplitude = params.get("amplitude_kg_s", DEFAULT_PRBS_AMPLITUDE_KG_S)
    if kind == "prbs" and params.get("min_fuel") is not None:  # fail before any work
        amplitude = prbs_fuel_check(amplitude, params["min_fuel"])
    k_throttle, k_fuel = jax.random.split(key)
    ras = {k: v for k, v in params.items() if k in _RAS_PARAMS}
    throttle = random_amplitude_sequence(k_throttle, n_samples, **ras)
    if kind == "ras":
        return Schedule(throttle, jnp.zeros_like(throttle))
    fuel = prbs(
        k_fuel,
        n_samples,
        amplitude,
        clock_samples=params.get("clock_samples", 1),
        order=params.get("order"),
        method=params.get("method", "lfsr"),
    )
    return Schedule(throttle, fuel.astype(throttle.dtype))
