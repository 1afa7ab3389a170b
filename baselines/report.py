"""What the benchmark scripts under ``bench/`` share when they write their results: the line that says how
a run was made, the machine, number formatting, and writing the markdown (and its JSON) once.

Standard library only (no numpy at import): ``bench/placedb.py`` and ``bench/runtime.py`` set numpy's
thread variables before numpy is first imported.
"""

from __future__ import annotations

import json
import os
import platform
import shlex
import time
from pathlib import Path

from vpr.runtime import THREAD_VARIABLES

#: Seeds of the worlds the shipped models and segmenters were trained or calibrated on
#: (``docs/default-model.md``; ``vpr.baselines.generalisation.training_seeds`` reads them from the recipe):
#: a benchmark of unseen worlds refuses them.
TRAINING_SEEDS = frozenset({0, 7, 31, 201, 202, 203, 204})


def command_line(script: str, argv: list[str]) -> str:
    """The command a benchmark report starts with: the thread variables set in this environment, then
    ``python SCRIPT`` and the arguments, quoted for a shell."""
    env = [f"{k}={os.environ[k]}" for k in THREAD_VARIABLES if k in os.environ]
    return " ".join([*env, "python", script, shlex.join(argv)])


def fmt(v: object) -> str:
    """A table cell: ``-`` for None, three decimals for a float, else the value as it prints."""
    return "-" if v is None else f"{v:.3f}" if isinstance(v, float) else str(v)


def machine() -> str:
    """The machine a run was measured on: architecture, cores and Python."""
    return f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"


def run_line(command: str, minutes: float) -> str:
    """The markdown line a results file starts with: the command, today's date, the architecture and how
    long the run took."""
    return f"Command: `{command}`, {time.strftime('%Y-%m-%d')}, {platform.machine()}, {minutes:.1f} min."


def head(title: str, command: str, minutes: float) -> list[str]:
    """A results file's first lines: its title and the ``run_line``."""
    return [f"# {title}", "", run_line(command, minutes), ""]


def publish(text: str, out: Path | None = None, doc: object = None, indent: int = 1) -> None:
    """Print ``text``; with ``out``, also write it there, and ``doc`` (if given) as JSON beside it
    (``out`` with the suffix ``.json``)."""
    if out is not None:
        out.write_text(text)
        if doc is not None:
            out.with_suffix(".json").write_text(json.dumps(doc, indent=indent))
    print(text)


def plot_per_epoch(
    curves: dict[str, list[float]],
    path: Path,
    ylabel: str,
    zoom_from: int | None = None,
    colors: dict[str, str] | None = None,
) -> Path:
    """One line per name of a value per epoch (epochs from 1), as a PNG at ``path``; returns ``path``.
    ``colors`` gives names their colours (so that figures of some of the names agree), else matplotlib's
    cycle in order.

    With ``zoom_from``, a second panel beside the first enlarges the epochs from ``zoom_from`` on, its value
    axis fitted to them (as the paper's Figure 8 does: curves that end close together told apart)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tails = [v for values in curves.values() for v in values[zoom_from - 1 :]] if zoom_from else []
    fig, axes = plt.subplots(1, 2 if tails else 1, figsize=(11 if tails else 6, 4), squeeze=False)
    for ax in axes[0]:
        for name, values in curves.items():
            ax.plot(range(1, len(values) + 1), values, label=name, color=(colors or {}).get(name))
        ax.set_xlabel("epoch")
        ax.set_ylabel(ylabel)
    if tails:
        low, high = min(tails), max(tails)
        pad = 0.05 * (high - low) or 0.5
        zoom = axes[0][1]
        zoom.set_xlim(zoom_from, max(len(values) for values in curves.values()))
        zoom.set_ylim(low - pad, high + pad)
        zoom.set_title(f"epochs {zoom_from} on, enlarged")
    if curves:
        axes[0][0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100, metadata={"Software": None})
    plt.close(fig)
    return path
