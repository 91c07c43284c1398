"""The study's figures (matplotlib, Agg): free runs, isolability with angles, control steps."""

from __future__ import annotations

import numpy as np

OUTPUTS = ("speed", "pressure", "temperature", "afr")


def _save(fig, path) -> str:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path.name)


def sysid(out, y, preds, labels, n_plot=500) -> str:
    """Free runs on the test seed: the MVEM, ours and SysIdentPy's (`preds` by name)."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(4, 1, figsize=(8, 8), sharex=True)
    k = np.arange(min(n_plot, y.shape[0]))
    for j, ax in enumerate(axes):
        ax.plot(k, y[k, j], "k", lw=1, label="MVEM (test seed)")
        for (name, p), ls in zip(preds.items(), ("-", "--", ":")):
            ax.plot(k, p[k, j], lw=1, ls=ls, label=labels.get(name, name))
        ax.set_ylabel(OUTPUTS[j])
    axes[0].legend(fontsize=7)
    axes[-1].set_xlabel("sample")
    return _save(fig, out / "sysidentpy_free_run.png")


def isolability(out, mats: dict, angles, faults) -> str:
    """The 0/1 isolability matrices and, last, the signature angles in degrees."""
    import matplotlib.pyplot as plt

    n = len(mats) + 1
    fig, axes = plt.subplots(1, n, figsize=(3.6 * n, 4))
    short = [f[:6] for f in faults]
    for ax, (name, m) in zip(axes[:-1], mats.items()):
        ax.imshow(np.asarray(m), cmap="Greys", vmin=0, vmax=1)
        ax.set_title(f"{name}\n(black: not isolable)", fontsize=9)
    a = np.asarray(angles, float)
    im = axes[-1].imshow(a, cmap="viridis", vmin=0, vmax=90)
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            if i != j:
                axes[-1].text(j, i, f"{a[i, j]:.0f}", ha="center", va="center", fontsize=6,
                              color="w" if a[i, j] < 45 else "k")
    axes[-1].set_title("signature angle [deg]", fontsize=9)
    fig.colorbar(im, ax=axes[-1], fraction=0.046)
    for ax in axes:
        ax.set_xticks(range(len(faults)), short, rotation=60, fontsize=7)
        ax.set_yticks(range(len(faults)), short, fontsize=7)
    return _save(fig, out / "isolability.png")


def control(out, traces: dict) -> str:
    """The throttle step per controller (columns): MVEM, python-control, our linear loop."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(4, len(traces), figsize=(5 * len(traces), 8), sharex=True,
                             squeeze=False)
    for c, (name, tr) in enumerate(traces.items()):
        for j in range(4):
            ax = axes[j, c]
            ax.plot(tr["t_s"], tr["mvem"][:, j], "k", lw=1.5, label="MVEM closed loop")
            ax.plot(tr["t_s"], tr["linear"][:, j], "--", lw=1, label="python-control")
            ax.plot(tr["t_s"], tr["our_linear"][:, j], ":", lw=1, label="ours, linear")
            ax.set_ylabel("δ" + OUTPUTS[j])
        axes[0, c].set_title(f"PID: {name}", fontsize=9)
        axes[-1, c].set_xlabel("t [s]")
    axes[0, 0].legend(fontsize=7)
    return _save(fig, out / "control_step.png")
