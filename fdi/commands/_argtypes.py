"""Checked number types for `argparse`: a bad value fails while the arguments are parsed,
before any work starts, with argparse's usual "argument --NAME: ..." message (exit 2).

    p.add_argument("--noise", type=real(0.0, 1.0), default=0.0)
    p.add_argument("--samples", type=integer(2))
"""

from __future__ import annotations

import argparse
import math


def _range_text(lo, hi, lo_open: bool, hi_open: bool) -> str:
    if hi is None:
        return f"> {lo}" if lo_open else f">= {lo}"
    if lo is None:
        return f"< {hi}" if hi_open else f"<= {hi}"
    return f"in {'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"


def real(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
         hi_open: bool = False):
    """A finite float within [lo, hi] (bounds optional, either end open on request)."""
    allowed = _range_text(lo, hi, lo_open, hi_open)

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"must be a finite number {allowed}, got {text!r}")
        if lo is not None and (v <= lo if lo_open else v < lo) or \
                hi is not None and (v >= hi if hi_open else v > hi):
            raise argparse.ArgumentTypeError(f"must be {allowed}, got {text}")
        return v

    parse.__name__ = "number"
    return parse


def integer(lo: int | None = None, hi: int | None = None):
    """An integer within [lo, hi] (bounds optional)."""
    allowed = _range_text(lo, hi, False, False)

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if lo is not None and v < lo or hi is not None and v > hi:
            raise argparse.ArgumentTypeError(f"must be an integer {allowed}, got {v}")
        return v

    parse.__name__ = "integer"
    return parse


SEED = integer(0, 2**32 - 1)
"""A PRNG seed: an integer in [0, 2**32 - 1]."""


def plant_presets(text: str) -> str:
    """Preset names of `mvem_jax.PLANT_PRESETS`, comma-separated (`mvem_jax.make_plant`
    combines them); an unknown one fails with a did-you-mean. Returns the names joined by
    commas, without spaces."""
    import mvem_jax as mj

    try:
        mj.make_plant(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e).removeprefix("plant: ")) from None
    return ",".join(n.strip() for n in text.split(","))


plant_presets.__name__ = "plant presets"
