"""The seed registry: every (study, base seed, role, index) its own seed, inside int32."""

import numpy as np
import pytest

import fdi
from fdi._seeds import N_BASE, ROLE_SIZE, ROLES, STUDIES


def test_ranges_disjoint_over_every_role_study_and_base_seed():
    # every range's first and last seed, for base seeds 0..1000 of every study: sorted,
    # each range must end before the next begins (so no seed is in two ranges)
    starts, stops = [], []
    for study in STUDIES:
        for base in range(1001):
            for r in fdi.seed_roles(base, study).values():
                assert len(r) == ROLE_SIZE and r.step == 1
                starts.append(r.start)
                stops.append(r.stop)
    order = np.argsort(starts)
    starts, stops = np.asarray(starts)[order], np.asarray(stops)[order]
    assert np.all(stops[:-1] <= starts[1:])
    assert starts[0] >= 0 and stops[-1] <= 2**31


def test_largest_base_seed_stays_in_int32_and_owner_inverts():
    r = fdi.seed_roles(N_BASE - 1, STUDIES[-1])[ROLES[-1]]
    assert r[-1] == 2**31 - 1
    rng = np.random.default_rng(0)
    for _ in range(200):
        study, base = STUDIES[rng.integers(len(STUDIES))], int(rng.integers(N_BASE))
        role, i = ROLES[rng.integers(len(ROLES))], int(rng.integers(ROLE_SIZE))
        assert fdi.seed_owner(fdi.seed_roles(base, study)[role][i]) == (study, base, role, i)


def test_seed_ten_shares_nothing_with_seed_zero():
    a = {s for r in fdi.seed_roles(0).values() for s in r}
    b = {s for r in fdi.seed_roles(10).values() for s in r}
    assert not a & b


def test_role_seeds_and_bad_input():
    assert fdi.role_seeds(3, "model_test", 4) == list(fdi.seed_roles(3)["model_test"][:4])
    with pytest.raises(ValueError, match="`study`"):
        fdi.seed_roles(0, "nope")
    with pytest.raises(ValueError, match=r"\[0, 2048\)"):
        fdi.seed_roles(N_BASE)
    with pytest.raises(ValueError, match="`seed`"):
        fdi.seed_roles(-1)
    with pytest.raises(ValueError, match="`role`"):
        fdi.role_seeds(0, "training", 1)
    with pytest.raises(ValueError, match="`n`"):
        fdi.role_seeds(0, "model_test", ROLE_SIZE + 1)
