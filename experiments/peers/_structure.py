"""The MVEM's structure read off the JAX model: which states, inputs and faults every state
derivative (`mvem_jax.vector_field`), every algebraic flow (`mvem_jax.flows`) and every
measured output (`mvem_jax.true_outputs` then `mvem_jax.measure`) depends on, from the
sparsity of `jax.jacfwd` at random points.

Two uses. `hand_mismatches` checks the Fault Diagnosis Toolbox's model written with the
algebraic flows as unknowns (`experiments.peers._fdt.EQUATIONS`): with its algebraic
equations substituted, every flow, derivative and sensor must depend on exactly what the
Jacobian finds. `model_definition` builds the reduced model straight from the Jacobian
(relations ds = f_s(x, u, f), y_o = g_o(x, f), ds = d/dt s), whose structural
isolability is coarser (a fault inside a substituted flow enters every relation that uses
the flow).
"""

from __future__ import annotations

import dataclasses

import numpy as np

INPUTS = ("alpha", "u_f")
FAULT_VARS = ("f_n", "f_p", "f_T", "f_afr", "f_leak", "f_inj")
SENSORS = ("y_n", "y_p", "y_T", "y_afr")
FLOWS = ("m_at", "m_ap", "leak", "m_fi", "m_f", "lam")  # `mvem_jax.Flows` fields


def state_names() -> tuple[str, ...]:
    """The `mvem_jax.EngineState` fields in their order."""
    import mvem_jax as mj

    return tuple(f.name for f in dataclasses.fields(mj.EngineState))


@dataclasses.dataclass(frozen=True)
class Structure:
    """Dependence (True = a non-zero partial derivative at some sampled point).

    - `dx` (n_x, n_x + 2 + 6): row s = d(state s)/dt, columns `columns`.
    - `y` (4, n_x + 2 + 6): row o = measured output o (`SENSORS`).
    - `flows` (len(FLOWS), n_x + 2 + 6): row = the algebraic flow `FLOWS[i]`.
    """

    states: tuple[str, ...]
    dx: np.ndarray
    y: np.ndarray
    flows: np.ndarray

    @property
    def columns(self) -> tuple[str, ...]:
        return (*self.states, *INPUTS, *FAULT_VARS)

    def deps(self, row: np.ndarray) -> set[str]:
        return {c for c, nz in zip(self.columns, row) if nz}


def jacobian_structure(params=None, *, n_points: int = 4, seed: int = 0) -> Structure:
    """The sparsity of ∂(vector field, measured outputs)/∂(states, inputs, faults), the
    union over `n_points` random points: states at ±30 % around a steady state (so that no
    product-rule term vanishes by accident, e.g. ṁ_f = ṁ_f,d), throttle 20-60°, fuel ±30 %
    of the feed-forward, every fault magnitude in [−0.1, 0.1] (the leak in [0, 0.1])."""
    import jax
    import jax.numpy as jnp

    import mvem_jax as mj

    if not (isinstance(n_points, int) and 1 <= n_points <= 100):
        raise ValueError(f"n_points must be an integer in [1, 100], got {n_points!r}")
    P = mj.EngineParams() if params is None else params
    names = state_names()
    opts = mj.ModelOptions()

    def state(x):
        return mj.EngineState(*(x[i] for i in range(len(names))))

    def f(x, u, a):
        s, inp = state(x), mj.Inputs(u[0], u[1])
        d = mj.vector_field(0.0, s, (P, inp, a, opts))
        y = mj.measure(mj.true_outputs(P, s, inp, a, opts), a)
        fl = mj.flows(P, s, inp, a)
        return (jnp.stack([getattr(d, k) for k in names]), y,
                jnp.stack([getattr(fl, k) for k in FLOWS]))

    jac = jax.jit(jax.jacfwd(f, argnums=(0, 1, 2)))
    rng = np.random.default_rng(seed)
    dx = np.zeros((len(names), len(names) + len(INPUTS) + len(FAULT_VARS)), bool)
    yy = np.zeros((len(SENSORS), dx.shape[1]), bool)
    ff = np.zeros((len(FLOWS), dx.shape[1]), bool)
    for _ in range(n_points):
        thr = float(rng.uniform(20.0, 60.0))
        ss = mj.steady_state(P, thr, afr=14.7)
        x0 = np.array([float(getattr(ss.state, k)) for k in names])
        x = x0 * rng.uniform(0.7, 1.3, x0.shape)
        u = np.array([thr, float(ss.fuel_kg_s) * rng.uniform(0.7, 1.3)])
        a = rng.uniform(-0.1, 0.1, len(FAULT_VARS))
        a[FAULT_VARS.index("f_leak")] = abs(a[FAULT_VARS.index("f_leak")])
        for acc, J in zip((dx, yy, ff), jac(jnp.asarray(x), jnp.asarray(u), jnp.asarray(a))):
            acc |= np.abs(np.concatenate([np.asarray(j) for j in J], 1)) > 0
    return Structure(names, dx, yy, ff)


def model_definition(struct: Structure) -> dict:
    """The FDT `VarStruc` model definition from the Jacobian structure: unknowns the states
    and their derivatives, knowns the inputs and the four sensors, the six faults."""
    s = struct.states
    rels = [[f"d{k}", *sorted(struct.deps(struct.dx[i]))] for i, k in enumerate(s)]
    rels += [[o, *sorted(struct.deps(struct.y[i]))] for i, o in enumerate(SENSORS)]
    rels += [[f"d{k}", k, "diff"] for k in s]
    return {"type": "VarStruc", "x": [*s, *(f"d{k}" for k in s)], "f": list(FAULT_VARS),
            "z": [*INPUTS, *SENSORS], "rels": rels}


def expand(equations, struct: Structure) -> dict[str, set[str]]:
    """Each flow's, derivative's and sensor's dependence on states, inputs and faults after
    substituting the algebraic equations of `equations` ((text, (lhs, *rhs)) pairs)."""
    defs = {vs[0]: vs[1:] for _, vs in equations}
    leaves = set(struct.columns)

    def rec(v, seen=()):
        if v in leaves:
            return {v}
        if v in seen:
            raise ValueError(f"equations: {v!r} is defined in terms of itself")
        if v not in defs:
            raise ValueError(f"equations: {v!r} is neither defined nor a state, input or "
                             "fault")
        return set().union(*(rec(w, (*seen, v)) for w in defs[v]))

    keys = [*FLOWS, *(f"d{k}" for k in struct.states), *SENSORS]
    return {k: set().union(*(rec(w, (k,)) for w in defs[k])) for k in keys if k in defs}


def hand_mismatches(equations, struct: Structure) -> list[dict]:
    """Every flow, derivative or sensor whose dependence in the hand `equations` differs
    from the Jacobian's (empty: the two structures are the same)."""
    got = expand(equations, struct)
    want = {k: struct.deps(struct.flows[i]) for i, k in enumerate(FLOWS)}
    want |= {f"d{k}": struct.deps(struct.dx[i]) for i, k in enumerate(struct.states)}
    want |= {o: struct.deps(struct.y[i]) for i, o in enumerate(SENSORS)}
    out = []
    for k, w in want.items():
        g = got.get(k)
        if g != w:
            out.append({"relation": k, "jacobian": sorted(w),
                        "equations": None if g is None else sorted(g)})
    return out
