"""The sweep's figures: detectability, delay, ROC and confusion (PNG + NPZ of the
plotted arrays), drawn from `summary.json`'s tables."""

from __future__ import annotations

from pathlib import Path

import numpy as np

import mvem_jax as mj
from fdi.sweep import mag_key


def write_figures(out: Path, summary: dict) -> list[str]:
    """Detectability, delay, ROC and confusion figures (PNG + NPZ of the arrays)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def save(fig, name, arrays):
        mj.save_figure(fig, out / name, {k: np.asarray(v, float) for k, v in arrays.items()})
        return name

    pf = summary["per_fault"]
    nan = lambda v: np.nan if v is None else v
    figs = []
    for name, key, ylabel, fname in (
            ("detection", "detection_probability", "detection probability", "detectability.png"),
            ("delay", "mean_delay_s", "detection delay [s]", "delay.png")):
        fig, ax = plt.subplots(figsize=(7, 4.2))
        arrays = {}
        for i, (fault, t) in enumerate(pf.items()):
            m = np.asarray(t["magnitudes"], float)
            y = np.asarray([nan(t[mag_key(v)][key]) for v in m], float)
            ax.plot(m, y, "o-", color=f"C{i}", label=fault)
            if key == "mean_delay_s":
                p90 = np.asarray([nan(t[mag_key(v)]["p90_delay_s"]) for v in m], float)
                ax.plot(m, p90, "--", color=f"C{i}", lw=0.8)
                arrays[f"{fault}_p90"] = p90
            arrays[f"{fault}_magnitude"], arrays[f"{fault}_{name}"] = m, y
        ax.set_xlabel("fault magnitude f (signed fraction)")
        ax.set_ylabel(ylabel + (" (mean; dashed: 90th percentile)" if name == "delay" else ""))
        if name == "detection":
            ax.set_ylim(-0.03, 1.03)
            ax.axhline(0.9, color="0.6", lw=0.8, ls=":")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        figs.append(save(fig, fname, arrays))
    fig, ax = plt.subplots(figsize=(5.2, 5))
    arrays = {}
    for i, (fault, t) in enumerate(pf.items()):
        if t["roc"] is None:
            continue
        far, tdr = np.asarray(t["roc"]["far"]), np.asarray(t["roc"]["tdr"])
        o = np.argsort(far, kind="stable")
        ax.plot(far[o], tdr[o], "-", color=f"C{i}", label=f"{fault} (AUC {t['auc']:.3f})")
        arrays[f"{fault}_far"], arrays[f"{fault}_tdr"] = far, tdr
    ax.plot([0, 1], [0, 1], color="0.7", lw=0.8, ls=":")
    ax.set_xlabel("false alarm rate (per sample)")
    ax.set_ylabel("true detection rate (per sample)")
    ax.set_title("ROC: bands scaled by a factor")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    figs.append(save(fig, "roc.png", arrays))
    conf = np.asarray([[nan(v) for v in row] for row in summary["confusion"]["matrix"]], float)
    labels = summary["confusion"]["labels"]
    fig, ax = plt.subplots(figsize=(6.4, 5.6))
    im = ax.imshow(conf, vmin=0, vmax=1, cmap="Blues")
    for i in range(conf.shape[0]):
        for j in range(conf.shape[1]):
            if np.isfinite(conf[i, j]):
                ax.text(j, i, f"{conf[i, j]:.2f}", ha="center", va="center", fontsize=7,
                        color="white" if conf[i, j] > 0.5 else "black")
    ax.set_xticks(range(len(labels)), labels, rotation=45, ha="right", fontsize=8)
    ax.set_yticks(range(len(labels)), labels, fontsize=8)
    ax.set_xlabel("true class")
    ax.set_ylabel("decided class")
    ax.set_title("confusion over the sweep (columns sum to 1)")
    fig.colorbar(im, ax=ax, fraction=0.046)
    figs.append(save(fig, "confusion.png", {"confusion": conf}))
    return figs

