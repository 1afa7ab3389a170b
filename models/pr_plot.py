"""Precision-recall curves drawn to a PNG (matplotlib, no torch): ``vpr-eval``, ``bench/pr_curves.py`` and the
image-baseline comparison (``vpr.baselines.compare``, the paper's Figures 6 and 7) draw them the same way."""

from __future__ import annotations

from pathlib import Path

from vpr.runtime.metrics import PRCurve


def plot_pr(curves: dict[str, PRCurve], path: Path, title: str = "") -> Path:
    """One line per named curve, its AUC in the legend; returns ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 4.2))
    for name, c in curves.items():
        ax.plot(c.recall, c.precision, label=f"{name} (AUC {c.auc:.2f})")
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, metadata={"Software": None})
    plt.close(fig)
    return path
