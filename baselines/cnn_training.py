"""The training-side pieces of the CNN baselines (``vpr.baselines.cnn``, whose docstring describes them):
frames to input tensors (with their depth and labels for the appearance augmentation), the two input
normalisations, the augmentations (the generic jitter and shift, and the segmenter's appearance
transforms), NetVLAD's P x K batches of places, its triplet ranking loss, and the k-means of its centre
initialisation.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np
import torch
from torch.nn import functional as F
from tqdm import tqdm

from vpr.baselines.base import rgb_of
from vpr.runtime.frame import Frame

MEAN, STD = 0.45, 0.25  # of the "fixed" input normalisation
INPUT_NORMS = ("image", "fixed")


def preprocess(
    frames: Sequence[Frame], width: int, height: int, progress: bool = False, what: str = ""
) -> torch.Tensor:
    """``(N, 3, height, width)`` uint8 tensor of the frames' RGB, resized with ``cv2.INTER_AREA``."""
    out = np.empty((len(frames), 3, height, width), np.uint8)
    for i, f in enumerate(tqdm(frames, desc=what or "loading", unit="frame", disable=not progress)):
        rgb = rgb_of(f)
        if rgb.shape[:2] != (height, width):
            rgb = cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA)
        out[i] = rgb.transpose(2, 0, 1)
    return torch.from_numpy(out)


def preprocess_rgbd(
    frames: Sequence[Frame], width: int, height: int, progress: bool = False, what: str = ""
) -> tuple[torch.Tensor, np.ndarray, np.ndarray]:
    """``preprocess``'s images, each frame read once, with its depth and labels at the same size, for
    ``appearance``: ``(images (N, 3, height, width) uint8, depth (N, height, width) float32 metres with
    NaN invalid, labels (N, height, width) uint8)``. Depth and labels are resized by nearest neighbour
    (no blended depths or class ids, as ``vpr.models.seg_augment.geometric``); a frame without labels
    gets void (0) everywhere, so that its fog treats no pixel as sky (as ``fog_distance`` without labels)."""
    images = np.empty((len(frames), 3, height, width), np.uint8)
    depth = np.empty((len(frames), height, width), np.float32)
    labels = np.zeros((len(frames), height, width), np.uint8)
    for i, f in enumerate(tqdm(frames, desc=what or "loading", unit="frame", disable=not progress)):
        rgb, d, lab = rgb_of(f), f.depth, f.labels
        if rgb.shape[:2] != (height, width):
            rgb = cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA)
            d = cv2.resize(d, (width, height), interpolation=cv2.INTER_NEAREST)
            lab = None if lab is None else cv2.resize(lab, (width, height), interpolation=cv2.INTER_NEAREST)
        images[i] = rgb.transpose(2, 0, 1)
        depth[i] = d
        if lab is not None:
            labels[i] = lab
    return torch.from_numpy(images), depth, labels


def normalise_images(images: torch.Tensor, mode: str = "fixed") -> torch.Tensor:
    """The networks' float input of images (uint8, or float in [0, 1]): ``"image"`` standardises each
    image's channels to zero mean and unit deviation, ``"fixed"`` maps ``v`` to ``(v - 0.45) / 0.25``."""
    x = images.float() / 255.0 if images.dtype == torch.uint8 else images
    if mode == "fixed":
        return (x - MEAN) / STD
    if mode == "image":
        mean = x.mean(dim=(2, 3), keepdim=True)
        return (x - mean) / x.std(dim=(2, 3), keepdim=True).clamp_min(1e-3)
    raise ValueError(f"unknown input normalisation {mode!r}; valid: {', '.join(INPUT_NORMS)}")


def augment(images: torch.Tensor, shift: int, gen: torch.Generator, jitter: bool = True) -> torch.Tensor:
    """Photometric jitter (unless ``jitter`` is False) and a random translation of a uint8 batch (module
    docstring): floats in [0, 1], for ``normalise_images``."""
    x = images.float() / 255.0
    b = len(x)

    def uniform(lo: float, hi: float, *shape: int) -> torch.Tensor:
        return lo + (hi - lo) * torch.rand(b, *shape, generator=gen)

    if jitter:
        mean = x.mean(dim=(1, 2, 3), keepdim=True)
        x = (x - mean) * uniform(0.7, 1.3, 1, 1, 1) + mean
        x = x * uniform(0.6, 1.4, 1, 1, 1) * uniform(0.9, 1.1, 3, 1, 1)
        x = x.clamp(0.0, 1.0) ** uniform(0.7, 1.5, 1, 1, 1)
    if shift > 0:
        h, w = x.shape[2:]
        padded = F.pad(x, (shift, shift, shift, shift), mode="replicate")
        offs = torch.randint(0, 2 * shift + 1, (b, 2), generator=gen).tolist()
        x = torch.stack([padded[i, :, dy : dy + h, dx : dx + w] for i, (dy, dx) in enumerate(offs)])
    return x


def appearance(images: torch.Tensor, depth: np.ndarray, labels: np.ndarray, rng: np.random.Generator) -> torch.Tensor:
    """The segmenter's appearance transforms (``vpr.models.seg_augment.photometric`` with the default
    ``AugmentConfig``: fog placed by ``depth`` and ``labels``, colour jitter, strong darkening, blur,
    noise) on each image of a uint8 batch ``(B, 3, H, W)``, drawn from ``rng`` in batch order; ``depth``
    and ``labels`` are the images' ``(B, H, W)`` (``preprocess_rgbd``). Returns a uint8 batch of the same
    shape."""
    from vpr.models.seg_augment import AugmentConfig, photometric  # numpy and OpenCV only

    if depth.shape != (len(images), *images.shape[2:]) or labels.shape != depth.shape:
        raise ValueError(f"need one depth and label image per image {tuple(images.shape)}, got {depth.shape}")
    cfg = AugmentConfig()
    hwc = images.permute(0, 2, 3, 1).numpy()
    out = np.stack(
        [photometric(np.ascontiguousarray(x), d, lab, rng, cfg) for x, d, lab in zip(hwc, depth, labels, strict=True)]
    )
    return torch.from_numpy(out.transpose(0, 3, 1, 2).copy())


def place_batches(places: np.ndarray, per_batch: int, per_place: int, rng: np.random.Generator) -> list[np.ndarray]:
    """One epoch of P x K batches: ``per_batch`` places (with at least two frames) with ``per_place``
    frames each (without replacement where the place has enough); about one visit per training frame."""
    groups = {int(p): np.flatnonzero(places == p) for p in np.unique(places)}
    usable = [p for p, idx in groups.items() if len(idx) >= 2]
    if len(usable) < 2:
        raise ValueError("the ranking loss needs at least two places with two or more training frames each")
    p_batch = min(per_batch, len(usable))
    n_batches = max(1, math.ceil(len(places) / (p_batch * per_place)))
    out = []
    for _ in range(n_batches):
        chosen = rng.choice(usable, p_batch, replace=False)
        idx = [rng.choice(groups[int(p)], per_place, replace=len(groups[int(p)]) < per_place) for p in chosen]
        out.append(np.concatenate(idx))
    return out


def ranking_loss(
    d2: torch.Tensor, positive: torch.Tensor, negative: torch.Tensor, margin: float, hard: int
) -> torch.Tensor:
    """NetVLAD's triplet ranking loss of anchors ``[A]`` against candidates ``[M]``: squared distances
    ``d2 [A, M]``, masks of each anchor's positives and negatives; per anchor the sum of the ``hard``
    largest ``max(0, min_pos d2 + margin - d2_neg)``, averaged over anchors with both. 0 if none has."""
    big = torch.finfo(d2.dtype).max
    best_pos = torch.where(positive, d2, torch.full_like(d2, big)).min(1).values  # [A]
    terms = torch.where(negative, F.relu(best_pos[:, None] + margin - d2), torch.zeros_like(d2))
    valid = positive.any(1) & negative.any(1)
    if not valid.any():
        return d2.sum() * 0.0
    k = min(hard, d2.shape[1])
    return terms[valid].topk(k, dim=1).values.sum(1).mean()


def squared_distances(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``|a_i - b_j|^2`` of unit rows: ``2 - 2 a_i . b_j`` (clamped at 0)."""
    return (2.0 - 2.0 * a @ b.T).clamp_min(0.0)


@torch.no_grad()
def kmeans(x: torch.Tensor, k: int, gen: torch.Generator, iterations: int = 25) -> torch.Tensor:
    """Lloyd's k-means of rows ``x`` seeded by ``k`` distinct random rows; an emptied cluster keeps its
    centre."""
    centres = x[torch.randperm(len(x), generator=gen)[:k]].clone()
    for _ in range(iterations):
        assign = torch.cdist(x, centres).argmin(1)
        for j in range(k):
            members = x[assign == j]
            if len(members):
                centres[j] = members.mean(0)
    return centres
