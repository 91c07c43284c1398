"""The MVEM as a structural model for the Fault Diagnosis Toolbox, isolability matrices side
by side (structural from FDT, from our autodiff fault signatures, from the detector's
measured confusion), and how far apart the fault signatures are: the angle between every
pair (`angles_deg`), which the 0/1 matrices hide.

Convention of every matrix here (the one `DiagnosisModel.IsolabilityAnalysis` computes):
`im[i, j] = 1` when fault i (row) can NOT be isolated from fault j (column); the diagonal
is 1 and the identity means every fault is isolable from every other. Fault order
`mvem_jax.FAULT_NAMES`.
"""

from __future__ import annotations

import numpy as np

FAULTS = ("speed_sensor", "pressure_sensor", "temperature_sensor", "afr_sensor",
          "air_leak", "injector")

# The readable form of the MVEM's equations (the vector field with its algebraic flows,
# the sensors), state names as the `mvem_jax.EngineState` fields. The Toolbox's model is
# not built from these but from the JAX model's Jacobian (`experiments.peers._structure`);
# `_structure.hand_mismatches` checks these against it.
EQUATIONS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("m_at = throttle_flow(alpha, p)", ("m_at", "alpha", "p_i")),
    ("m_ap = port_flow(p, T, n)", ("m_ap", "p_i", "T_i", "n")),
    ("leak = f_leak * m_at  (eq. 18)", ("leak", "m_at", "f_leak")),
    ("m_fi = (1 + f_inj) * u_f", ("m_fi", "u_f", "f_inj")),
    ("m_f = (1 - X(alpha)) * m_fi + m_ff", ("m_f", "alpha", "m_fi", "m_ff")),
    ("lam = m_ap / (L_th * m_f)", ("lam", "m_ap", "m_f")),
    ("dp = R T / V (m_at - m_ap + m_egr - leak)", ("dp_i", "T_i", "m_at", "m_ap", "leak")),
    ("dT = R T / (p V) (-(k-1) m_ap T + m_at (k T_a - T) + ...)",
     ("dT_i", "T_i", "p_i", "m_ap", "m_at")),
    ("dm_ff = (X(alpha) m_fi - m_ff) / tau_f", ("dm_ff", "alpha", "m_fi", "m_ff")),
    ("dm_fd = (m_f - m_fd) * rate_d(n)", ("dm_f_d", "m_f", "m_f_d", "n")),
    ("dlam_d = (lam - lam_d) * rate_e(n)", ("dlam_d", "lam", "lam_d", "n")),
    ("dn = (H_u eta(n, p, lam) m_fd - P_loss(n, p)) / (I n)",
     ("dn", "n", "p_i", "lam", "m_f_d")),
    ("dlam_s = (lam_d - lam_s) / tau_ego", ("dlam_s", "lam_d", "lam_s")),
    ("y_n = (1 + f_n) * 1000 n", ("y_n", "n", "f_n")),
    ("y_p = (1 + f_p) * p", ("y_p", "p_i", "f_p")),
    ("y_T = (1 + f_T) * T", ("y_T", "T_i", "f_T")),
    ("y_afr = (1 + f_afr) * L_th * lam_s", ("y_afr", "lam_s", "f_afr")),
)


_UNKNOWN_FLOWS = ("m_at", "m_ap", "leak", "m_fi", "m_f", "lam")


def model_definition(states) -> dict:
    """The FDT `VarStruc` model of `EQUATIONS` (unknowns: the states, their derivatives,
    the algebraic flows; knowns: throttle, fuel command, the four sensors)."""
    from . import _structure

    rels = [list(v) for _, v in EQUATIONS] + [[f"d{s}", s, "diff"] for s in states]
    return {"type": "VarStruc", "x": [*states, *(f"d{s}" for s in states), *_UNKNOWN_FLOWS],
            "f": list(_structure.FAULT_VARS),
            "z": [*_structure.INPUTS, *_structure.SENSORS], "rels": rels}


def structural_isolability(definition: dict, name: str = "Hendricks MVEM"):
    """`(im, model)`: FDT's structural single-fault isolability (6, 6) of a model
    definition."""
    import faultdiagnosistoolbox as fdt

    model = fdt.DiagnosisModel(definition, name=name)
    return np.asarray(model.IsolabilityAnalysis(), dtype=int), model


def angles_deg(S) -> np.ndarray:
    """The angle [deg] between every pair of fault signatures, the columns of S (m, 6),
    in [0, 90]: arccos |cos|, since a fault of unknown size and sign scales its column by
    any non-zero factor. A zero column gets 0 to every other (it cannot be told apart)."""
    S = np.asarray(S, float)
    if S.ndim != 2 or S.shape[1] != len(FAULTS):
        raise ValueError(f"S must have shape (m, {len(FAULTS)}), got {S.shape}")
    norm = np.linalg.norm(S, axis=0)
    zero = norm <= 1e-12 * max(norm.max(), 1e-300)
    unit = S / np.where(zero, 1.0, norm)
    c = np.clip(np.abs(unit.T @ unit), 0.0, 1.0)
    a = np.degrees(np.arccos(c))
    a[zero, :] = 0.0
    a[:, zero] = 0.0
    np.fill_diagonal(a, 0.0)
    return a


def min_angle(a) -> tuple[float, list[str]]:
    """The smallest off-diagonal angle and its pair of faults."""
    a = np.asarray(a, float)
    iu = np.triu_indices(a.shape[0], 1)
    k = int(np.argmin(a[iu]))
    return float(a[iu][k]), [FAULTS[iu[0][k]], FAULTS[iu[1][k]]]


def signature_isolability(S, *, cos_max: float = 0.99, rel_zero: float = 1e-6):
    """Isolability from a signature matrix S (m, 6) (columns = faults): fault i cannot be
    isolated from j when its column is (nearly) zero (undetectable) or (nearly) parallel
    to column j (|cos| > `cos_max`: an unknown-size fault i then looks like fault j).

    **Returns:** `(im (6, 6) of 0/1, cos (6, 6))`.
    """
    S = np.asarray(S, float)
    if S.ndim != 2 or S.shape[1] != len(FAULTS):
        raise ValueError(f"S must have shape (m, {len(FAULTS)}), got {S.shape}")
    if not 0.0 < cos_max < 1.0:
        raise ValueError(f"cos_max must be in (0, 1), got {cos_max}")
    norm = np.linalg.norm(S, axis=0)
    zero = norm <= rel_zero * max(norm.max(), 1e-300)
    unit = S / np.where(zero, 1.0, norm)
    cos = unit.T @ unit
    im = (np.abs(cos) > cos_max).astype(int)
    im[zero, :] = 1
    np.fill_diagonal(im, 1)
    return im, cos


def confusion_isolability(confusion, *, share: float = 0.1):
    """Isolability from a row-normalised confusion matrix over the six faults (rows true,
    columns decided): fault i is not isolated from j when at least `share` of fault i's
    decided samples went to j."""
    C = np.asarray(confusion, float)
    if C.shape != (len(FAULTS), len(FAULTS)):
        raise ValueError(f"confusion must be ({len(FAULTS)}, {len(FAULTS)}), got {C.shape}")
    if not 0.0 < share < 1.0:
        raise ValueError(f"share must be in (0, 1), got {share}")
    rows = C.sum(1, keepdims=True)
    Cn = np.where(rows > 0, C / np.where(rows > 0, rows, 1.0), 0.0)
    im = (Cn >= share).astype(int)
    im[rows[:, 0] == 0, :] = 1  # a fault never decided at all is not isolated
    np.fill_diagonal(im, 1)
    return im, Cn


def disagreements(a, b, name_a: str, name_b: str) -> list[dict]:
    """Every (i, j) where two isolability matrices differ."""
    a, b = np.asarray(a), np.asarray(b)
    out = []
    for i, j in zip(*np.nonzero(a != b)):
        out.append({"fault": FAULTS[i], "from": FAULTS[j],
                    name_a: "not isolable" if a[i, j] else "isolable",
                    name_b: "not isolable" if b[i, j] else "isolable"})
    return out


def explain(d: dict, cos, conf) -> str:
    """A data-backed reason for one disagreement (cos: signature cosines; conf: the
    row-normalised confusion)."""
    i, j = FAULTS.index(d["fault"]), FAULTS.index(d["from"])
    c = float(abs(cos[i, j])) if cos is not None else float("nan")
    share = float(conf[i, j]) if conf is not None else float("nan")
    if d.get("structural") == "isolable":
        return (f"structure only says some residual can tell them apart; numerically "
                f"|cos| of their signatures is {c:.3f} and {share:.1%} of {d['fault']}'s "
                f"decided samples went to {d['from']}: the distinguishing effect is small "
                "next to the noise and the model error, or the classifier errs")
    if d.get("structural") == "not isolable":
        return ("the structural model cannot separate them (they enter the same equations "
                "with no redundancy between), a numerical difference there comes from the "
                "operating point and the nonlinear gains, not the structure")
    return (f"signatures |cos| {c:.3f} (threshold decides collinearity), confusion share "
            f"{share:.1%}: one is a linearisation at f = 0 in steady state, the other the "
            "trained classifier on noisy transients at the paper's magnitudes")
