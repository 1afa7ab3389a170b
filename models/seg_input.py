"""The segmenter's input transform: a frame as the network sees it (``network_input``) and the per-channel
statistics that normalise it (``input_statistics``), both stored in the checkpoint's ``input`` record. The
runtime re-implements ``network_input`` from the checkpoint's (and the ONNX file's) ``input`` metadata.
Numpy only."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

#: Input modes: the channels the network sees.
INPUTS: dict[str, tuple[str, ...]] = {"rgb": ("r", "g", "b"), "rgbd": ("r", "g", "b", "depth")}
#: Depth is clipped to this many metres and divided by it before its mean and std (``network_input``).
MAX_DEPTH = 50.0
RGB_SCALE = 1.0 / 255.0
#: Frames in memory hold depth as uint16 millimetres (0 = no reading).
METRES_PER_MM = 0.001


def network_input(rgb: np.ndarray, depth: np.ndarray | None, norm: Mapping[str, Any]) -> np.ndarray:
    """One frame as the network's input: float32 ``[C, H, W]``.

    ``norm`` is the checkpoint's ``input`` record (``channels``, ``mean``, ``std``, ``scale``,
    ``max_depth``). In float32, for the colour channels ``c = 0, 1, 2`` (r, g, b of an RGB uint8 image)::

        x[c] = (rgb[:, :, c] * scale - mean[c]) / std[c]            # scale = 1/255

    and, when ``channels`` has a fourth entry ``"depth"`` (``depth`` in metres, NaN where invalid)::

        d    = clip(nan_to_0(depth), 0, max_depth) / max_depth      # max_depth = 50 m; +inf -> 1
        x[3] = (d - mean[3]) / std[3]

    ``depth`` is required for such an input and ignored otherwise. Raises ``ValueError`` for an image
    that is not HxWx3 uint8 or a depth of another size.
    """
    if not (isinstance(rgb, np.ndarray) and rgb.dtype == np.uint8 and rgb.ndim == 3 and rgb.shape[2] == 3):
        got = f"shape {getattr(rgb, 'shape', None)} and dtype {getattr(rgb, 'dtype', type(rgb).__name__)}"
        raise ValueError(f"rgb must be an HxWx3 uint8 array, got {got}")
    channels = list(norm["channels"])
    if channels not in [list(v) for v in INPUTS.values()]:
        valid = " or ".join(str(list(v)) for v in INPUTS.values())
        raise ValueError(f"input channels must be {valid}, got {channels}")
    mean = np.asarray(norm["mean"], np.float32)
    std = np.asarray(norm["std"], np.float32)
    if len(mean) != len(channels) or len(std) != len(channels):
        raise ValueError(f"norm has {len(channels)} channels but {len(mean)} means and {len(std)} stds")
    scale = np.float32(norm["scale"])
    x = np.empty((len(channels), *rgb.shape[:2]), np.float32)
    for c in range(3):
        x[c] = (rgb[:, :, c].astype(np.float32) * scale - mean[c]) / std[c]
    if len(channels) == 4:
        if depth is None:
            raise ValueError("this input has a depth channel: pass the frame's depth (metres, NaN invalid)")
        if depth.shape != rgb.shape[:2]:
            raise ValueError(f"depth {depth.shape} and rgb {rgb.shape[:2]} differ in size")
        max_depth = np.float32(norm["max_depth"])
        d = np.clip(np.nan_to_num(depth.astype(np.float32), nan=0.0, posinf=max_depth), 0.0, max_depth)
        x[3] = (d / max_depth - mean[3]) / std[3]
    return x


def input_statistics(
    rgb: np.ndarray,
    depth_mm: np.ndarray | None,
    idx: Sequence[int] | None = None,
    max_depth: float = MAX_DEPTH,
) -> tuple[list[float], list[float]]:
    """Per-channel mean and std of ``rgb * scale`` over the frames ``rgb[idx]`` (``[N, H, W, 3]``; all of
    them without ``idx``) and, with ``depth_mm`` (``[N, H, W]`` uint16 millimetres, 0 = invalid), of the
    depth channel as ``network_input`` forms it. A std below 1e-3 (a constant channel) is raised to 1e-3."""
    frames = range(len(rgb)) if idx is None else idx
    n = len(frames)
    assert n > 0
    sums = np.zeros(4, np.float64)
    squares = np.zeros(4, np.float64)
    for i in frames:
        x = rgb[i].reshape(-1, 3).astype(np.float32) * np.float32(RGB_SCALE)
        sums[:3] += x.sum(0, dtype=np.float64)
        squares[:3] += np.einsum("ij,ij->j", x, x, dtype=np.float64)
        if depth_mm is not None:
            d = (
                np.minimum(depth_mm[i].astype(np.float32) * np.float32(METRES_PER_MM), np.float32(max_depth))
                / max_depth
            )
            sums[3] += d.sum(dtype=np.float64)
            squares[3] += np.dot(d.ravel(), d.ravel())
    count = n * rgb.shape[1] * rgb.shape[2]
    mean = sums / count
    std = np.sqrt(np.maximum(squares / count - mean**2, 0.0))
    std = np.maximum(std, 1e-3)  # a constant channel (an empty depth) must not divide by zero
    k = 4 if depth_mm is not None else 3
    return [float(v) for v in mean[:k]], [float(v) for v in std[:k]]
