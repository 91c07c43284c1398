"""Shared test set-up: float64 everywhere (the library itself never flips this)."""

import jax

jax.config.update("jax_enable_x64", True)
