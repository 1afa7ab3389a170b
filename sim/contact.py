"""A contact sheet: one place under every condition (rows) and camera, as RGB / labels / depth.

Works on any dataset the readers open; frames come through ``vpr.runtime.readers``, so what the sheet
shows is what training and enrollment will read.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from vpr.runtime.classes import colorize
from vpr.runtime.frame import Frame
from vpr.runtime.readers import Dataset, open_dataset


def contact_sheet(dataset: Dataset | Path, out: Path, place: int | None = None) -> Path:
    """Draw place ``place`` (default: the middle place) of ``dataset`` into the PNG ``out``; returns it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ds = dataset if isinstance(dataset, Dataset) else open_dataset(dataset)
    place = _choose_place(ds, place)
    picks = _picks(ds, place)
    seqs = [s for s in ds.sequences if any((s, c) in picks for c in ds.cameras)]
    cams = [c for c in ds.cameras if any((s, c) in picks for s in seqs)]
    ncols = 3 * len(cams)
    fig, axes = plt.subplots(len(seqs), ncols, figsize=(2.2 * ncols, 1.75 * len(seqs) + 0.4), squeeze=False)
    for r, seq in enumerate(seqs):
        for c, cam in enumerate(cams):
            cells = axes[r, 3 * c : 3 * c + 3]
            for ax in cells:
                ax.set_xticks([])
                ax.set_yticks([])
            if (seq, cam) not in picks:
                continue
            frame = ds[picks[(seq, cam)]]
            _draw(cells, frame, plt.get_cmap("magma_r").with_extremes(bad="black"))  # holes (no reading) in black
            if r == 0:
                for ax, what in zip(cells, ("rgb", "labels", "depth"), strict=True):
                    ax.set_title(f"{cam} {what}", fontsize=8)
            if c == 0:
                cond = frame.meta.condition or seq
                season = frame.meta.extra.get("season", "")
                cells[0].set_ylabel(f"{cond}\n{season}".strip(), fontsize=8)
    fig.suptitle(f"{Path(ds.root).name}: place {place}", fontsize=9)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100, metadata={"Software": None})
    plt.close(fig)
    return out


def _choose_place(ds: Dataset, place: int | None) -> int:
    """``place``, or the middle place of ``ds``; ``ValueError`` for a place it does not have."""
    places = sorted({r.meta.place for r in ds.records if r.meta.place >= 0})
    if not places:
        raise ValueError(f"{ds.root} has no place labels to draw a contact sheet of")
    if place is None:
        return places[len(places) // 2]
    if place not in places:
        raise ValueError(f"place {place} is not in {ds.root}; places run {places[0]}..{places[-1]}")
    return place


def _picks(ds: Dataset, place: int) -> dict[tuple[str, str], int]:
    """(sequence, camera) -> the record index of its middle frame (by index) at ``place``."""
    at: dict[tuple[str, str], list[int]] = {}
    for i, r in enumerate(ds.records):
        if r.meta.place == place:
            at.setdefault((r.meta.sequence, r.meta.camera), []).append(i)
    picks = {}
    for key, found in at.items():
        found.sort(key=lambda i: ds.records[i].meta.index)
        picks[key] = found[len(found) // 2]
    return picks


def _draw(cells: Any, frame: Frame, depth_cmap: Any) -> None:
    """The frame's colour, labels (or "no labels") and depth into three axes."""
    cells[0].imshow(frame.rgb)
    if frame.labels is not None:
        cells[1].imshow(colorize(frame.labels))
    else:
        cells[1].text(0.5, 0.5, "no labels", ha="center", va="center", transform=cells[1].transAxes, fontsize=7)
    finite = np.isfinite(frame.depth)
    far = float(np.percentile(frame.depth[finite], 99)) if finite.any() else 1.0
    cells[2].imshow(np.ma.masked_invalid(frame.depth), cmap=depth_cmap, vmin=0.0, vmax=max(1.0, far))
