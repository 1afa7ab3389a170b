"""The segmenter's training augmentation (``augment``): crop, scale, flip and appearance change (colour
jitter, strong darkening, fog from depth, noise, blur), so that the segmenter holds up at night and in fog.
``geometric`` moves the image, depth and labels alike; ``photometric`` changes the image only, placing the
fog (``add_fog``, Koschmieder's law) by the depth (``fog_distance``). Every draw comes from the caller's
``numpy`` generator, so a seeded generator gives the same sample. Numpy and OpenCV only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from vpr.models.seg_input import MAX_DEPTH, METRES_PER_MM, RGB_SCALE
from vpr.runtime.classes import CLASS_IDS
from vpr.runtime.readers.base import depth_to_metres

#: Distance, metres, given to sky pixels (and so to no-reading pixels labelled sky) by the fog.
SKY_DISTANCE = 1.0e4


@dataclass(frozen=True)
class AugmentConfig:
    """Random training transforms (``augment``). Probabilities are per sample; ``(lo, hi)`` pairs are
    uniform ranges.

    Geometric (image, depth and labels alike): scale by ``scale``, crop, mirror with probability ``flip``.
    Appearance, in this order: fog with probability ``fog`` (transmission ``exp(-beta * depth)``,
    ``beta`` in ``fog_beta`` per metre, grey airlight in ``fog_airlight``); brightness, contrast and
    saturation factors in ``1 +- brightness`` (etc.), per-channel gains in ``1 +- white_balance``, a hue
    rotation of up to ``hue`` of the colour circle; strong darkening with probability ``dark``
    (``gain * x ** gamma``, ``gain`` in ``dark_gain``, ``gamma`` in ``dark_gamma``), else a mild gamma
    ``exp(U(-gamma, gamma))``; Gaussian blur with probability ``blur`` (sigma in ``blur_sigma`` pixels);
    Gaussian noise with probability ``noise`` (sigma in ``noise_sigma``, on the 0..1 scale).
    """

    scale: tuple[float, float] = (0.75, 1.5)
    flip: float = 0.5
    fog: float = 0.3
    fog_beta: tuple[float, float] = (0.015, 0.12)
    fog_airlight: tuple[float, float] = (0.45, 0.95)
    brightness: float = 0.3
    contrast: float = 0.3
    saturation: float = 0.4
    white_balance: float = 0.08
    hue: float = 0.03
    dark: float = 0.3
    dark_gain: tuple[float, float] = (0.15, 0.6)
    dark_gamma: tuple[float, float] = (1.2, 2.2)
    gamma: float = 0.25
    blur: float = 0.25
    blur_sigma: tuple[float, float] = (0.4, 1.4)
    noise: float = 0.5
    noise_sigma: tuple[float, float] = (0.005, 0.04)

    def __post_init__(self) -> None:
        for name in ("flip", "fog", "dark", "blur", "noise"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"augmentation probability {name} must be in [0, 1], got {p}")
        for name in ("brightness", "contrast", "saturation", "white_balance"):
            v = getattr(self, name)
            if not 0.0 <= v < 1.0:
                raise ValueError(f"augmentation strength {name} must be in [0, 1), got {v}")
        if not 0.0 <= self.hue <= 0.5 or self.gamma < 0:
            raise ValueError(f"hue must be in [0, 0.5] and gamma >= 0, got {self.hue} and {self.gamma}")
        for name in ("scale", "fog_beta", "fog_airlight", "dark_gain", "dark_gamma", "blur_sigma", "noise_sigma"):
            lo, hi = getattr(self, name)
            if not 0.0 <= lo <= hi:
                raise ValueError(f"augmentation range {name} must be 0 <= lo <= hi, got {(lo, hi)}")
        if self.scale[0] <= 0 or (self.blur > 0 and self.blur_sigma[0] <= 0):
            raise ValueError(f"scale and blur_sigma must be positive, got {self.scale} and {self.blur_sigma}")


#: Every transform off: ``augment`` only crops (at scale 1) and never mirrors.
NO_AUGMENT = AugmentConfig(
    scale=(1.0, 1.0),
    flip=0.0,
    fog=0.0,
    brightness=0.0,
    contrast=0.0,
    saturation=0.0,
    white_balance=0.0,
    hue=0.0,
    dark=0.0,
    gamma=0.0,
    blur=0.0,
    noise=0.0,
)


def _uniform(rng: np.random.Generator, pair: tuple[float, float]) -> float:
    return float(rng.uniform(pair[0], pair[1]))


def crop_transform(
    src_size: tuple[int, int], out_size: tuple[int, int], scale: float, x0: float, y0: float, flip: bool
) -> np.ndarray:
    """The 2x3 affine map from output pixels to source pixels (``cv2.WARP_INVERSE_MAP``) of: scale the
    ``src_size`` (width, height) image by ``scale``, cut the ``out_size`` window at ``(x0, y0)`` of the
    scaled image, mirror it when ``flip``. Pixel centres map to pixel centres."""
    w_out = out_size[0]
    a = 1.0 / scale
    if flip:  # output column u shows window column w_out - 1 - u
        return np.array([[-a, 0.0, (w_out - 1 + x0 + 0.5) * a - 0.5], [0.0, a, (y0 + 0.5) * a - 0.5]])
    return np.array([[a, 0.0, (x0 + 0.5) * a - 0.5], [0.0, a, (y0 + 0.5) * a - 0.5]])


def geometric(
    rgb: np.ndarray,
    depth_mm: np.ndarray,
    labels: np.ndarray,
    out_size: tuple[int, int],
    rng: np.random.Generator,
    cfg: AugmentConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random scale, crop to ``out_size`` (width, height) and mirror, the same map for all three images:
    bilinear for ``rgb``, nearest for ``depth_mm`` and ``labels`` (no blended depths or class ids). The
    scale is raised where needed so that the window lies inside the image."""
    h, w = rgb.shape[:2]
    cw, ch = out_size
    if cw > w or ch > h:
        raise ValueError(f"crop {cw}x{ch} is larger than the frame {w}x{h} (width x height)")
    s = max(_uniform(rng, cfg.scale), cw / w, ch / h)
    x0 = float(rng.uniform(0.0, max(w * s - cw, 0.0)))
    y0 = float(rng.uniform(0.0, max(h * s - ch, 0.0)))
    m = crop_transform((w, h), out_size, s, x0, y0, bool(rng.random() < cfg.flip))
    flags = cv2.WARP_INVERSE_MAP
    border = cv2.BORDER_REPLICATE
    out_rgb = cv2.warpAffine(rgb, m, out_size, flags=flags | cv2.INTER_LINEAR, borderMode=border)
    out_depth = cv2.warpAffine(depth_mm, m, out_size, flags=flags | cv2.INTER_NEAREST, borderMode=border)
    out_labels = cv2.warpAffine(labels, m, out_size, flags=flags | cv2.INTER_NEAREST, borderMode=border)
    return out_rgb, out_depth, out_labels


def fog_distance(depth: np.ndarray, labels: np.ndarray | None = None, max_depth: float = MAX_DEPTH) -> np.ndarray:
    """A finite distance (metres) at every pixel for the fog: valid depth as is; sky pixels (by
    ``labels``) ``SKY_DISTANCE``; other invalid pixels (sensor holes, beyond range) the mean valid depth
    of their 15x15 neighbourhood, or ``max_depth`` where it has none."""
    valid = np.isfinite(depth)
    d = np.where(valid, depth, 0.0).astype(np.float32)
    vf = valid.astype(np.float32)
    num = cv2.blur(d, (15, 15), borderType=cv2.BORDER_REPLICATE)
    den = cv2.blur(vf, (15, 15), borderType=cv2.BORDER_REPLICATE)
    filled = np.where(den > 1e-3, num / np.maximum(den, 1e-3), np.float32(max_depth))
    out = np.where(valid, d, filled).astype(np.float32)
    if labels is not None:
        out[labels == CLASS_IDS["sky"]] = SKY_DISTANCE
    return out


def add_fog(image: np.ndarray, distance: np.ndarray, beta: float, airlight: float, gamma: float = 2.2) -> np.ndarray:
    """Koschmieder's fog on an image of 0..1 values ``[H, W, 3]``: in linear light (``x ** gamma``),
    ``I = J t + A (1 - t)`` with transmission ``t = exp(-beta * distance)`` and a grey airlight
    ``A = airlight ** gamma``, then back to the image's encoding. ``beta == 0`` leaves it unchanged."""
    t = np.exp(-np.float32(beta) * distance.astype(np.float32))[:, :, None]
    lin = np.power(np.clip(image, 0.0, 1.0), np.float32(gamma))
    a = np.float32(airlight) ** np.float32(gamma)
    return np.power(lin * t + a * (1.0 - t), np.float32(1.0 / gamma)).astype(np.float32)


def photometric(
    rgb: np.ndarray,
    depth: np.ndarray,
    labels: np.ndarray,
    rng: np.random.Generator,
    cfg: AugmentConfig,
) -> np.ndarray:
    """The appearance transforms of ``AugmentConfig`` (in its order) on an RGB uint8 image; ``depth``
    (metres, NaN invalid) and ``labels`` place the fog. Returns RGB uint8 of the same size."""
    x = rgb.astype(np.float32) * np.float32(RGB_SCALE)
    if rng.random() < cfg.fog:
        x = add_fog(x, fog_distance(depth, labels), _uniform(rng, cfg.fog_beta), _uniform(rng, cfg.fog_airlight))
    b = rng.uniform(1 - cfg.brightness, 1 + cfg.brightness)
    gains = rng.uniform(1 - cfg.white_balance, 1 + cfg.white_balance, 3)
    x = x * (b * gains).astype(np.float32)
    gray = x @ np.array([0.299, 0.587, 0.114], np.float32)
    c = np.float32(rng.uniform(1 - cfg.contrast, 1 + cfg.contrast))
    x = (x - gray.mean()) * c + gray.mean()
    s = np.float32(rng.uniform(1 - cfg.saturation, 1 + cfg.saturation))
    gray = x @ np.array([0.299, 0.587, 0.114], np.float32)
    x = np.clip(gray[:, :, None] + (x - gray[:, :, None]) * s, 0.0, 1.0)
    if cfg.hue > 0:
        hsv = cv2.cvtColor(x, cv2.COLOR_RGB2HSV)  # float input: H in degrees
        hsv[:, :, 0] = np.mod(hsv[:, :, 0] + np.float32(rng.uniform(-cfg.hue, cfg.hue) * 360.0), 360.0)
        x = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    if rng.random() < cfg.dark:
        x = np.float32(_uniform(rng, cfg.dark_gain)) * np.power(x, np.float32(_uniform(rng, cfg.dark_gamma)))
    elif cfg.gamma > 0:
        x = np.power(x, np.float32(math.exp(rng.uniform(-cfg.gamma, cfg.gamma))))
    if rng.random() < cfg.blur:
        x = cv2.GaussianBlur(x, (0, 0), _uniform(rng, cfg.blur_sigma))
    if rng.random() < cfg.noise:
        x = x + np.float32(_uniform(rng, cfg.noise_sigma)) * rng.standard_normal(x.shape, dtype=np.float32)
    return np.clip(np.rint(x * 255.0), 0, 255).astype(np.uint8)


def augment(
    rgb: np.ndarray,
    depth_mm: np.ndarray,
    labels: np.ndarray,
    out_size: tuple[int, int],
    rng: np.random.Generator,
    cfg: AugmentConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One training sample: ``geometric`` then ``photometric``. Returns ``(rgb uint8, depth float32
    metres with NaN invalid, labels uint8)``, all ``out_size`` (width, height)."""
    rgb, depth_mm, labels = geometric(rgb, depth_mm, labels, out_size, rng, cfg)
    depth = depth_to_metres(depth_mm, METRES_PER_MM)
    return photometric(rgb, depth, labels, rng, cfg), depth, labels
