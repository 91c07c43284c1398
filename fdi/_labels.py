"""Fault classes: their names, their order, and conversions between names and indices.

The order is part of the public interface (classifier outputs, confusion matrices and
per-sample integer labels all use it): `no_fault` first, then the four sensor faults in
output order (speed, pressure, temperature, afr), then the component and actuator faults.
"""

from collections.abc import Iterable

import numpy as np

FAULT_CLASSES: tuple[str, ...] = (
    "no_fault",
    "speed_sensor",
    "pressure_sensor",
    "temperature_sensor",
    "afr_sensor",
    "air_leak",
    "injector",
)

N_CLASSES: int = len(FAULT_CLASSES)

_INDEX = {name: i for i, name in enumerate(FAULT_CLASSES)}


def fault_index(name: str) -> int:
    """The integer label of a fault class.

    **Arguments:**

    - `name`: one of `FAULT_CLASSES`.

    **Returns:**

    Its index in `FAULT_CLASSES` (0 for `no_fault`, ..., 6 for `injector`).

    **Raises:**

    `ValueError` naming the allowed classes if `name` is not one of them.
    """
    try:
        return _INDEX[name]
    except (KeyError, TypeError):
        raise ValueError(
            f"unknown fault class {name!r}; allowed: {', '.join(FAULT_CLASSES)}"
        ) from None


def fault_name(index: int) -> str:
    """The name of the fault class with integer label `index`.

    **Arguments:**

    - `index`: an integer in `0..N_CLASSES - 1`.

    **Returns:**

    `FAULT_CLASSES[index]`.

    **Raises:**

    `ValueError` if `index` is not an integer in range (negative indices are not allowed).
    """
    if isinstance(index, bool) or not isinstance(index, int | np.integer):
        raise ValueError(f"fault index must be an integer in 0..{N_CLASSES - 1}, got {index!r}")
    if not 0 <= int(index) < N_CLASSES:
        raise ValueError(f"fault index must be in 0..{N_CLASSES - 1}, got {index}")
    return FAULT_CLASSES[int(index)]


def labels_from_names(names: Iterable[str]) -> np.ndarray:
    """Per-sample integer labels from per-sample class names (e.g. a dataset's `fault` column).

    **Arguments:**

    - `names`: an iterable of names from `FAULT_CLASSES`.

    **Returns:**

    An `int32` NumPy array of the same length.

    **Raises:**

    `ValueError` on the first unknown name.
    """
    return np.asarray([fault_index(str(n)) for n in names], dtype=np.int32)


def names_from_labels(labels) -> list[str]:
    """Per-sample class names from integer labels (the inverse of `labels_from_names`).

    **Arguments:**

    - `labels`: a 1-D integer array-like with values in `0..N_CLASSES - 1`.

    **Returns:**

    A list of names.
    """
    arr = np.asarray(labels)
    if arr.ndim != 1 or not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"labels must be a 1-D integer array, got shape {arr.shape} {arr.dtype}")
    if arr.size and (arr.min() < 0 or arr.max() >= N_CLASSES):
        raise ValueError(f"labels must be in 0..{N_CLASSES - 1}")
    return [FAULT_CLASSES[i] for i in arr.tolist()]
