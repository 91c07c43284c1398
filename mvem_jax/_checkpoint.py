"""Checkpointed scans: reverse mode through long rollouts at a few times the forward cost.

`checkpointed_scan(body, carry, xs, every)` is `jax.lax.scan(body, carry, xs)` with the
samples cut into blocks of `every`: an outer scan over blocks whose body, an inner scan
over the block's samples, is wrapped in `jax.checkpoint`. Reverse mode then stores one
carry per block on the way forward and, on the way back, re-runs one block at a time,
keeping only that block's intermediates: memory O(N/every + every) carries and
intermediates instead of O(N), for one extra forward pass. With every ≈ √N both terms
are ≈ √N. Forward values, forward mode (`jvp`, `jacfwd`) and `vmap` are unchanged.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp

CHECKPOINT_AUTO = "sqrt"


def checkpoint_block(every, n: int) -> int | None:
    """Samples per checkpointed block for a scan of `n` samples: `every` as given (an
    int ≥ 1), ceil(√n) for `"sqrt"`, or None (no checkpointing) for None."""
    if every is None:
        return None
    if isinstance(every, str):
        if every != CHECKPOINT_AUTO:
            raise ValueError(f"checkpoint_every must be an int >= 1, {CHECKPOINT_AUTO!r} or "
                             f"None, got {every!r}")
        return max(1, math.isqrt(max(n - 1, 0)) + 1) if n > 1 else 1
    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise ValueError(f"checkpoint_every must be an int >= 1, {CHECKPOINT_AUTO!r} or None, "
                         f"got {every!r}")
    return every


def checkpointed_scan(body, carry, xs, every):
    """`jax.lax.scan(body, carry, xs)` (xs a pytree with leading axis n), reverse mode
    checkpointed every `every` samples (`checkpoint_block`). Returns (carry, ys)."""
    n = jax.tree.leaves(xs)[0].shape[0]
    k = checkpoint_block(every, n)
    if k is None or k >= n:
        if k is None:
            return jax.lax.scan(body, carry, xs)
        return jax.checkpoint(lambda c, x: jax.lax.scan(body, c, x))(carry, xs)
    n_blocks, rest = divmod(n, k)
    head = jax.tree.map(lambda x: x[: n_blocks * k].reshape((n_blocks, k) + x.shape[1:]), xs)

    @functools.partial(jax.checkpoint, prevent_cse=False)
    def block(c, x):
        return jax.lax.scan(body, c, x)

    carry, ys = jax.lax.scan(block, carry, head)
    ys = jax.tree.map(lambda y: y.reshape((n_blocks * k,) + y.shape[2:]), ys)
    if rest:
        tail = jax.tree.map(lambda x: x[n_blocks * k:], xs)
        carry, ys_tail = block(carry, tail)
        ys = jax.tree.map(lambda a, b: jnp.concatenate([a, b], axis=0), ys, ys_tail)
    return carry, ys
