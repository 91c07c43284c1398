"""The seed registry: which integer seeds each role of each study draws, so that no choice
(a lag, a width, a band, a classifier) is ever made on data that a reported number is
scored on, and no two studies or base seeds share a realisation.

A scenario's seed is one integer (`jax.random.key(seed)` makes its throttle, PRBS and
noise). The registry lays the non-negative int32 range out as

    seed = ((study · N_BASE + base) · N_ROLES + role) · ROLE_SIZE + i,   0 <= i < ROLE_SIZE

so every (study, base seed, role, index) has its own seed and no two share one: the map
is one-to-one by construction (mixed-radix digits), for `base` in [0, N_BASE).
`base` is a command's `--seed N`.
"""

from __future__ import annotations

STUDIES = ("reproduce", "rbf_model", "diff_diagnosis", "peers", "robustness", "design",
           "sweep", "development")
"""The studies with their own seed ranges: `mvem-fdi reproduce` (and the commands that
train as it does), `experiments.rbf_model`, `experiments.diff_diagnosis`, the peers study,
`mvem-fdi robustness`, `mvem-fdi design`, `mvem-fdi sweep`, and `development` (seeds for
trying things out, which no reported number uses)."""

ROLES = ("model_training", "model_selection", "model_test", "band_shape",
         "band_calibration", "holdout", "classifier_training", "classifier_validation",
         "table4", "fault_free", "unseen", "robustness", "keys", "validation", "held_out",
         "extra")
"""The roles a study's seeds can play:

- `model_training`, `model_selection`, `model_test`: the RBF model's training records,
  the records its choices (lags, width factor, stopping) are made on, and the records its
  Table 5 error is scored on;
- `band_shape`, `band_calibration`, `holdout`: the fault-free runs that shape the bands,
  calibrate their scale, and check the bound afterwards;
- `classifier_training`, `classifier_validation`: the classifier's runs;
- `table4`, `fault_free`, `unseen`: the Table 4 sequences, the fault-free FAR runs and
  the unseen-magnitude sequences a detector is scored on;
- `robustness`: realisations of robustness and mismatch studies;
- `keys`: PRNG keys of the fits themselves (K-means restarts, classifier centres);
- `validation`, `held_out`, `extra`: a study's own selection set, its own scored set,
  and anything else.
"""

ROLE_SIZE = 8192
"""Seeds per role (per study and base seed)."""
N_BASE = 2048
"""Base seeds (`--seed N`, N in [0, N_BASE)) each study can take."""
N_ROLES = len(ROLES)

SELECTION_ROLES = ("model_training", "model_selection", "band_shape", "band_calibration",
                   "classifier_training", "classifier_validation", "validation", "keys")
"""Roles whose seeds some choice is made on (fits, selections, calibrations)."""


def _check(study: str, base: int) -> None:
    if study not in STUDIES:
        raise ValueError(f"`study` must be one of {STUDIES}; got {study!r}.")
    if isinstance(base, bool) or not isinstance(base, int) or not 0 <= base < N_BASE:
        raise ValueError(f"`seed` (the base seed) must be an integer in [0, {N_BASE}); got "
                         f"{base!r}.")


def seed_roles(seed: int = 0, study: str = "reproduce") -> dict[str, range]:
    """The seed range of every role of `study` at base seed `seed`.

    **Arguments:**

    - `seed`: the base seed (a command's `--seed N`), an integer in [0, `N_BASE`).
    - `study`: one of `STUDIES`.

    **Returns:** `{role: range}` for every role in `ROLES`, each a `range` of `ROLE_SIZE`
    seeds; take the first n with `[:n]`. No seed is in two ranges, for any pair of
    (study, base seed, role). All seeds are in [0, 2³¹).
    """
    base = int(seed) if hasattr(seed, "__index__") and not isinstance(seed, bool) else seed
    _check(study, base)
    block = (STUDIES.index(study) * N_BASE + base) * N_ROLES
    return {r: range((block + k) * ROLE_SIZE, (block + k + 1) * ROLE_SIZE)
            for k, r in enumerate(ROLES)}


def role_seeds(seed: int, role: str, n: int, study: str = "reproduce") -> list[int]:
    """The first `n` seeds of `role` (one of `ROLES`) of `study` at base seed `seed`, as a
    list of ints; `n` in [0, `ROLE_SIZE`]."""
    if role not in ROLES:
        raise ValueError(f"`role` must be one of {ROLES}; got {role!r}.")
    if isinstance(n, bool) or not isinstance(n, int) or not 0 <= n <= ROLE_SIZE:
        raise ValueError(f"`n` must be an integer in [0, {ROLE_SIZE}]; got {n!r}.")
    return list(seed_roles(seed, study)[role][:n])


def seed_owner(seed: int) -> tuple[str, int, str, int]:
    """The (study, base seed, role, index) a registry seed belongs to: the inverse of the
    layout, for reports and checks. `seed` in [0, len(STUDIES)·N_BASE·N_ROLES·ROLE_SIZE)."""
    top = len(STUDIES) * N_BASE * N_ROLES * ROLE_SIZE
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < top:
        raise ValueError(f"`seed` must be an integer in [0, {top}); got {seed!r}.")
    block, i = divmod(seed, ROLE_SIZE)
    block, role = divmod(block, N_ROLES)
    study, base = divmod(block, N_BASE)
    return STUDIES[study], base, ROLES[role], i
