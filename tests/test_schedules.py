"""Throttle schedules and the fuel PRBS: exact values, statistics, jit/vmap, bad input."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mvem_jax._schedules import (
    _LFSR_TAPS,
    DEFAULT_PRBS_AMPLITUDE_KG_S,
    SCHEDULE_KINDS,
    Schedule,
    from_trace,
    make_schedule,
    prbs,
    prbs_fuel_check,
    random_amplitude_sequence,
    staircase,
)

KEY = jax.random.key(0)
N = 400  # one record length for most tests, so they share compilations
KEYS = jax.random.split(KEY, 8)


def _runs(x):
    """(values, lengths) of the maximal constant runs of a 1-D array."""
    x = np.asarray(x)
    starts = np.flatnonzero(np.r_[True, x[1:] != x[:-1]])
    lengths = np.diff(np.r_[starts, x.size])
    return x[starts], lengths, starts


# --------------------------------------------------------------------------- staircase


def test_staircase_paper_fig11_exact():
    x = staircase()
    expected = np.repeat(np.arange(20.0, 61.0, 5.0), 20)
    assert x.shape == (180,)
    assert x.dtype == jnp.float64
    np.testing.assert_array_equal(np.asarray(x), expected)


def test_staircase_pad_truncate_and_per_level_holds():
    np.testing.assert_array_equal(
        staircase((20, 30), 3, n_samples=9), [20, 20, 20, 30, 30, 30, 30, 30, 30]
    )
    np.testing.assert_array_equal(staircase((20, 30), 3, n_samples=4), [20, 20, 20, 30])
    np.testing.assert_array_equal(staircase((20, 30, 40), (1, 2, 3)), [20, 30, 30, 40, 40, 40])
    np.testing.assert_array_equal(staircase((45.5,), 1), [45.5])


def test_staircase_jit_vmap_grad():
    levels = jnp.array([20.0, 40.0, 60.0])
    f = jax.jit(staircase, static_argnames="n_samples")
    # traced levels and traced per-level holds (these need n_samples)
    np.testing.assert_array_equal(
        f(levels, jnp.array([1, 2, 3]), n_samples=7), [20, 40, 40, 60, 60, 60, 60]
    )
    batch = jnp.stack([levels, levels + 10.0])
    out = jax.vmap(lambda lv: staircase(lv, 2))(batch)
    np.testing.assert_array_equal(out, np.repeat(np.asarray(batch), 2, axis=1))
    g = jax.grad(lambda lv: jnp.sum(staircase(lv, (1, 2, 4))))(levels)
    np.testing.assert_array_equal(g, [1.0, 2.0, 4.0])


# --------------------------------------------------------------------------- RAS


@pytest.mark.parametrize("seed", range(4))
def test_ras_levels_and_holds_within_bounds(seed):
    lo, hi, hmin, hmax = 22.0, 57.0, 10, 40
    x = random_amplitude_sequence(jax.random.key(seed), N, lo, hi, hmin, hmax)
    assert x.shape == (N,)
    x = np.asarray(x)
    assert np.all((x >= lo) & (x <= hi))
    values, lengths, _ = _runs(x)
    # every run but the last (cut at n_samples) is a whole segment; consecutive levels are
    # equal with probability 0, so runs are segments
    assert np.all((lengths[:-1] >= hmin) & (lengths[:-1] <= hmax))
    assert 1 <= lengths[-1] <= hmax
    assert len(np.unique(values)) == len(values)


@pytest.fixture(scope="module")
def ras_batch():
    """256 RAS realisations with the default bounds, by `vmap` over keys."""
    keys = jax.random.split(KEY, 256)  # the first 8 are KEYS
    return keys, np.asarray(jax.vmap(lambda k: random_amplitude_sequence(k, N))(keys))


def test_ras_statistics(ras_batch):
    levels, holds = [], []
    for x in ras_batch[1]:
        v, n, _ = _runs(x)
        levels.append(v[:-1])
        holds.append(n[:-1])
    levels, holds = np.concatenate(levels), np.concatenate(holds)
    assert len(holds) > 3500
    # uniform on [20, 60]: mean 40, sd 40/sqrt(12) = 11.55; uniform on {10..40}: mean 25,
    # sd 8.9 (tolerances are > 3 standard errors)
    assert abs(levels.mean() - 40.0) < 0.6
    assert abs(levels.std() - 40.0 / np.sqrt(12)) < 0.5
    assert abs(holds.mean() - 25.0) < 0.5
    assert holds.min() == 10 and holds.max() == 40


def test_ras_fixed_hold_is_exact_blocks():
    x = np.asarray(random_amplitude_sequence(KEY, N, hold_min_samples=7, hold_max_samples=7))
    _, lengths, starts = _runs(x)
    np.testing.assert_array_equal(starts, np.arange(0, N, 7))
    np.testing.assert_array_equal(lengths, [7] * (N // 7) + [N % 7])


def test_ras_determinism_and_keys():
    a = random_amplitude_sequence(jax.random.key(1), N)
    b = random_amplitude_sequence(jax.random.key(1), N)
    c = random_amplitude_sequence(jax.random.key(2), N)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    # legacy uint32 keys work too
    d = random_amplitude_sequence(jax.random.PRNGKey(1), N)
    np.testing.assert_array_equal(d, random_amplitude_sequence(jax.random.PRNGKey(1), N))


def test_ras_vmap_equals_loop_and_jit_vmap(ras_batch):
    keys, batch = ras_batch
    loop = np.stack([random_amplitude_sequence(k, N) for k in keys[:6]])
    np.testing.assert_array_equal(batch[:6], loop)
    f = lambda k: random_amplitude_sequence(k, N, 25.0, 55.0, 5, 20)  # noqa: E731
    loop = np.stack([f(k) for k in keys[:6]])
    np.testing.assert_array_equal(jax.jit(jax.vmap(f))(keys[:6]), loop)


def test_ras_traced_bounds_match_concrete_and_vmap_over_bounds():
    highs = jnp.array([40.0, 50.0, 60.0])
    hmaxs = jnp.array([9, 20, 40])
    f = jax.jit(jax.vmap(lambda h, m: random_amplitude_sequence(KEY, N, 30.0, h, 4, m)))
    out = np.asarray(f(highs, hmaxs))
    for row, h, m in zip(out, np.asarray(highs), np.asarray(hmaxs)):
        # traced bounds give exactly the concrete-bound realisation
        np.testing.assert_array_equal(row, random_amplitude_sequence(KEY, N, 30.0, h, 4, m))
        assert row.min() >= 30.0 and row.max() <= h
        _, lengths, _ = _runs(row)
        assert lengths[:-1].min() >= 4 and lengths[:-1].max() <= m


def test_ras_jit_no_retrace_for_new_keys():
    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def f(key, low):
        return random_amplitude_sequence(key, N, low, 60.0)

    outs = [f(jax.random.key(i), jnp.array(20.0 + i)) for i in range(4)]
    assert not np.array_equal(outs[0], outs[1])
    assert eqx.debug.get_num_traces(f) == 1


# --------------------------------------------------------------------------- PRBS


def _primitive_gf2(n, taps):
    """Is x^n + sum(x^t) + 1 primitive over GF(2)? (order of x is 2^n - 1)."""
    p = 1
    for t in taps:
        p |= 1 << t

    def mulmod(a, b):
        r = 0
        while b:
            if b & 1:
                r ^= a
            b >>= 1
            a <<= 1
            if (a >> n) & 1:
                a ^= p
        return r

    def xpow(e):
        r, base = 1, 2
        while e:
            if e & 1:
                r = mulmod(r, base)
            base = mulmod(base, base)
            e >>= 1
        return r

    m = period = 2**n - 1
    factors, d = set(), 2
    while d * d <= m:
        while m % d == 0:
            factors.add(d)
            m //= d
        d += 1
    if m > 1:
        factors.add(m)
    return xpow(period) == 1 and all(xpow(period // q) != 1 for q in factors)


def test_lfsr_tap_table_is_primitive():
    assert sorted(_LFSR_TAPS) == list(range(2, 33))
    for n, taps in _LFSR_TAPS.items():
        assert taps[0] == n
        assert _primitive_gf2(n, taps), n


@pytest.mark.parametrize("order", range(2, 11))
def test_prbs_lfsr_period_and_balance(order):
    period = 2**order - 1
    x = np.asarray(prbs(KEY, 2 * 1023, 1.0, order=order))  # one length: one compilation
    np.testing.assert_array_equal(x[:period], x[period : 2 * period])
    for d in range(1, period):  # minimal period is 2^n - 1
        if period % d == 0:
            assert not np.array_equal(x[:period], np.roll(x[:period], d))
    # m-sequence: 2^(n-1) ones and 2^(n-1) - 1 zeros per period
    assert np.sum(x[:period] > 0) == 2 ** (order - 1)
    np.testing.assert_allclose(x[:period].mean(), 1.0 / period, rtol=0, atol=1e-15)
    # every non-zero n-bit window appears exactly once per period (all states visited)
    bits = (np.r_[x[:period], x[: order - 1]] > 0).astype(int)
    windows = {tuple(bits[i : i + order]) for i in range(period)}
    assert len(windows) == period and (0,) * order not in windows


@pytest.mark.parametrize("clock", [1, 3, 7])
@pytest.mark.parametrize("method", ["lfsr", "random"])
def test_prbs_values_clock_and_mean(clock, method):
    amp = 5e-5
    n = 2046  # the length of the period test: shares its compilation
    for seed in range(3):
        x = np.asarray(prbs(jax.random.key(seed), n, amp, clock_samples=clock, method=method))
        assert x.shape == (n,)
        assert set(np.unique(x)) <= {-amp, amp}  # exactly +/- amplitude
        switches = np.flatnonzero(x[1:] != x[:-1]) + 1
        assert np.all(switches % clock == 0)
        assert len(switches) > n / clock / 4  # it does switch
        assert abs(x.mean()) < 0.12 * amp  # roughly balanced


def test_prbs_seeded_phase_determinism_and_default_order():
    n = 2046
    a = np.asarray(prbs(jax.random.key(3), n, 1.0))
    np.testing.assert_array_equal(a, prbs(jax.random.key(3), n, 1.0))
    b = np.asarray(prbs(jax.random.key(4), n, 1.0))
    assert not np.array_equal(a, b)
    # the default order for 2046 clocks is 11 (period 2047 covers the record) ...
    np.testing.assert_array_equal(a, prbs(jax.random.key(3), n, 1.0, order=11))
    # ... and keys give cyclic shifts (phases) of the same m-sequence
    assert any(
        np.array_equal(a[d:], b[: n - d]) or np.array_equal(b[d:], a[: n - d]) for d in range(n)
    )


def test_prbs_jit_vmap_no_retrace_traced_amplitude():
    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def f(key, amp):
        return prbs(key, N, amp, clock_samples=2)

    keys = KEYS[:4]
    loop = np.stack([prbs(k, N, 2e-5, clock_samples=2) for k in keys])
    for i, k in enumerate(keys):
        np.testing.assert_array_equal(f(k, jnp.array(2e-5)), loop[i])
    # jit(vmap) over keys and amplitudes together
    amps = jnp.array([1.0, 2.0, 3.0, 4.0]) * 2e-5
    out = jax.jit(jax.vmap(lambda k, a: prbs(k, N, a, 2)))(keys, amps)
    np.testing.assert_array_equal(out, np.sign(loop) * np.asarray(amps)[:, None])


def test_prbs_fuel_check():
    assert prbs_fuel_check(5e-5, 6.2e-4) == 5e-5
    assert prbs_fuel_check(6.2e-4, jnp.array([1e-3, 6.2e-4])) == 6.2e-4  # equal: fuel hits 0
    with pytest.raises(ValueError, match="amplitude"):
        prbs_fuel_check(7e-4, 6.2e-4)
    with pytest.raises(ValueError, match="amplitude"):
        prbs_fuel_check(1e-5, np.array([1e-3, 5e-6]))
    with pytest.raises(ValueError, match="amplitude"):
        prbs_fuel_check(-1e-5, 1e-3)
    f = eqx.filter_jit(prbs_fuel_check)
    assert f(jnp.array(1e-5), jnp.array(1e-3)) == 1e-5
    with pytest.raises(Exception, match="amplitude"):
        jax.block_until_ready(f(jnp.array(2e-3), jnp.array(1e-3)))


# --------------------------------------------------------------------------- from_trace


def test_from_trace():
    x = from_trace([15, 20.5, 90])
    assert x.dtype == jnp.float64
    np.testing.assert_array_equal(x, [15.0, 20.5, 90.0])
    np.testing.assert_array_equal(jax.jit(from_trace)(x), x)
    with pytest.raises(Exception, match="throttle_deg"):
        jax.block_until_ready(eqx.filter_jit(from_trace)(jnp.array([20.0, 95.0])))


# --------------------------------------------------------------------------- Schedule


def test_make_schedule_kinds():
    s = make_schedule("staircase")
    assert isinstance(s, Schedule) and s.n_samples == 180
    np.testing.assert_array_equal(s.throttle_deg, staircase())
    np.testing.assert_array_equal(s.fuel_offset_kg_s, np.zeros(180))
    assert make_schedule("staircase", None, 200).n_samples == 200

    r = make_schedule("ras", KEY, N, low_deg=25.0, high_deg=50.0)
    assert np.all((r.throttle_deg >= 25.0) & (r.throttle_deg <= 50.0))
    np.testing.assert_array_equal(r.fuel_offset_kg_s, np.zeros(N))

    p = make_schedule("prbs", KEY, N, low_deg=25.0, high_deg=50.0)
    np.testing.assert_array_equal(p.throttle_deg, r.throttle_deg)  # same key, same throttle
    assert set(np.unique(p.fuel_offset_kg_s)) == {
        -DEFAULT_PRBS_AMPLITUDE_KG_S,
        DEFAULT_PRBS_AMPLITUDE_KG_S,
    }
    p3 = make_schedule("prbs", KEY, N, amplitude_kg_s=1e-5, clock_samples=3, min_fuel=6e-4)
    switches = np.flatnonzero(np.diff(np.asarray(p3.fuel_offset_kg_s))) + 1
    assert np.all(switches % 3 == 0) and np.all(np.abs(p3.fuel_offset_kg_s) == 1e-5)

    t = make_schedule("trace", throttle_deg=[20.0, 30.0])
    np.testing.assert_array_equal(t.throttle_deg, [20.0, 30.0])


def test_make_schedule_vmap_jit_no_retrace():
    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def build(keys):
        return jax.vmap(lambda k: make_schedule("prbs", k, N, clock_samples=2))(keys)

    for keys in (KEYS[:3], KEYS[3:6]):
        batch = build(keys)
        assert batch.throttle_deg.shape == (3, N)
        for i, k in enumerate(keys):
            single = make_schedule("prbs", k, N, clock_samples=2)
            np.testing.assert_array_equal(batch.throttle_deg[i], single.throttle_deg)
            np.testing.assert_array_equal(batch.fuel_offset_kg_s[i], single.fuel_offset_kg_s)


# --------------------------------------------------------------------------- bad input

BAD = [
    ("levels_deg", lambda: staircase((20.0, 95.0))),
    ("levels_deg", lambda: staircase((10.0, 20.0))),
    ("levels_deg", lambda: staircase((20.0, np.nan))),
    ("levels_deg", lambda: staircase(())),
    ("hold_samples", lambda: staircase((20.0,), 0)),
    ("hold_samples", lambda: staircase((20.0, 30.0), (2, -1))),
    ("hold_samples", lambda: staircase((20.0, 30.0), (1, 2, 3))),
    ("n_samples", lambda: staircase(n_samples=0)),
    ("low_deg", lambda: random_amplitude_sequence(KEY, 10, low_deg=14.0)),
    ("high_deg", lambda: random_amplitude_sequence(KEY, 10, high_deg=91.0)),
    ("low_deg", lambda: random_amplitude_sequence(KEY, 10, low_deg=40.0, high_deg=40.0)),
    ("low_deg", lambda: random_amplitude_sequence(KEY, 10, low_deg=50.0, high_deg=30.0)),
    ("hold_min_samples", lambda: random_amplitude_sequence(KEY, 10, hold_min_samples=0)),
    ("hold_max_samples", lambda: random_amplitude_sequence(KEY, 10, hold_max_samples=-3)),
    (
        "hold_min_samples",
        lambda: random_amplitude_sequence(KEY, 10, hold_min_samples=20, hold_max_samples=10),
    ),
    ("n_samples", lambda: random_amplitude_sequence(KEY, 0)),
    ("n_samples", lambda: random_amplitude_sequence(KEY, -5)),
    ("key", lambda: random_amplitude_sequence(None, 10)),
    ("amplitude", lambda: prbs(KEY, 10, -1e-5)),
    ("amplitude", lambda: prbs(KEY, 10, np.inf)),
    ("clock_samples", lambda: prbs(KEY, 10, 1e-5, clock_samples=0)),
    ("n_samples", lambda: prbs(KEY, 0, 1e-5)),
    ("order", lambda: prbs(KEY, 10, 1e-5, order=33)),
    ("order", lambda: prbs(KEY, 10, 1e-5, order=1)),
    ("method", lambda: prbs(KEY, 10, 1e-5, method="gold")),
    ("throttle_deg", lambda: from_trace([20.0, np.nan])),
    ("throttle_deg", lambda: from_trace([20.0, 95.0])),
    ("throttle_deg", lambda: from_trace([14.9])),
    ("throttle_deg", lambda: from_trace([])),
    ("throttle_deg", lambda: from_trace([[20.0, 30.0]])),
    ("kind", lambda: make_schedule("sine", KEY, 10)),
    ("allowed", lambda: make_schedule("ras", KEY, 10, amplitude_kg_s=1e-5)),
    ("key", lambda: make_schedule("prbs", None, 10)),
    ("n_samples", lambda: make_schedule("ras", KEY)),
    ("amplitude", lambda: make_schedule("prbs", KEY, 10, amplitude_kg_s=1e-3, min_fuel=6e-4)),
    ("n_samples", lambda: make_schedule("trace", None, 3, throttle_deg=[20.0, 30.0])),
    ("fuel_offset_kg_s", lambda: Schedule(jnp.ones(3) * 20.0, jnp.zeros(4))),
]


@pytest.mark.parametrize("name,call", BAD, ids=[f"{i}-{b[0]}" for i, b in enumerate(BAD)])
def test_bad_input_raises_named_value_error(name, call):
    with pytest.raises(ValueError, match=name):
        call()


def test_unknown_kind_lists_allowed_kinds():
    with pytest.raises(ValueError) as info:
        make_schedule("sine", KEY, 10)
    for kind in SCHEDULE_KINDS:
        assert kind in str(info.value)


def test_static_ints_must_be_static():
    with pytest.raises(TypeError, match="n_samples"):
        jax.jit(lambda n: random_amplitude_sequence(KEY, n))(10)
    with pytest.raises(TypeError, match="n_samples"):
        random_amplitude_sequence(KEY, 10.0)


@pytest.mark.parametrize(
    "name,fn,arg",
    [
        ("low_deg", lambda lo: random_amplitude_sequence(KEY, N, low_deg=lo), 65.0),
        ("levels_deg", lambda lv: staircase(lv, 2), jnp.array([20.0, 100.0])),
        (
            "hold_min_samples",
            lambda h: random_amplitude_sequence(KEY, N, hold_min_samples=h),
            jnp.array(50),
        ),
        ("amplitude", lambda a: prbs(KEY, N, a), -1.0),
    ],
)
def test_traced_bad_input_raises_at_runtime(name, fn, arg):
    f = eqx.filter_jit(lambda x: fn(x))
    with pytest.raises(Exception, match=name):
        jax.block_until_ready(f(jnp.asarray(arg)))
