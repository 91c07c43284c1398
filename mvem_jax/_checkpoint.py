"""Checkpointed scans: reverse mode through long rollouts at a few times the forward cost.

`checkpointed_scan(body, carry, xs, every)` is `jax.lax.scan(body, carry, xs)` with the
samples cut into blocks of `every`: an outer scan over blocks whose body, an inner scan
over the block's samples, is wrapped in `jax.checkpoint`. Reverse mode then stores one
carry per block on the way forward and, on the way back, re-runs one block at a time,
keeping only that block's intermediates: memory O(N/every + every) carries and
intermediates instead of O(N), for one extra forward pass. With every ≈ √N both terms
are ≈ √N. Forward values, forward mode (`jvp`, `jacfwd`) and `vmap` are unchanged.

`linearised_scan(body, carry, xs, chunk)` is the faster route for a loop whose carry is
small (the closed loop's default): its derivatives are taken in parallel over the samples
(each sample's Jacobian with respect to the carry and its derivative along the
parameters, `vmap`ped over `chunk` samples at a time) and only a linear recurrence of
the carry's size runs sample by sample. On the CPU a scalar loop costs per operation,
not per flop, so the transposed loop body (several times the operations of the forward
one, run once per sample in sequence) is what made reverse mode expensive; here the
sequential part is a small matrix–vector product per sample. It needs `body` to be
forward-differentiable (`jacfwd`).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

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


# ------------------------------------------------------------------ linearised scan


def _is_float(x) -> bool:
    return jnp.issubdtype(jnp.result_type(x), jnp.inexact)


class _Flat:
    """The floating leaves of a pytree (like `example`) as one vector and back; the
    other leaves (bools, ints) pass through unchanged and have no tangent."""

    def __init__(self, example):
        leaves, self.treedef = jax.tree.flatten(example)
        self.mask = tuple(_is_float(x) for x in leaves)
        self.shapes = tuple(jnp.shape(x) for x in leaves)
        self.sizes = tuple(math.prod(s) for s, m in zip(self.shapes, self.mask) if m)
        self.size = sum(self.sizes)

    def split(self, tree, batch=()):
        """(vector (*batch, size) of the floating leaves, list of the other leaves), for
        leaves with the leading axes `batch`."""
        leaves = self.treedef.flatten_up_to(tree)
        f = [jnp.reshape(x, batch + (-1,)) for x, m in zip(leaves, self.mask) if m]
        v = jnp.concatenate(f, axis=-1) if f else jnp.zeros(batch + (0,))
        return v, [x for x, m in zip(leaves, self.mask) if not m]

    def vector(self, tree):
        return self.split(tree)[0]

    def merge(self, v, others, batch=()):
        """The pytree from `v` (..., size) and the other leaves."""
        out, i, o = [], 0, iter(others)
        fl = iter(self.sizes)
        for m, s in zip(self.mask, self.shapes):
            if m:
                k = next(fl)
                out.append(v[..., i:i + k].reshape(batch + s))
                i += k
            else:
                out.append(next(o))
        return self.treedef.unflatten(out)

    def tangent(self, dv, batch=()):
        """A tangent pytree: the floating leaves from `dv`, float0 zeros elsewhere."""
        zeros = [np.zeros(batch + s, jax.dtypes.float0)
                 for s, m in zip(self.shapes, self.mask) if not m]
        return self.merge(dv, zeros, batch)


def _map_chunks(fn, args, chunk: int, remat: bool):
    """`jax.vmap(fn)(*args)` (leading axis n) `chunk` samples at a time (`lax.map`);
    each chunk `jax.checkpoint`ed if `remat`, so that reverse mode keeps no chunk's
    intermediates."""
    g = jax.checkpoint(fn) if remat else fn
    n = jax.tree.leaves(args)[0].shape[0]
    return jax.lax.map(lambda a: g(*a), args, batch_size=min(chunk, n))


def linearised_scan(body, carry, xs, chunk: int):
    """`jax.lax.scan(body, carry, xs)` whose derivatives (forward and reverse mode) are
    taken in parallel over the samples instead of through the loop.

    Write sample k as (c_{k+1}, y_k) = F(c_k, x_k; θ) with θ what `body` closes over.
    The tangent of the scan is then the linear recurrence
    ċ_{k+1} = A_k·ċ_k + b_k, ẏ_k = C_k·ċ_k + d_k, with A_k, C_k the Jacobians of F with
    respect to the carry's floating entries and (b_k, d_k) the directional derivative of
    F along (θ̇, ẋ_k) at (c_k, x_k). Every A_k, C_k, b_k and d_k is an independent
    per-sample problem: they are evaluated `vmap`ped over `chunk` samples at a time (a
    vector operation per chunk instead of one scalar operation per sample), and only
    the recurrence, a small matrix–vector product per sample, runs in sequence. Reverse
    mode is its transpose: the recurrence backwards with A_kᵀ, then one `vmap`ped
    vector–Jacobian product per chunk (recomputed, nothing of it stored). It stores
    the carry, A_k and C_k at every sample (memory O(N·d·(d + m)) for a carry of d
    floating entries and m floating outputs per sample) and one chunk's
    intermediates.

    Values are the plain scan's, bit for bit (the primal is `lax.scan(body, ...)`);
    derivatives are the plain scan's to rounding. `jit`, `vmap`, `grad`, `jvp` and
    `jacfwd` go through it.
    """
    carry = jax.tree.map(jnp.asarray, carry)
    x0 = jax.tree.map(lambda x: x[0], xs)
    closed, consts = jax.closure_convert(body, carry, x0)
    return _lin_scan(closed, int(chunk), tuple(consts), carry, xs)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def _lin_scan(closed, chunk, consts, carry, xs):
    return jax.lax.scan(lambda c, x: closed(c, x, *consts), carry, xs)


@_lin_scan.defjvp
def _lin_scan_jvp(closed, chunk, primals, tangents):
    consts, carry, xs = primals
    dconsts, dcarry, dxs = tangents
    n = jax.tree.leaves(xs)[0].shape[0]
    f = lambda c, x: closed(c, x, *consts)

    def forward(c, x):
        c2, y = f(c, x)
        return c2, (c, y)

    carry_n, (cs, ys) = jax.lax.scan(forward, carry, xs)
    fc = _Flat(carry)
    fy = _Flat(jax.tree.map(lambda y: y[0], ys))
    fx = _Flat(jax.tree.map(lambda x: x[0], xs))
    v, c_other = fc.split(carry)

    # The per-sample map on the carry's floating entries (the rest passes through).
    def sample(v, c_other, x, consts):
        c2, y = closed(fc.merge(v, c_other), x, *consts)
        return fc.vector(c2), fy.vector(y)

    # batched carries: (n, d) and the other leaves (n, ...)
    vs, cs_other = fc.split(cs, (n,))

    # A_k = ∂c_{k+1}/∂c_k, C_k = ∂y_k/∂c_k (forward mode over the d carry entries)
    jac = lambda v, c_other, x: jax.jacfwd(sample)(v, c_other, x, consts)
    A, C = _map_chunks(jac, (vs, cs_other, xs), chunk, remat=False)

    # b_k, d_k: along (θ̇, ẋ_k) at (c_k, x_k); linear in the tangents, recomputed per
    # chunk in reverse mode.
    xv, x_other = fx.split(xs, (n,))
    dxv = fx.split(dxs, (n,))[0]

    def along(v, c_other, xv, x_other, dxv):
        g = lambda xv, consts: sample(v, c_other, fx.merge(xv, x_other), consts)
        return jax.jvp(g, (xv, consts), (dxv, dconsts))[1]

    b, d = _map_chunks(along, (vs, cs_other, xv, x_other, dxv), chunk, remat=True)

    def recur(dc, inp):
        a, bk = inp
        return (a * dc).sum(-1) + bk, dc

    dc_n, dcs = jax.lax.scan(recur, fc.vector(dcarry), (A, b))
    dys = jnp.einsum("kmd,kd->km", C, dcs) + d
    return (carry_n, ys), (fc.tangent(dc_n), fy.tangent(dys, (n,)))
