"""The Fault Diagnosis Toolbox part of the study: the structural isolability (of the model
checked against the JAX model's Jacobian), beside the angles between our fault
signatures and the detector's measured confusion."""

from __future__ import annotations

import numpy as np

from . import _fdt as pf
from . import _structure


def confusion(tr, n_test: int) -> np.ndarray:
    """Pooled confusion counts over the Table 4 sequences, rows true fault, columns the
    decided fault (the six faults only; 'no fault' decisions are not isolation)."""
    import jax
    import jax.numpy as jnp

    import fdi

    idx = np.array([tr.index[f"test:{j}"] for j in range(n_test)])
    diag = jax.jit(jax.vmap(lambda u, y: fdi.diagnose(tr.detector, u, y)))(
        jnp.asarray(tr.U[idx]), jnp.asarray(tr.Y[idx]))
    counts = sum(np.asarray(fdi.confusion_counts(np.asarray(diag.decision[j]),
                                                 tr.labels[int(i)], warmup=tr.warmup,
                                                 grace=tr.grace))
                 for j, i in enumerate(idx))
    return np.asarray(counts).T[1:, 1:]


def _angles(S) -> dict:
    a = pf.angles_deg(S)
    m, pair = pf.min_angle(a)
    return {"angles_deg": a, "min_angle_deg": m, "min_angle_pair": pair}


def closest_pairs(angles, conf, k: int = 3) -> list[dict]:
    """The `k` fault pairs with the smallest signature angle, with the measured confusion
    share both ways beside."""
    a = np.asarray(angles, float)
    pairs = sorted((a[i, j], i, j) for i in range(6) for j in range(i + 1, 6))
    return [{"faults": [pf.FAULTS[i], pf.FAULTS[j]], "signature_angle_deg": float(v),
             "confusion_share": [float(conf[i, j]), float(conf[j, i])]}
            for v, i, j in pairs[:k]]


def run(tr, n_test: int, angles, *, tuned_gains=None) -> tuple[dict, dict]:
    """**Returns:** `(fdt, matrices)`: the JSON-ready `fdt` block and the 0/1 matrices for
    the figure. `tuned_gains`: the residual signatures also under this PID."""
    import fdi
    import mvem_jax as mj

    struct = _structure.jacobian_structure(tr.params)
    mism = _structure.hand_mismatches(pf.EQUATIONS, struct)
    im_fdt, model = pf.structural_isolability(pf.model_definition(struct.states))
    reduced = _structure.model_definition(struct)
    im_red, model_red = pf.structural_isolability(reduced, "Hendricks MVEM (reduced)")
    S = np.asarray(fdi.signature_matrix_steady(tr.params, np.asarray(angles, float),
                                               table=tr.table))
    stacked = np.concatenate(list(S), axis=0)
    im_sig, cos = pf.signature_isolability(stacked)
    # what the detector sees: d(raw residual of the trained model)/d(fault) along a
    # closed-loop run at 40 deg, averaged after the onset (jacfwd through the rollout)
    traj = {"throttle_deg": 40.0, "n_samples": 150, "onset_s": 5.0}

    def residual_sig(controller):
        sig = fdi.signature_matrix_trajectory(
            tr.params, controller, np.full(traj["n_samples"], traj["throttle_deg"]),
            onset_s=traj["onset_s"], detector=tr.detector, residual="raw")
        return np.asarray(sig.residuals)

    R = residual_sig(tr.controller)
    im_res, cos_res = pf.signature_isolability(R)
    counts = confusion(tr, n_test)
    im_conf, conf = pf.confusion_isolability(counts)
    mats = {"structural (FDT)": im_fdt, "autodiff signatures": im_sig,
            "residual signatures": im_res, "measured confusion": im_conf}
    dis = {}
    for a, b, ka, kb in (("structural", "signatures", im_fdt, im_sig),
                         ("structural", "confusion", im_fdt, im_conf),
                         ("structural", "residual_signatures", im_fdt, im_res),
                         ("signatures", "confusion", im_sig, im_conf)):
        lst = pf.disagreements(ka, kb, a, b)
        for d in lst:
            d["reason"] = pf.explain(d, cos_res if b == "residual_signatures" else cos, conf)
        dis[f"{a}_vs_{b}"] = lst
    steady = _angles(stacked)
    res = {
        "status": "ok",
        "convention": "im[i][j] = 1: fault i (row) can NOT be isolated from fault j "
                      "(column); identity = every fault isolable (FDT IsolabilityAnalysis)",
        "faults": list(pf.FAULTS),
        "isolability": im_fdt,
        "angles_deg": steady["angles_deg"],
        "min_angle_deg": steady["min_angle_deg"],
        "min_angle_pair": steady["min_angle_pair"],
        "angles_rule": "angle between two faults' signature columns, arccos|cos| in [0, 90] "
                       "deg (a fault of unknown size and sign scales its column); from the "
                       "relative steady-state signatures (fdi.signature_matrix_steady) at "
                       "the operating points below, stacked",
        "model": {"unknowns": model.x, "knowns": model.z, "faults": model.f,
                  "equations": [e for e, _ in pf.EQUATIONS]
                  + [f"d{s} = d/dt {s}" for s in struct.states],
                  "redundancy": int(model.Redundancy()), "n_mso": len(model.MSO())},
        "structure_check": {
            "hand_matches_jacobian": not mism, "mismatches": mism,
            "rule": "every flow, state derivative and sensor of the model above, its "
                    "algebraic equations substituted, depends on exactly the states, inputs "
                    "and faults with a non-zero jax.jacfwd entry of mvem_jax.flows, "
                    "vector_field and measure(true_outputs) (union over 4 random points)"},
        "reduced_model": {
            "isolability": im_red, "redundancy": int(model_red.Redundancy()),
            "n_mso": len(model_red.MSO()), "relations": reduced["rels"],
            "note": "the same model with the flows substituted, built straight from the "
                    "Jacobian; coarser, as a fault inside a flow enters every relation that "
                    "uses it"},
        "signatures": {"operating_points_deg": list(map(float, angles)), "matrix": S,
                       "isolability": im_sig, "abs_cos": np.abs(cos),
                       "min_angle_deg_by_point": {
                           f"{a:g}": _angles(S[i])["min_angle_deg"]
                           for i, a in enumerate(angles)},
                       "rule": "not isolable when |cos| of the stacked signature columns "
                               "> 0.99 (8.1 deg) or a column is zero"},
        "residual_signatures": {**traj, "matrix": R, "isolability": im_res,
                                "abs_cos": np.abs(cos_res), **_angles(R),
                                "rule": "as for the signatures, on the detector's raw "
                                        "residual Jacobian (fdi.signature_matrix_trajectory) "
                                        "under the paper's PID"},
        "confusion": {"n_sequences": n_test, "counts_true_by_decided": counts,
                      "row_share": conf, "isolability": im_conf,
                      "rule": "not isolable when >= 10 % of a fault's decided samples "
                              "go to the other fault"},
        "agrees_with_signatures": bool(np.array_equal(im_fdt, im_sig)
                                       and np.array_equal(im_fdt, im_res)),
        "agrees_with_confusion": bool(np.array_equal(im_fdt, im_conf)),
        "disagreements": dis,
        "closest_pairs": closest_pairs(steady["angles_deg"], conf),
    }
    if tuned_gains is not None:
        R_t = residual_sig(mj.Controller(tr.table, tuned_gains))
        res["residual_signatures_tuned_pid"] = {
            **traj, "matrix": R_t, **_angles(R_t),
            "rule": "the same detector (trained under the paper's PID) with the closed loop "
                    "under mvem_jax.tune_pid's PI"}
    return res, mats
