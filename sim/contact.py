"""A contact sheet: one place under every condition (rows) and camera, as RGB / labels / depth.

Works on any dataset the readers open; frames come through ``vpr.runtime.readers``, so what the sheet
shows is what training and enrollment will read.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vpr.runtime.classes import colorize
from vpr.runtime.readers import Dataset, open_dataset


def contact_sheet(dataset: Dataset | Path, out: Path, place: int | None = None) -> Path:
    """Draw place ``place`` (default: the middle place) of ``dataset`` into the PNG ``out``; returns it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ds = dataset if isinstance(dataset, Dataset) else open_dataset(dataset)
    places = sorted({r.meta.place for r in ds.records if r.meta.place >= 0})
    if not places:
        raise ValueError(f"{ds.root} has no place labels to draw a contact sheet of")
    if place is None:
        place = places[len(places) // 2]
    if place not in places:
        raise ValueError(f"place {place} is not in {ds.root}; places run {places[0]}..{places[-1]}")
    picks: dict[tuple[str, str], int] = {}
    for seq in ds.sequences:
        for cam in ds.cameras:
            at = [
                i
                for i, r in enumerate(ds.records)
                if r.meta.sequence == seq and r.meta.camera == cam and r.meta.place == place
            ]
            if at:
                at.sort(key=lambda i: ds.records[i].meta.index)
                picks[(seq, cam)] = at[len(at) // 2]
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
            cells[0].imshow(frame.rgb)
            if frame.labels is not None:
                cells[1].imshow(colorize(frame.labels))
            else:
                cells[1].text(0.5, 0.5, "no labels", ha="center", va="center", transform=cells[1].transAxes, fontsize=7)
            finite = np.isfinite(frame.depth)
            far = float(np.percentile(frame.depth[finite], 99)) if finite.any() else 1.0
            cmap = plt.get_cmap("magma_r").with_extremes(bad="black")  # holes (no reading) in black
            cells[2].imshow(np.ma.masked_invalid(frame.depth), cmap=cmap, vmin=0.0, vmax=max(1.0, far))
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
