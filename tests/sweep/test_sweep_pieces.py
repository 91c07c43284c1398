"""The sweep's pieces, each on its own: the ROC score against the detector with scaled
bands, the grid's order and padding, the staircase, the chunking helpers, the MDF's
number-or-bound and the float cast."""

import math

import jax
import jax.numpy as jnp
import numpy as np

import fdi
from fdi import sweep
from fdi.sweep._kernel import _staircase


def test_consecutive_score_is_band_exceedance_held():
    rng = np.random.default_rng(3)
    e = jnp.asarray(rng.normal(size=(200, 4)))
    th = fdi.Thresholds(lower=[-1.5, -2.0, -1.0, -1.2], upper=[1.0, 2.5, 1.1, 1.4])
    score = jax.jit(fdi.consecutive_score, static_argnums=3)
    alarm = jax.jit(lambda e, th, n: fdi.detect(e, th, n).alarm, static_argnums=2)
    np.testing.assert_array_equal(score(e, th.lower, th.upper, 1), fdi.band_exceedance(e, th))
    centre = 0.5 * (th.lower + th.upper)
    scaled = fdi.Thresholds(centre + 2.0 * (th.lower - centre),
                            centre + 2.0 * (th.upper - centre))
    for n in (1, 3):  # score > alpha <=> the detector with the bands scaled by alpha alarms
        s = np.asarray(score(e, th.lower, th.upper, n))
        np.testing.assert_array_equal(s > 1.0, alarm(e, th, n))
        np.testing.assert_array_equal(s > 2.0, alarm(e, scaled, n))


def test_grid_order_padding_and_staircase():
    spec = sweep.SweepSpec(n_samples=100, dt=0.1, warmup=10)
    faults = [sweep.FaultAxis("air_leak", (0.0, 0.1), (2.0, 3.0), 0.5),
              sweep.FaultAxis("injector", (-0.2,), (4.0,), math.inf)]
    grid = sweep.make_grid(faults, [sweep.ScheduleAxis(), sweep.ScheduleAxis(
        kind="prbs", amplitude_kg_s=5e-5)], 3, spec)
    assert grid.size == (2 * 2 + 1) * 2 * 3
    assert grid.seed[:6].tolist() == [0, 1, 2, 0, 1, 2]  # seed fastest, then schedule
    assert grid.schedule_id[:6].tolist() == [0, 0, 0, 1, 1, 1]
    assert grid.amplitude[:6].tolist() == [0.0] * 3 + [5e-5] * 3
    assert (grid.k_on[0], grid.k_off[0]) == (20, 25)
    assert (grid.k_on[-1], grid.k_off[-1]) == (40, 100)  # inf: to the end of the run
    chunk, n_real = sweep.pad_chunk(grid, 24, 8)
    assert n_real == 6 and chunk.valid.tolist() == [True] * 6 + [False] * 2
    assert chunk.seed[-1] == grid.seed[-1]
    assert sweep.padded_chunk_size(5, 2) == 6 and sweep.padded_chunk_size(5, 2, 3) == 6
    assert sweep.my_chunks(5, 1, 2) == [1, 3]
    st = np.asarray(_staircase(40, jnp.asarray(20.0), jnp.asarray(35.0), 5, jnp.float64))
    assert st[::5].tolist() == [20.0, 25.0, 30.0, 35.0, 30.0, 25.0, 20.0, 25.0]


def test_mdf_value_is_a_number_or_an_explicit_bound():
    assert sweep.mdf_value(0.05, [0.0, 0.02, -0.05, 0.1]) == 0.05  # 0.02 tried and missed
    assert sweep.mdf_value(0.02, [0.02, 0.1]) == {"value": None, "bound": "below",
                                                  "smallest_tried": 0.02}
    assert sweep.mdf_value(None, [-0.1, 0.02]) == {"value": None, "bound": "above",
                                                   "largest_tried": 0.1}
    assert sweep.mdf_value(None, [0.0]) == {"value": None, "bound": "untested"}


def test_cast_floats_casts_float_jax_arrays_only():
    tree = {"x": jnp.ones(3, jnp.float64), "k": jnp.arange(3), "b": jnp.ones(2, bool),
            "np": np.ones(2), "n": 1.5}
    out = sweep.cast_floats(tree, "float32")
    assert out["x"].dtype == jnp.float32 and out["k"].dtype == tree["k"].dtype
    assert out["b"].dtype == jnp.bool_ and out["np"].dtype == np.float64 and out["n"] == 1.5
    np.testing.assert_array_equal(out["x"], np.ones(3, np.float32))
