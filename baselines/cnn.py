"""CNN baselines trained from scratch on our frames: ``AMOSNetLike`` and ``NetVLADLike`` (torch).

No pretrained ImageNet weights can be downloaded on the machine these run on, so both networks start
from random weights (seeded) and learn from the training frames alone. Both share one small backbone
design (separate weights): five conv layers, "conv1" to "conv5" as in CaffeNet/AlexNet, each with
BatchNorm and ReLU:

    conv1 5x5/2 (32) -> max-pool 2 -> conv2 3x3 (64) -> max-pool 2 -> conv3 3x3 (96)
    -> conv4 3x3 (128) -> conv5 3x3 (128)                      at 128x96 input: conv5 is 16x12

Frames are resized (``cv2.INTER_AREA``) to ``width x height`` (default 128x96; the training times are
in ``bench/vpr_compare.md``'s methods table) and mapped to ``(rgb / 255 - 0.45) / 0.25``
(``input_norm="fixed"``, a fixed mean and deviation as the original networks use) or standardised per
image and channel (``"image"``). Augmentation (``augment=True``, training only, the same for both):
contrast about the image mean in [0.7, 1.3], brightness gain in [0.6, 1.4], per-channel gain in
[0.9, 1.1], gamma in [0.7, 1.5], and a translation of up to ``shift`` pixels (edge pixels repeated):
generic photometric jitter, not modelled on any test condition, and no mirroring (a mirrored street is
another place).

``augment="appearance"`` (opt-in, ``bench/baselines_unseen.py``) trains with the segmenter's appearance
augmentation instead, so that a comparison with the graph model (whose segmenter learnt from it) is
fair: each training image, every time it is drawn into a batch, goes through
``vpr.models.seg_augment.photometric`` with the default ``AugmentConfig`` (fog by Koschmieder's law
placed by the frame's depth, sky by its labels; brightness, contrast, saturation, white balance and
hue; strong darkening or a mild gamma; blur; noise), drawn from a generator seeded by ``seed``; the
frames' depth and labels are kept at the input size for it (nearest neighbour; a frame without labels
counts no pixel as sky). Then the same ``shift`` translation, but *not* the generic jitter: the
segmenter's transforms already change brightness, contrast, colour and gamma, over ranges that cover
the jitter's, so stacking both would train the baselines on harsher appearance change than the
segmenter saw (a darkened image darkened again), not on the same. The segmenter's geometric transforms
(scale, crop, mirroring) are left out: a mirrored street is another place, and the translation stands
for the crop. ``False`` and ``True`` train exactly as before (and leave the config, and so the cached
baselines' keys, as they were). Adam (learning rate ``lr``, L2 weight decay ``weight_decay``) for ``epochs`` epochs;
with validation frames given, the epoch with the lowest validation loss is kept (the later one on a
tie), else the last.

- ``AMOSNetLike``: after AMOSNet (Chen et al., "Deep Learning Features at Scale for Visual Place
  Recognition", ICRA 2017), a CNN trained to classify places (there: 2,543 places of SPED), whose
  convolutional features are the place descriptor. Here: conv5 -> adaptive max-pool 3x4 -> two fully
  connected layers (512, then one output per training place), cross-entropy on the training frames'
  place ids. Descriptor: conv5 max-pooled over a ``grid x grid`` spatial grid, flattened, L2-normalised
  (``128 * grid^2`` floats; 512 with the default 2x2).
- ``NetVLADLike``: after NetVLAD (Arandjelovic et al., "NetVLAD: CNN architecture for weakly supervised
  place recognition", CVPR 2016). conv5's local descriptors (L2-normalised per location) go through a
  NetVLAD layer: soft assignment ``a_k(x) = softmax_k(w_k . x + b_k)`` to ``clusters`` centres ``c_k``,
  residuals ``V_k = sum_x a_k(x) (x - c_k)``, intra-normalisation (each ``V_k`` to unit L2), then L2 of
  the whole ``clusters * 128`` vector (2,048 floats with 16 clusters). The centres are initialised by
  k-means on conv5 descriptors of training frames, with the paper's parametrisation of the assignment,
  ``w_k = 2 alpha c_k`` and ``b_k = -alpha |c_k|^2``, and ``alpha`` set so that the nearest centre gets
  on average 100 times the weight of the second (after the rule of the public PyTorch port). Loss: the
  paper's weakly supervised triplet ranking loss ``sum_j max(0, min_i d^2(q, p_i) + m - d^2(q, n_j))``
  with the place ids as the supervision: in each batch of ``places_per_batch`` places x
  ``frames_per_place`` frames, every frame is a query ``q``, its best positive the nearest frame of its
  place, and the ``hard_negatives`` negatives of other places with the largest loss terms are summed
  (the paper uses 10 hard negatives per query), margin ``m`` on squared distances of unit descriptors
  (the paper: 0.1). The paper reduces its 32k-d descriptor by PCA whitening to 4,096; ours is small
  enough to keep whole.

Checkpoints (``save`` / ``load``) hold the config, the weights, the training places and the history.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import ClassVar, TypeVar

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F
from tqdm import tqdm

from vpr.baselines.base import DenseCosine, as_frames, check_training_set
from vpr.baselines.cnn_training import (
    INPUT_NORMS,
    appearance,
    augment,
    kmeans,
    normalise_images,
    place_batches,
    preprocess,
    preprocess_rgbd,
    ranking_loss,
    squared_distances,
)
from vpr.runtime.files import atomic_path, check_format
from vpr.runtime.frame import Frame

CNN_FORMAT = "graphvpr-baseline-cnn"
CNN_FORMAT_VERSION = 1
BACKBONE_WIDTHS = (32, 64, 96, 128, 128)
#: ``CNNConfig.augment``'s values: none, the generic jitter and shift, the segmenter's appearance and shift
APPEARANCE = "appearance"
AUGMENTS = (False, True, APPEARANCE)


@dataclass(frozen=True)
class CNNConfig:
    """What both CNN baselines share."""

    width: int = 128
    height: int = 96
    epochs: int = 30
    lr: float = 1e-3
    weight_decay: float = 1e-4
    input_norm: str = "fixed"  # one of INPUT_NORMS (see ``normalise_images``)
    augment: bool | str = True  # one of AUGMENTS (module docstring)
    shift: int = 8  # pixels of random translation (augmentation)
    threads: int = 2  # torch threads while training
    seed: int = 0

    def __post_init__(self) -> None:
        if self.width < 32 or self.height < 32:
            raise ValueError(f"the input must be at least 32x32 pixels, got {self.width}x{self.height}")
        if self.epochs < 1 or self.threads < 1:
            raise ValueError(f"epochs and threads must be >= 1, got {self.epochs} and {self.threads}")
        if self.lr <= 0 or self.weight_decay < 0 or self.shift < 0:
            raise ValueError("lr must be > 0, weight_decay and shift >= 0")
        if self.input_norm not in INPUT_NORMS:
            raise ValueError(f"unknown input_norm {self.input_norm!r}; valid: {', '.join(INPUT_NORMS)}")
        if not (isinstance(self.augment, bool) or self.augment == APPEARANCE):
            raise ValueError(f"unknown augment {self.augment!r}; valid: {', '.join(map(repr, AUGMENTS))}")

    @property
    def descriptor_dim(self) -> int:
        """Length of the method's descriptor."""
        raise NotImplementedError


@dataclass(frozen=True)
class AMOSNetConfig(CNNConfig):
    batch_size: int = 32
    grid: int = 2  # descriptor: conv5 max-pooled over grid x grid cells
    hidden: int = 512  # first fully connected layer of the classifier
    dropout: float = 0.5

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.batch_size < 2 or self.grid < 1 or self.hidden < 1 or not 0 <= self.dropout < 1:
            raise ValueError("batch_size must be >= 2, grid and hidden >= 1, dropout in [0, 1)")

    @property
    def descriptor_dim(self) -> int:
        """conv5's channels in each of ``grid x grid`` cells."""
        return BACKBONE_WIDTHS[-1] * self.grid**2


@dataclass(frozen=True)
class NetVLADConfig(CNNConfig):
    clusters: int = 16
    margin: float = 0.1
    places_per_batch: int = 16
    frames_per_place: int = 4
    hard_negatives: int = 10
    init_descriptors: int = 20000  # conv5 descriptors sampled for the k-means initialisation

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.clusters < 1 or self.places_per_batch < 2 or self.frames_per_place < 2 or self.hard_negatives < 1:
            raise ValueError("clusters and hard_negatives must be >= 1, places_per_batch and frames_per_place >= 2")
        if self.margin <= 0 or self.init_descriptors < self.clusters:
            raise ValueError("margin must be > 0 and init_descriptors >= clusters")

    @property
    def descriptor_dim(self) -> int:
        """conv5's channels for each of ``clusters`` centres."""
        return BACKBONE_WIDTHS[-1] * self.clusters


# ------------------------------------------------------------------------------------------ layers


def backbone(widths: tuple[int, ...] = BACKBONE_WIDTHS) -> nn.Sequential:
    """conv1..conv5 (module docstring); output stride 8."""
    if len(widths) != 5:
        raise ValueError(f"the backbone has five conv layers, got {len(widths)} widths")

    def block(cin: int, cout: int, k: int, stride: int = 1) -> list[nn.Module]:
        return [nn.Conv2d(cin, cout, k, stride, k // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]

    w = widths
    return nn.Sequential(
        *block(3, w[0], 5, 2),
        nn.MaxPool2d(2),
        *block(w[0], w[1], 3),
        nn.MaxPool2d(2),
        *block(w[1], w[2], 3),
        *block(w[2], w[3], 3),
        *block(w[3], w[4], 3),
    )


class NetVLAD(nn.Module):
    """The NetVLAD layer (Arandjelovic et al. 2016): ``(B, D, H, W)`` local descriptors to ``(B, K*D)``
    intra-normalised, L2-normalised VLAD vectors."""

    def __init__(self, clusters: int, dim: int, alpha: float = 100.0) -> None:
        super().__init__()
        self.clusters, self.dim = clusters, dim
        self.centres = nn.Parameter(torch.randn(clusters, dim) * 0.1)
        self.assign = nn.Conv2d(dim, clusters, 1, bias=True)
        self.init_from_centres(self.centres.detach(), alpha)

    @torch.no_grad()
    def init_from_centres(self, centres: torch.Tensor, alpha: float) -> None:
        """Centres ``c_k`` with ``w_k = 2 alpha c_k`` and ``b_k = -alpha |c_k|^2``: the assignment is then
        ``softmax_k(-alpha |x - c_k|^2)``."""
        self.centres.copy_(centres)
        self.assign.weight.copy_((2.0 * alpha * centres)[:, :, None, None])
        self.assign.bias.copy_(-alpha * centres.pow(2).sum(1))

    def soft_assignment(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, K, H*W)`` assignment weights of each location to each centre (sum 1 over K)."""
        return F.softmax(self.assign(x).flatten(2), dim=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a = self.soft_assignment(x)  # (B, K, N)
        flat = x.flatten(2)  # (B, D, N)
        v = torch.bmm(a, flat.transpose(1, 2)) - a.sum(2, keepdim=True) * self.centres[None]  # (B, K, D)
        v = F.normalize(v, dim=2)  # intra-normalisation
        return F.normalize(v.flatten(1), dim=1)


class AMOSNetModel(nn.Module):
    def __init__(self, num_classes: int, cfg: AMOSNetConfig) -> None:
        super().__init__()
        self.features = backbone()
        self.grid = cfg.grid
        c = BACKBONE_WIDTHS[-1]
        self.classifier = nn.Sequential(
            nn.AdaptiveMaxPool2d((3, 4)),
            nn.Flatten(),
            nn.Dropout(cfg.dropout),
            nn.Linear(c * 12, cfg.hidden),
            nn.ReLU(inplace=True),
            nn.Dropout(cfg.dropout),
            nn.Linear(cfg.hidden, num_classes),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Class logits."""
        return self.classifier(self.features(x))

    def descriptor(self, x: torch.Tensor) -> torch.Tensor:
        """conv5 max-pooled over a grid x grid spatial grid, L2-normalised."""
        return F.normalize(F.adaptive_max_pool2d(self.features(x), self.grid).flatten(1), dim=1)


class NetVLADModel(nn.Module):
    def __init__(self, cfg: NetVLADConfig) -> None:
        super().__init__()
        self.features = backbone()
        self.vlad = NetVLAD(cfg.clusters, BACKBONE_WIDTHS[-1])

    def local(self, x: torch.Tensor) -> torch.Tensor:
        """conv5 local descriptors, L2-normalised at each location."""
        return F.normalize(self.features(x), dim=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.vlad(self.local(x))

    descriptor = forward


# ------------------------------------------------------------------------------------------ methods

T = TypeVar("T", bound="_CNNDescriptor")


class _CNNDescriptor(DenseCosine):
    """The shared part: fitting loop, description, checkpoints."""

    name: ClassVar[str]
    config_class: ClassVar[type[CNNConfig]]

    def __init__(self, config: CNNConfig | None = None) -> None:
        config = config or self.config_class()
        if not isinstance(config, self.config_class):
            raise ValueError(f"{type(self).__name__} takes a {self.config_class.__name__}, got {type(config).__name__}")
        self.config = config
        self.net: nn.Module | None = None
        self.classes: list[int] = []  # training place ids (AMOSNet: the class of each output)
        self.history: list[dict] = []
        self.train_info: dict = {}

    # -- what each method defines
    def _make_net(self, places: np.ndarray) -> nn.Module:
        raise NotImplementedError

    def _prepare(self, net: nn.Module, images: torch.Tensor, places: np.ndarray, gen: torch.Generator) -> None:
        """Anything to do before the first step (NetVLAD: the centre initialisation)."""

    def _batches(self, places: np.ndarray, rng: np.random.Generator) -> list[np.ndarray]:
        raise NotImplementedError

    def _loss(self, net: nn.Module, x: torch.Tensor, places: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _val_loss(self, net: nn.Module, train: tuple[torch.Tensor, np.ndarray], val: tuple[torch.Tensor, np.ndarray]):
        raise NotImplementedError

    # -- the common part
    @property
    def dim(self) -> int:
        """Length of the descriptor (``config.descriptor_dim``)."""
        return self.config.descriptor_dim

    def _net_or_raise(self) -> nn.Module:
        if self.net is None:
            raise ValueError(
                f"{self.name} is not trained: call fit(frames, places) or {type(self).__name__}.load(path)"
            )
        return self.net

    def fit(
        self: T,
        frames: Sequence[Frame],
        places: Sequence[int],
        val_frames: Sequence[Frame] | None = None,
        val_places: Sequence[int] | None = None,
        progress: bool = False,
    ) -> T:
        """Train from scratch on ``frames``; with validation frames, keep the epoch of lowest validation
        loss. Uses ``config.threads`` torch threads (restored afterwards)."""
        frames = as_frames(frames)
        p = check_training_set(frames, places)
        has_val = val_frames is not None and len(val_frames) > 0
        if has_val and val_places is None:
            raise ValueError("val_frames need val_places")
        vp = check_training_set(val_frames, val_places) if has_val else None
        c = self.config
        threads = torch.get_num_threads()
        torch.set_num_threads(c.threads)
        try:
            t0 = time.perf_counter()
            torch.manual_seed(c.seed)
            gen = torch.Generator().manual_seed(c.seed)
            scene = None  # depth and labels at the input size, for the appearance augmentation
            if c.augment == APPEARANCE:
                images, *scene = preprocess_rgbd(frames, c.width, c.height, progress, f"{self.name}: frames")
            else:
                images = preprocess(frames, c.width, c.height, progress, f"{self.name}: frames")
            val = None
            if val_frames is not None and vp is not None:
                val = (preprocess(val_frames, c.width, c.height, progress, f"{self.name}: val frames"), vp)
            self.classes = sorted(set(p.tolist()))
            self.train_info = {}
            net = self._make_net(p)
            self._prepare(net, images, p, gen)
            best = self._train(net, (images, p), val, gen, progress, scene)
            if best is not None:
                net.load_state_dict(best[2])
            self.net = net.eval()
            self.train_info |= {
                "frames": len(frames),
                "val_frames": 0 if val is None else len(val[1]),
                "places": len(self.classes),
                "epochs": c.epochs,
                "best_epoch": c.epochs if best is None else best[1],
                "seconds": time.perf_counter() - t0,
            }
        finally:
            torch.set_num_threads(threads)
        return self

    def _train(
        self,
        net: nn.Module,
        train: tuple[torch.Tensor, np.ndarray],
        val: tuple[torch.Tensor, np.ndarray] | None,
        gen: torch.Generator,
        progress: bool,
        scene: Sequence[np.ndarray] | None = None,
    ) -> tuple[float, int, dict] | None:
        """Adam for ``config.epochs`` epochs on ``train`` (images, places); the history in ``self.history``.
        ``scene`` is the training images' (depth, labels) for the appearance augmentation. Returns the
        (validation loss, epoch, weights) of the best epoch, None without validation."""
        c = self.config
        images, p = train
        rng = np.random.default_rng(c.seed)
        looks = np.random.default_rng([c.seed, 1])  # the appearance augmentation's draws, a stream of their own
        opt = torch.optim.Adam(net.parameters(), lr=c.lr, weight_decay=c.weight_decay)
        epochs = [self._batches(p, rng) for _ in range(c.epochs)]
        bar = tqdm(total=sum(map(len, epochs)), desc=f"{self.name}: training", unit="step", disable=not progress)
        best: tuple[float, int, dict] | None = None
        self.history = []
        for epoch, batches in enumerate(epochs, 1):
            net.train()
            losses = []
            for idx in batches:
                x = normalise_images(self._augmented(images[idx], idx, scene, gen, looks), c.input_norm)
                loss = self._loss(net, x, torch.from_numpy(p[idx]))
                opt.zero_grad()
                loss.backward()
                opt.step()
                losses.append(float(loss.detach()))
                bar.update(1)
            row = {"epoch": epoch, "train_loss": float(np.mean(losses))}
            if val is not None:
                net.eval()
                v = row["val_loss"] = float(self._val_loss(net, train, val))
                # a tie goes to the later epoch; an undefined loss (no usable validation frame) selects nothing
                if math.isfinite(v) and (best is None or v <= best[0]):
                    best = (v, epoch, {k: t.clone() for k, t in net.state_dict().items()})
            self.history.append(row)
            bar.set_postfix({k: f"{v:.3f}" for k, v in row.items() if k != "epoch"})
        bar.close()
        return best

    def _augmented(
        self,
        batch: torch.Tensor,
        idx: np.ndarray,
        scene: Sequence[np.ndarray] | None,
        gen: torch.Generator,
        looks: np.random.Generator,
    ) -> torch.Tensor:
        """The training images ``batch`` (rows ``idx``) as ``config.augment`` says (module docstring)."""
        c = self.config
        if c.augment == APPEARANCE:
            assert scene is not None, "the appearance augmentation needs the frames' depth and labels"
            depth, labels = scene
            return augment(appearance(batch, depth[idx], labels[idx], looks), c.shift, gen, jitter=False)
        return augment(batch, c.shift, gen) if c.augment else batch

    def _batched(self, fn: Callable[[torch.Tensor], torch.Tensor], images: torch.Tensor) -> torch.Tensor:
        """``fn`` of the normalised images, 64 at a time, concatenated (``images`` must not be empty)."""
        return torch.cat(
            [fn(normalise_images(images[s : s + 64], self.config.input_norm)) for s in range(0, len(images), 64)]
        )

    @torch.inference_mode()
    def _describe_images(self, images: torch.Tensor) -> np.ndarray:
        net = self._net_or_raise().eval()
        if len(images) == 0:
            return np.zeros((0, self.dim), np.float32)
        return self._batched(net.descriptor, images).numpy().astype(np.float32)

    def describe(self, frames: Sequence[Frame]) -> np.ndarray:
        """``[N, D]`` float32 unit descriptors (on the current torch thread count)."""
        frames = as_frames(frames)
        return self._describe_images(preprocess(frames, self.config.width, self.config.height))

    def save(self, path: str | Path) -> Path:
        net = self._net_or_raise()
        path = Path(path)
        with atomic_path(path) as tmp:
            torch.save(
                {
                    "format": CNN_FORMAT,
                    "format_version": CNN_FORMAT_VERSION,
                    "kind": self.name,
                    "config": asdict(self.config),
                    "state_dict": net.state_dict(),
                    "classes": self.classes,
                    "history": self.history,
                    "train_info": self.train_info,
                },
                tmp,
            )
        return path

    @classmethod
    def load(cls: type[T], path: str | Path) -> T:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{cls.name} checkpoint not found: {path}")
        try:
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # torch raises several types for a file that is not a checkpoint
            raise ValueError(f"{path} is not a readable torch checkpoint: {exc}") from exc
        check_format(
            ckpt if isinstance(ckpt, dict) else {}, path, CNN_FORMAT, CNN_FORMAT_VERSION, "a CNN baseline checkpoint"
        )
        if ckpt.get("kind") != cls.name:
            raise ValueError(f"{path} holds a {ckpt.get('kind')!r} model, not {cls.name!r}")
        out = cls(cls.config_class(**ckpt["config"]))
        out.classes = list(ckpt["classes"])
        net = out._make_net(np.asarray(out.classes, np.int64))
        net.load_state_dict(ckpt["state_dict"])
        out.net = net.eval()
        out.history = list(ckpt["history"])
        out.train_info = dict(ckpt["train_info"])
        return out


class AMOSNetLike(_CNNDescriptor):
    """Place classification CNN; descriptor: grid-pooled conv5 (module docstring)."""

    name = "amosnet"
    config_class = AMOSNetConfig
    config: AMOSNetConfig

    def _make_net(self, places: np.ndarray) -> nn.Module:
        return AMOSNetModel(len(self.classes), self.config)

    def _targets(self, places: torch.Tensor) -> torch.Tensor:
        lookup = {p: i for i, p in enumerate(self.classes)}
        return torch.tensor([lookup.get(int(p), -100) for p in places], dtype=torch.long)

    def _batches(self, places: np.ndarray, rng: np.random.Generator) -> list[np.ndarray]:
        perm = rng.permutation(len(places))
        b = self.config.batch_size
        # drop a last batch of one frame: BatchNorm cannot train on it
        return [perm[s : s + b] for s in range(0, len(perm), b) if len(perm[s : s + b]) > 1] or [perm]

    def _loss(self, net: nn.Module, x: torch.Tensor, places: torch.Tensor) -> torch.Tensor:
        return F.cross_entropy(net(x), self._targets(places))

    @torch.inference_mode()
    def _val_loss(self, net, train, val) -> float:
        images, places = val
        t = self._targets(torch.from_numpy(places))
        keep = t >= 0
        if not keep.any():
            return float("nan")
        return float(F.cross_entropy(self._batched(net, images)[keep], t[keep]))


class NetVLADLike(_CNNDescriptor):
    """CNN + NetVLAD layer trained with the triplet ranking loss (module docstring)."""

    name = "netvlad"
    config_class = NetVLADConfig
    config: NetVLADConfig

    def _make_net(self, places: np.ndarray) -> nn.Module:
        return NetVLADModel(self.config)

    @torch.no_grad()
    def _prepare(self, net: nn.Module, images: torch.Tensor, places: np.ndarray, gen: torch.Generator) -> None:
        c = self.config
        assert isinstance(net, NetVLADModel)
        net.eval()
        pick = torch.randperm(len(images), generator=gen)[: min(len(images), 64)]
        local = net.local(normalise_images(images[pick], c.input_norm))  # (n, D, H, W)
        x = local.permute(0, 2, 3, 1).reshape(-1, local.shape[1])
        x = x[torch.randperm(len(x), generator=gen)[: c.init_descriptors]]
        centres = kmeans(x, c.clusters, gen)
        d2 = torch.cdist(x, centres).pow(2).sort(1).values
        gap = float((d2[:, 1] - d2[:, 0]).mean()) if c.clusters > 1 else 0.0
        alpha = -math.log(0.01) / gap if gap > 0 else 100.0
        net.vlad.init_from_centres(centres, alpha)
        self.train_info["alpha"] = alpha

    def _batches(self, places: np.ndarray, rng: np.random.Generator) -> list[np.ndarray]:
        return place_batches(places, self.config.places_per_batch, self.config.frames_per_place, rng)

    def _loss(self, net: nn.Module, x: torch.Tensor, places: torch.Tensor) -> torch.Tensor:
        d = net(x)
        d2 = squared_distances(d, d)
        same = places[:, None] == places[None, :]
        eye = torch.eye(len(places), dtype=torch.bool)
        return ranking_loss(d2, same & ~eye, ~same, self.config.margin, self.config.hard_negatives)

    @torch.inference_mode()
    def _val_loss(self, net, train, val) -> float:
        dt, dv = self._batched(net, train[0]), self._batched(net, val[0])
        pt, pv = torch.from_numpy(train[1]), torch.from_numpy(val[1])
        same = pv[:, None] == pt[None, :]
        return float(
            ranking_loss(squared_distances(dv, dt), same, ~same, self.config.margin, self.config.hard_negatives)
        )


def method_classes() -> dict[str, type[_CNNDescriptor]]:
    """The CNN baselines by name."""
    return {AMOSNetLike.name: AMOSNetLike, NetVLADLike.name: NetVLADLike}
