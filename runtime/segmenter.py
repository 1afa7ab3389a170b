"""The ONNX segmenter of the lean runtime: RGB(-D) frames in, label images in our class table out.

Frames from a source without label images (a robot, ``vpr-sim --no-labels``) get their labels here.
Any ONNX segmentation model runs: our own (from ``vpr-export``) carries everything the runtime needs in
its metadata; any other model takes a class-map file that says how to feed it and what its outputs mean.
``docs/segmenter.md`` is the contract: the model's input and output, the metadata document, the
class-map format, and how frames of another size are resized.

This module runs the network: it checks and resizes the frames, fills the model's input tensor and turns
its output into our class ids. What the runtime knows about the model (its ``SegmenterInfo``) comes from
``vpr.runtime.segmenter_info``, which reads the metadata or a class-map file (``vpr.runtime.class_map``).

    seg = Segmenter("seg.onnx", threads=1)                         # our model: metadata inside
    seg = Segmenter("cityscapes.onnx", class_map="cityscapes.json")  # anyone's model
    labels = seg.segment(frame.rgb, frame.depth)   # (H, W) uint8 class ids, the frame's size
    graph = build_graph(labels, frame.depth, frame.intrinsics, embedder.graph_config)

Imports numpy, OpenCV and onnxruntime only.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np

from vpr.runtime.class_map import load_class_map
from vpr.runtime.onnx_model import InfoField, open_session, read_metadata
from vpr.runtime.segmenter_info import SEGMENTER_FORMAT, SEGMENTER_FORMAT_VERSION, SegmenterInfo, segmenter_info

# The format constants are imported from here by the export side (vpr.export.segmenter).
__all__ = ["SEGMENTER_FORMAT", "SEGMENTER_FORMAT_VERSION", "Segmenter", "SegmenterInfo"]

_COLOUR = {"r": 0, "g": 1, "b": 2}  # channel name -> its index in an RGB frame


# ---------------------------------------------------------------------------------------------------
# The numpy hot path.


def _argmax_lookup(scores: np.ndarray, lookup: np.ndarray) -> np.ndarray:
    """``lookup[argmax(scores, axis=0)]`` as uint8 for ``(K, H, W)`` scores; the first maximum wins, as
    ``np.argmax``'s. One pass per class over contiguous planes: several times faster than ``np.argmax``
    over a non-last axis (which transposes a copy first)."""
    k_count = scores.shape[0]
    index_type = np.uint8 if k_count <= 256 else np.uint16
    best = scores[0].copy()
    index = np.zeros(best.shape, index_type)
    better = np.empty(best.shape, bool)
    step = np.empty(best.shape, index_type)
    for k in range(1, k_count):
        plane = scores[k]
        np.greater(plane, best, out=better)
        np.maximum(best, plane, out=best)
        # k exceeds every index so far, so max(index, better * k) sets k exactly where plane won.
        np.multiply(better, index_type(k), out=step)
        np.maximum(index, step, out=index)
    return _lookup(index, lookup)


def _lookup(index: np.ndarray, lookup: np.ndarray) -> np.ndarray:
    """``lookup[index]`` as uint8; indices outside the table (or negative) map to void."""
    n = len(lookup)
    if index.dtype == np.uint8 and n <= 256:
        table = np.zeros(256, np.uint8)
        table[:n] = lookup
        return cv2.LUT(np.ascontiguousarray(index), table)
    if index.size and (index.min() < 0 or index.max() >= n):
        table = np.append(lookup, np.uint8(0))  # one more entry, void, for every out-of-table index
        index = np.where((index >= 0) & (index < n), index, n)
        return table[index]
    return lookup[index]


class Segmenter:
    """An ONNX segmentation model on onnxruntime's CPU provider.

    Args:
        model: the ``.onnx`` file.
        class_map: a class-map file (or its parsed document) for a model without graphvpr metadata; given
            for a model with metadata, it overrides the metadata entirely (``docs/segmenter.md``).
        threads: onnxruntime intra-op threads (None: onnxruntime's default, every core).
    """

    def __init__(
        self, model: str | Path, class_map: str | Path | Mapping | None = None, threads: int | None = None
    ) -> None:

        path = Path(model)
        if not path.is_file():
            raise FileNotFoundError(f"segmenter model file not found: {path}")
        if threads is not None and not (isinstance(threads, int) and not isinstance(threads, bool) and threads >= 1):
            raise ValueError(f"threads must be None (onnxruntime's default) or an integer >= 1, got {threads!r}")
        mapping = load_class_map(class_map) if class_map is not None else None
        self.session = open_session(path, threads)
        self.path = path
        self.threads = threads
        self.info: SegmenterInfo = segmenter_info(path, self.session, read_metadata(self.session, path), mapping)
        self._colour_luts = self._make_colour_luts()

    def _make_colour_luts(self) -> dict[int, np.ndarray]:
        """Model channel -> 256-entry float32 table of ``(v * scale - mean) / std``, computed in float32
        in that order, so a table entry is bit-identical to the formula applied to a float32 pixel."""
        spec = self.info.input
        if spec.dtype != "float32":
            return {}
        assert spec.scale is not None and spec.mean is not None and spec.std is not None
        values = np.arange(256, dtype=np.float32)
        return {
            j: (values * np.float32(spec.scale) - np.float32(spec.mean[j])) / np.float32(spec.std[j])
            for j, name in enumerate(spec.channels)
            if name in _COLOUR
        }

    model_id = InfoField()
    uses_depth = InfoField(doc="Whether the model reads depth (then ``segment`` needs it).")

    @property
    def size(self) -> tuple[int, int]:
        """The model's input size ``(width, height)``; frames of another size are resized to it."""
        return (self.info.input.width, self.info.input.height)

    # -- input ---------------------------------------------------------------------------------------

    def _check(self, rgb: object, depth: object, frame: str) -> None:
        if not (isinstance(rgb, np.ndarray) and rgb.dtype == np.uint8 and rgb.ndim == 3 and rgb.shape[2] == 3):
            raise ValueError(f"{frame}rgb must be an (H, W, 3) uint8 array in RGB order, got {_describe(rgb)}")
        if rgb.shape[0] == 0 or rgb.shape[1] == 0:
            raise ValueError(f"{frame}rgb is empty: {rgb.shape}")
        if depth is None:
            if self.uses_depth:
                raise ValueError(
                    f"{frame}no depth given, but the model needs depth (its input channels are "
                    f"{list(self.info.input.channels)}): pass the frame's (H, W) float32 depth in metres"
                )
            return
        if not (isinstance(depth, np.ndarray) and depth.dtype == np.float32 and depth.ndim == 2):
            raise ValueError(f"{frame}depth must be an (H, W) float32 array in metres, got {_describe(depth)}")
        if depth.shape != rgb.shape[:2]:
            raise ValueError(f"{frame}depth {depth.shape} and rgb {rgb.shape[:2]} differ in size")

    def _fill(self, out: np.ndarray, rgb: np.ndarray, depth: np.ndarray | None) -> None:
        """Write one frame's model input into ``out`` (``(C, H, W)`` or ``(H, W, C)``)."""
        spec = self.info.input
        h, w = spec.height, spec.width
        rgb = np.ascontiguousarray(rgb)  # OpenCV takes no negative or element strides (rgb[..., ::-1])
        if depth is not None:
            depth = np.ascontiguousarray(depth)
        if rgb.shape[:2] != (h, w):
            shrink = rgb.shape[0] >= h and rgb.shape[1] >= w
            rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
            if depth is not None:
                depth = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)
        planes = cv2.split(rgb)
        nchw = spec.layout == "NCHW"
        for j, name in enumerate(spec.channels):
            dst = out[j] if nchw else out[..., j]
            if name == "depth":
                assert depth is not None and spec.mean is not None and spec.std is not None
                assert spec.max_depth is not None
                d = dst if nchw else np.empty((h, w), np.float32)
                np.fmax(depth, np.float32(0.0), out=d)  # NaN and negative -> 0 (fmax ignores NaN)
                np.minimum(d, np.float32(spec.max_depth), out=d)
                d /= np.float32(spec.max_depth)
                d -= np.float32(spec.mean[j])
                d /= np.float32(spec.std[j])
                if not nchw:
                    dst[...] = d
            elif spec.dtype == "uint8":
                dst[...] = planes[_COLOUR[name]]
            elif nchw:
                res = cv2.LUT(planes[_COLOUR[name]], self._colour_luts[j], dst=dst)
                if not np.may_share_memory(res, dst):  # OpenCV made a new array instead of filling dst
                    dst[...] = res
            else:
                dst[...] = cv2.LUT(planes[_COLOUR[name]], self._colour_luts[j])

    def preprocess(self, rgbs: Sequence[np.ndarray], depths: Sequence[np.ndarray | None] | None = None) -> np.ndarray:
        """The model's input tensor for ``rgbs`` (and ``depths``): resized, channels ordered, normalised.

        What the network sees; ``segment_batch`` runs it. ``docs/segmenter.md`` gives the formula.
        """
        rgbs = list(rgbs)
        return self._input(rgbs, self._depths(rgbs, depths))

    def _input(self, rgbs: list[np.ndarray], depths: list[np.ndarray | None]) -> np.ndarray:
        spec = self.info.input
        x = np.empty(spec.shape(len(rgbs)), np.float32 if spec.dtype == "float32" else np.uint8)
        for b, (rgb, depth) in enumerate(zip(rgbs, depths, strict=True)):
            self._fill(x[b], rgb, depth if self.uses_depth else None)
        return x

    def _depths(self, rgbs: list[np.ndarray], depths: Sequence[np.ndarray | None] | None) -> list[np.ndarray | None]:
        """``depths`` as a list beside ``rgbs``, every frame checked."""
        if depths is None:
            depths = [None] * len(rgbs)
        else:
            depths = list(depths)
            if len(depths) != len(rgbs):
                raise ValueError(f"{len(rgbs)} rgb images but {len(depths)} depth images")
        many = len(rgbs) > 1
        for b, (rgb, depth) in enumerate(zip(rgbs, depths, strict=True)):
            self._check(rgb, depth, f"frame {b}: " if many else "")
        return depths

    # -- output --------------------------------------------------------------------------------------

    def _labels(self, out: np.ndarray, count: int) -> list[np.ndarray]:
        """Our class ids ``(h, w)`` uint8 at the model's output size, one per image, from the raw output."""
        spec = self.info.output
        if out.ndim == 0 or out.shape[0] < count:
            raise ValueError(f"{self.path}: output {spec.name!r} is {out.shape}, expected a batch of {count}")
        if spec.kind == "labels":
            if out.ndim == 4 and out.shape[1] == 1:
                out = out[:, 0]
            elif out.ndim == 4 and out.shape[3] == 1:
                out = out[..., 0]
            if out.ndim != 3:
                raise ValueError(f"{self.path}: labels output {spec.name!r} is {out.shape}, expected [batch, H, W]")
            return [_lookup(out[b], self.info.lookup) for b in range(count)]
        if out.ndim != 4:
            raise ValueError(f"{self.path}: logits output {spec.name!r} is {out.shape}, expected 4 axes")
        k = out.shape[1] if spec.layout == "NCHW" else out.shape[3]
        lookup = self._lookup_for(k)
        if spec.layout == "NCHW":
            return [_argmax_lookup(out[b], lookup) for b in range(count)]
        return [_lookup(np.argmax(out[b], axis=-1), lookup) for b in range(count)]

    def _lookup_for(self, k: int) -> np.ndarray:
        """The lookup table for ``k`` output channels (only a model with a dynamic channel axis can differ
        from the table made at load time)."""
        lookup = self.info.lookup
        if k == len(lookup):
            return lookup
        if self.info.class_map is None or k < len(lookup):
            raise ValueError(
                f"{self.path}: output {self.info.output.name!r} has {k} channels, but the "
                f"{self.info.source} maps {len(lookup)}"
            )
        return np.concatenate([lookup, np.zeros(k - len(lookup), np.uint8)])  # the map's unlisted -> void

    # -- the API -------------------------------------------------------------------------------------

    def segment(self, rgb: np.ndarray, depth: np.ndarray | None = None) -> np.ndarray:
        """Our class ids ``(H, W)`` uint8 of one RGB frame (``(H, W, 3)`` uint8), at the frame's size.

        ``depth`` (``(H, W)`` float32 metres, NaN where invalid) is needed by a model with a depth channel
        and ignored by others.
        """
        return self.segment_batch([rgb], None if depth is None else [depth])[0]

    def segment_batch(
        self,
        rgbs: Sequence[np.ndarray],
        depths: Sequence[np.ndarray | None] | None = None,
        batch_size: int = 8,
    ) -> list[np.ndarray]:
        """``segment`` of many frames (any sizes), run ``batch_size`` at a time (a model with a fixed batch
        size runs that many at a time, the last batch padded)."""
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        rgbs = list(rgbs)
        depths = self._depths(rgbs, depths)
        fixed = self.info.input.batch
        step = fixed if fixed is not None else batch_size
        labels: list[np.ndarray] = []
        for s in range(0, len(rgbs), step):
            chunk = rgbs[s : s + step]
            x = self._input(chunk, depths[s : s + step])
            if fixed is not None and len(chunk) < fixed:
                pad = np.zeros((fixed - len(chunk), *x.shape[1:]), x.dtype)
                x = np.concatenate([x, pad])
            out = self.session.run([self.info.output.name], {self.info.input.name: x})[0]
            for rgb, lab in zip(chunk, self._labels(out, len(chunk)), strict=True):
                labels.append(_to_size(lab, rgb.shape[:2]))
        return labels


def _to_size(labels: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``labels`` at ``size`` (h, w): nearest neighbour, so every pixel keeps one of the model's labels."""
    h, w = size
    if labels.shape == (h, w):
        return labels
    return cv2.resize(labels, (w, h), interpolation=cv2.INTER_NEAREST)


def _describe(a: object) -> str:
    if isinstance(a, np.ndarray):
        return f"shape {a.shape} dtype {a.dtype}"
    return type(a).__name__
