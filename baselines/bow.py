"""DBoW2-style bag of binary words (Galvez-Lopez & Tardos, "Bags of Binary Words for Fast Place
Recognition in Image Sequences", IEEE T-RO 28(5), 2012), in numpy and OpenCV.

The pipeline, step by step as DBoW2 does it:

1. **Features**: OpenCV ORB (FAST corners at 8 pyramid levels, scale 1.2, rotated BRIEF: 256-bit
   descriptors as 32 bytes), up to ``BoWConfig.n_features`` per frame, from the grey image.
2. **Vocabulary**: a tree of branching ``k`` and depth ``L`` built by hierarchical clustering of the
   training descriptors (DBoW2's ``HKmeansStep``): each node's descriptors are split into ``k`` clusters
   by k-means in Hamming space, seeded by k-means++ (DBoW2's default), with the **bitwise majority** of a
   cluster's descriptors as its centre (DBoW2's ``FORB::meanValue``: a bit is set when at least half
   the descriptors have it set), iterated until the assignment no longer changes (or
   ``max_iterations``). A node with at most ``k`` descriptors gets one child per descriptor (DBoW2's
   trivial case); a child with one descriptor, or at level ``L``, is a leaf. The leaves are the words.
3. **Quantisation**: a descriptor descends the tree greedily, at each node to the child whose centre
   is nearest in Hamming distance (the first one on a tie), down to a leaf (DBoW2's ``transform``).
4. **Weights**: tf-idf. ``idf_w = ln(N / n_w)`` with ``N`` the training frames and ``n_w`` those with
   at least one descriptor quantised to word ``w`` (0 for a word no training frame reaches, as in
   DBoW2's ``setNodeWeights``). A frame's vector is ``count_w * idf_w``, L1-normalised (DBoW2's
   ``L1_NORM``; its ``tf = count / n_d`` factor vanishes in the normalisation).
5. **Score**: DBoW2's L1 score ``s(v, w) = 1 - 0.5 * | v/|v|_1 - w/|w|_1 |_1`` in [0, 1], which for
   non-negative L1-normalised vectors equals ``sum_i min(v_i, w_i)``: what DBoW2's ``L1Scoring``
   computes over the words the two vectors share, and what ``BagOfWords.similarity`` computes, from
   an inverted file of the database (``InvertedFile``, as DBoW2's database keeps one).

The vocabulary and the weights come from the training frames only (``fit``); query frames are only
quantised. ``describe`` returns the tf-idf vectors L2-normalised (the common interface of ``base.py``);
``similarity`` renormalises them to L1 and ranks by DBoW2's L1 score, not the cosine. DBoW2's own
database query stops there; the temporal-consistency and geometric checks of DLoopDetector are not part
of this baseline. Seeded: the same frames and config give the same vocabulary.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from vpr.baselines.base import as_frames, check_training_set, l2_normalise, rgb_of
from vpr.runtime.files import atomic_path, check_format, read_npz
from vpr.runtime.frame import Frame

BOW_FORMAT = "graphvpr-bow"
BOW_FORMAT_VERSION = 1
DESCRIPTOR_BYTES = 32  # ORB: 256 bits
#: Sparse storage of one word in a BoW vector: a uint32 word id and a float32 weight.
SPARSE_ENTRY_BYTES = 8
POPCOUNT = np.array([bin(i).count("1") for i in range(256)], np.uint8)
_CHUNK = 1 << 16  # descriptors per block in the vectorised distance computations


@dataclass(frozen=True)
class BoWConfig:
    """Hyper-parameters of ``BagOfWords``. DBoW2's published ORB vocabularies use ``k=10, L=6`` on
    millions of descriptors; ``L=4`` (at most 10,000 words) suits the ~10^5-10^6 descriptors of one
    traversal."""

    n_features: int = 1000  # ORB features per frame, at most
    scale_factor: float = 1.2  # ORB pyramid scale
    n_levels: int = 8  # ORB pyramid levels
    fast_threshold: int = 20  # ORB's FAST threshold
    branching: int = 10  # k
    depth: int = 4  # L
    max_iterations: int = 20  # per k-majority clustering (DBoW2 iterates until the assignment is stable)
    max_train_descriptors: int | None = None  # subsample the training descriptors (None: all, as DBoW2)
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("n_features", "n_levels", "max_iterations"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.branching < 2:
            raise ValueError(f"branching must be >= 2, got {self.branching}")
        if not 1 <= self.depth <= 8:
            raise ValueError(f"depth must be in 1..8, got {self.depth}")
        if self.scale_factor <= 1.0:
            raise ValueError(f"scale_factor must be > 1, got {self.scale_factor}")
        if self.max_train_descriptors is not None and self.max_train_descriptors < self.branching:
            raise ValueError(f"max_train_descriptors must be None or >= branching, got {self.max_train_descriptors}")


# ------------------------------------------------------------------------------------------ Hamming


def xor_popcount(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Hamming distances of broadcastable packed-bit uint8 arrays ``(..., B)``: ``(...)`` int32."""
    x, y = np.asarray(x), np.asarray(y)
    if x.dtype != np.uint8 or y.dtype != np.uint8:
        raise ValueError(f"binary descriptors are uint8 bytes, got {x.dtype} and {y.dtype}")
    if x.shape[-1] != y.shape[-1]:
        raise ValueError(f"descriptors of {x.shape[-1]} and {y.shape[-1]} bytes cannot be compared")
    width = x.shape[-1]
    if width % 8 == 0 and hasattr(np, "bitwise_count"):  # numpy >= 2.0: popcount on 64-bit words
        z = np.bitwise_xor(np.ascontiguousarray(x).view(np.uint64), np.ascontiguousarray(y).view(np.uint64))
        return np.bitwise_count(z).sum(-1, dtype=np.int32)
    return POPCOUNT[np.bitwise_xor(x, y)].sum(-1, dtype=np.int32)


def hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``[n, m]`` int32 Hamming distances between the rows of ``a (n, B)`` and ``b (m, B)`` (uint8)."""
    a, b = np.asarray(a), np.asarray(b)
    if a.ndim != 2 or b.ndim != 2:
        raise ValueError(f"need two (N, B) arrays of packed bits, got {a.shape} and {b.shape}")
    out = np.empty((len(a), len(b)), np.int32)
    step = max(1, _CHUNK // max(1, len(b)))
    for s in range(0, len(a), step):
        out[s : s + step] = xor_popcount(a[s : s + step, None, :], b[None, :, :])
    return out


def bit_majority(desc: np.ndarray) -> np.ndarray:
    """The bitwise majority of packed-bit rows ``(n, B)``: a bit is set where at least half the rows
    set it (DBoW2's ``FORB::meanValue``)."""
    desc = np.asarray(desc, np.uint8)
    if desc.ndim != 2 or len(desc) == 0:
        raise ValueError(f"need a non-empty (n, B) array of packed bits, got {desc.shape}")
    counts = np.unpackbits(desc, axis=1).sum(0, dtype=np.int64)
    return np.packbits(2 * counts >= len(desc))


# ------------------------------------------------------------------------------------------ clustering


def kmeanspp_seeds(desc: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of up to ``k`` distinct seeds by k-means++ (Arthur & Vassilvitskii 2007) in Hamming
    space: the first uniformly, each next with probability proportional to its squared distance to the
    nearest seed so far. Fewer than ``k`` when the rows hold fewer distinct descriptors."""
    n = len(desc)
    seeds = [int(rng.integers(n))]
    nearest = hamming(desc, desc[seeds]).min(1).astype(np.float64)
    while len(seeds) < k:
        w = nearest**2
        total = w.sum()
        if total == 0:
            break
        i = int(rng.choice(n, p=w / total))
        seeds.append(i)
        nearest = np.minimum(nearest, hamming(desc, desc[i : i + 1])[:, 0])
    return np.array(seeds, np.int64)


def kmajority(
    desc: np.ndarray, k: int, rng: np.random.Generator, max_iterations: int = 20
) -> tuple[np.ndarray, np.ndarray]:
    """k-means in Hamming space with bitwise-majority centres: ``(centres (c, B), assignment (n,))``
    with ``c <= k`` non-empty clusters. Each centre is the majority of the rows assigned to it. At most
    ``k`` rows: one cluster per row (DBoW2's trivial case)."""
    n = len(desc)
    if n <= k:
        return desc.copy(), np.arange(n)
    centres = desc[kmeanspp_seeds(desc, k, rng)]
    labels: np.ndarray | None = None
    for _ in range(max_iterations):
        new = hamming(desc, centres).argmin(1)
        if labels is not None and np.array_equal(new, labels):
            break
        labels = new
        order = np.argsort(labels, kind="stable")
        bounds = np.searchsorted(labels[order], np.arange(len(centres) + 1))
        for j in range(len(centres)):
            members = order[bounds[j] : bounds[j + 1]]
            if len(members):
                centres[j] = bit_majority(desc[members])
    assert labels is not None
    used = np.unique(labels)  # drop clusters left empty
    remap = np.full(len(centres), -1, np.int64)
    remap[used] = np.arange(len(used))
    return centres[used], remap[labels]


@dataclass(frozen=True)
class VocabularyTree:
    """The words' tree. Node 0 is the root (no centre); ``children[i]`` lists node ``i``'s children
    (``-1`` padding), ``word[i]`` is the word id of leaf ``i`` (``-1`` for an inner node)."""

    centres: np.ndarray  # (nodes, B) uint8
    children: np.ndarray  # (nodes, k) int32
    word: np.ndarray  # (nodes,) int32
    depth: int

    @property
    def num_words(self) -> int:
        return int((self.word >= 0).sum())

    @property
    def num_nodes(self) -> int:
        return len(self.word)

    def quantise(self, desc: np.ndarray) -> np.ndarray:
        """Word ids ``(n,)`` of descriptors ``(n, B)`` by greedy descent: at each node the child whose
        centre is nearest in Hamming distance, the first one on a tie."""
        desc = np.asarray(desc)
        if desc.ndim != 2 or desc.dtype != np.uint8 or desc.shape[1] != self.centres.shape[1]:
            raise ValueError(f"need (n, {self.centres.shape[1]}) uint8 descriptors, got {desc.shape} of {desc.dtype}")
        node = np.zeros(len(desc), np.int64)
        has_children = self.children[:, 0] >= 0
        for _ in range(self.depth):
            inner = np.flatnonzero(has_children[node])
            if len(inner) == 0:
                break
            for s in range(0, len(inner), _CHUNK):
                rows = inner[s : s + _CHUNK]
                ch = self.children[node[rows]]  # (m, k)
                d = xor_popcount(desc[rows, None, :], self.centres[ch])
                d[ch < 0] = np.iinfo(np.int32).max
                node[rows] = ch[np.arange(len(rows)), d.argmin(1)]
        assert not has_children[node].any()
        return self.word[node].astype(np.int64)


def build_tree(
    desc: np.ndarray, branching: int, depth: int, rng: np.random.Generator, max_iterations: int = 20, progress=False
) -> VocabularyTree:
    """The vocabulary tree of ``desc`` (DBoW2's hierarchical k-means; see the module docstring)."""
    desc = np.asarray(desc)
    if desc.ndim != 2 or desc.dtype != np.uint8 or len(desc) == 0:
        raise ValueError(f"need a non-empty (n, B) uint8 array of descriptors, got {desc.shape} of {desc.dtype}")
    centres: list[np.ndarray] = [np.zeros(desc.shape[1], np.uint8)]
    children: list[list[int]] = [[]]
    stack: list[tuple[int, np.ndarray, int]] = [(0, np.arange(len(desc)), 0)]
    bar = tqdm(total=len(desc) * depth, desc="vocabulary", unit="desc", disable=not progress, unit_scale=True)
    while stack:
        node, members, level = stack.pop()
        c, assign = kmajority(desc[members], branching, rng, max_iterations)
        bar.update(len(members))
        order = np.argsort(assign, kind="stable")
        bounds = np.searchsorted(assign[order], np.arange(len(c) + 1))
        for j in range(len(c)):
            child = len(centres)
            centres.append(c[j])
            children.append([])
            children[node].append(child)
            sub = members[order[bounds[j] : bounds[j + 1]]]
            if level + 1 < depth and len(sub) > 1:
                stack.append((child, sub, level + 1))
            else:
                bar.update(len(sub) * (depth - level - 1))
    bar.close()
    n = len(centres)
    kids = np.full((n, branching), -1, np.int32)
    for i, ch in enumerate(children):
        kids[i, : len(ch)] = ch
    word = np.full(n, -1, np.int32)
    leaves = np.flatnonzero(kids[:, 0] < 0)
    word[leaves] = np.arange(len(leaves))
    return VocabularyTree(np.stack(centres), kids, word, depth)


# ------------------------------------------------------------------------------------------ scoring


def tfidf_vectors(words: Sequence[np.ndarray], idf: np.ndarray) -> np.ndarray:
    """``[N, W]`` float32 L1-normalised tf-idf vectors of each frame's word ids (zero for none)."""
    out = np.zeros((len(words), len(idf)), np.float32)
    for i, w in enumerate(words):
        if len(w):
            out[i] = np.bincount(w, minlength=len(idf)) * idf
    s = out.sum(1, keepdims=True)
    return np.divide(out, s, out=np.zeros_like(out), where=s > 0)


def inverse_document_frequency(words: Sequence[np.ndarray], num_words: int) -> np.ndarray:
    """``ln(N / n_w)`` over ``N`` frames' word ids; 0 for a word no frame has (DBoW2's convention)."""
    n_w = np.zeros(num_words, np.int64)
    for w in words:
        n_w[np.unique(w)] += 1
    idf = np.zeros(num_words, np.float64)
    seen = n_w > 0
    idf[seen] = np.log(len(words) / n_w[seen])
    return idf


def dbow_l1_score(v: np.ndarray, w: np.ndarray) -> float:
    """DBoW2's L1 score of two non-negative BoW vectors: ``1 - 0.5 * |v/|v|_1 - w/|w|_1|_1``; 0 when
    either is empty (DBoW2 scores over shared words only)."""
    v, w = np.asarray(v, np.float64), np.asarray(w, np.float64)
    if v.sum() == 0 or w.sum() == 0:
        return 0.0
    return float(1.0 - 0.5 * np.abs(v / v.sum() - w / w.sum()).sum())


class InvertedFile:
    """DBoW2's database index of BoW vectors: for each word, the database rows that have it and their
    L1-normalised weights. ``scores(query)`` is the L1 score of each query against every row, summing
    ``min(q_w, d_w)`` over the postings of the query's words only."""

    def __init__(self, db: np.ndarray) -> None:
        v = _l1_rows(db, "database")
        rows, words = np.nonzero(v)
        order = np.argsort(words, kind="stable")
        self.num_rows, self.num_words = v.shape
        self.ptr = np.searchsorted(words[order], np.arange(self.num_words + 1))
        self.rows = rows[order].astype(np.int64)
        self.weights = v[rows, words][order]

    def __len__(self) -> int:
        return self.num_rows

    def scores(self, query: np.ndarray) -> np.ndarray:
        q = _l1_rows(query, "query")
        if q.shape[1] != self.num_words:
            raise ValueError(f"query vectors over {q.shape[1]} words, the database's over {self.num_words}")
        out = np.zeros((len(q), self.num_rows), np.float32)
        for i, row in enumerate(q):
            nz = np.flatnonzero(row)
            counts = self.ptr[nz + 1] - self.ptr[nz]
            total = int(counts.sum())
            if total == 0:
                continue
            # the postings of the query's words, concatenated
            offsets = np.repeat(self.ptr[nz] - np.cumsum(counts) + counts, counts) + np.arange(total)
            w = np.minimum(self.weights[offsets], np.repeat(row[nz], counts))
            out[i] = np.bincount(self.rows[offsets], weights=w, minlength=self.num_rows)
        return out


def _l1_rows(x: np.ndarray, what: str) -> np.ndarray:
    x = np.asarray(x, np.float32)
    if x.ndim != 2:
        raise ValueError(f"{what} BoW vectors must be (N, W), got {x.shape}")
    if (x < 0).any():
        raise ValueError(f"{what} BoW vectors must be non-negative")
    s = x.sum(1, keepdims=True)
    return np.divide(x, s, out=np.zeros_like(x), where=s > 0)


def l1_similarity(query: np.ndarray, db: np.ndarray) -> np.ndarray:
    """``[Q, N]`` DBoW2 L1 scores of non-negative rows (any scale: each is L1-normalised first), through
    an ``InvertedFile`` of the database."""
    if query.ndim != 2 or db.ndim != 2 or query.shape[1] != db.shape[1]:
        raise ValueError(f"query {query.shape} and database {db.shape} must be (N, W) with the same W")
    return InvertedFile(db).scores(query)


# ------------------------------------------------------------------------------------------ the method


class BagOfWords:
    """DBoW2-style place recognition (module docstring). ``fit`` builds the vocabulary and the idf
    weights from training frames; ``describe`` gives L2-normalised tf-idf vectors, ``bow_vectors`` the
    L1-normalised ones DBoW2 stores; ``similarity`` is DBoW2's L1 score."""

    name = "dbow"
    metric = "dbow-l1"

    def __init__(self, config: BoWConfig | None = None) -> None:
        self.config = config or BoWConfig()
        c = self.config
        self._orb = cv2.ORB_create(
            nfeatures=c.n_features, scaleFactor=c.scale_factor, nlevels=c.n_levels, fastThreshold=c.fast_threshold
        )
        self.tree: VocabularyTree | None = None
        self.idf: np.ndarray | None = None
        self.train_info: dict = {}

    @property
    def fitted(self) -> bool:
        return self.tree is not None

    @property
    def dim(self) -> int:
        return self._tree().num_words

    def _tree(self) -> VocabularyTree:
        if self.tree is None or self.idf is None:
            raise ValueError("the bag of words is not fitted: call fit(frames, places) or BagOfWords.load(path)")
        return self.tree

    def features(self, frame: Frame) -> np.ndarray:
        """The frame's ORB descriptors ``(n, 32)`` uint8 (``n`` may be 0)."""
        grey = cv2.cvtColor(rgb_of(frame), cv2.COLOR_RGB2GRAY)
        _, desc = self._orb.detectAndCompute(grey, None)
        return np.zeros((0, DESCRIPTOR_BYTES), np.uint8) if desc is None else desc

    def fit(self, frames: Sequence[Frame], places: Sequence[int], progress: bool = False) -> BagOfWords:
        """Vocabulary and idf weights from the training frames (place ids are only checked: DBoW2 is
        unsupervised)."""
        frames = as_frames(frames)
        check_training_set(frames, places)
        c = self.config
        rng = np.random.default_rng(c.seed)
        per_frame = [self.features(f) for f in tqdm(frames, desc="ORB (train)", unit="frame", disable=not progress)]
        desc = np.concatenate(per_frame)
        if len(desc) < c.branching:
            raise ValueError(
                f"the {len(frames)} training frames give {len(desc)} ORB descriptors, fewer than the branching "
                f"factor {c.branching}; use more or richer frames"
            )
        sample = desc
        if c.max_train_descriptors is not None and len(desc) > c.max_train_descriptors:
            sample = desc[np.sort(rng.choice(len(desc), c.max_train_descriptors, replace=False))]
        self.tree = build_tree(sample, c.branching, c.depth, rng, c.max_iterations, progress)
        words = [self.tree.quantise(d) for d in per_frame]
        self.idf = inverse_document_frequency(words, self.tree.num_words)
        self.train_info = {
            "frames": len(frames),
            "descriptors": len(desc),
            "descriptors_clustered": len(sample),
            "words": self.tree.num_words,
            "nodes": self.tree.num_nodes,
        }
        return self

    def words(self, frame: Frame) -> np.ndarray:
        """The word ids of the frame's ORB descriptors."""
        return self._tree().quantise(self.features(frame))

    def bow_vectors(self, frames: Sequence[Frame]) -> np.ndarray:
        """``[N, W]`` L1-normalised tf-idf vectors (DBoW2's ``BowVector``, dense)."""
        self._tree()
        assert self.idf is not None
        return tfidf_vectors([self.words(f) for f in as_frames(frames)], self.idf)

    def describe(self, frames: Sequence[Frame]) -> np.ndarray:
        """``[N, W]`` float32 tf-idf vectors of unit L2 norm (zero for a frame without words)."""
        return l2_normalise(self.bow_vectors(frames))

    def similarity(self, query: np.ndarray, db: np.ndarray) -> np.ndarray:
        """DBoW2's L1 score (``l1_similarity``) of ``describe`` outputs."""
        return l1_similarity(query, db)

    def index(self, db: np.ndarray) -> InvertedFile:
        """An inverted file of database ``describe`` outputs."""
        return InvertedFile(db)

    def descriptor_bytes(self, descriptors: np.ndarray) -> float:
        """Mean sparse size: non-zero words per vector times (uint32 id + float32 weight)."""
        return float(np.count_nonzero(descriptors, axis=1).mean() * SPARSE_ENTRY_BYTES) if len(descriptors) else 0.0

    # -------------------------------------------------------------------------------------- files
    def save(self, path: str | Path) -> Path:
        """The vocabulary, idf weights and config as one ``.npz``."""
        tree = self._tree()
        path = Path(path)
        meta = {
            "format": BOW_FORMAT,
            "format_version": BOW_FORMAT_VERSION,
            "config": asdict(self.config),
            "depth": tree.depth,
            "train_info": self.train_info,
        }
        with atomic_path(path) as tmp, tmp.open("wb") as f:
            np.savez(
                f, centres=tree.centres, children=tree.children, word=tree.word, idf=self.idf, meta=json.dumps(meta)
            )
        return path

    @classmethod
    def load(cls, path: str | Path) -> BagOfWords:
        path = Path(path)
        arrays = read_npz(path, "bag-of-words file", " (BagOfWords.save writes them)")
        try:
            meta = json.loads(str(arrays["meta"]))
            missing = {"centres", "children", "word", "idf"} - set(arrays)
        except (KeyError, ValueError) as exc:
            raise ValueError(f"{path} is not a bag-of-words file from BagOfWords.save: {exc}") from exc
        if missing:
            raise ValueError(f"{path} is not a bag-of-words file from BagOfWords.save: no {', '.join(sorted(missing))}")
        check_format(meta, path, BOW_FORMAT, BOW_FORMAT_VERSION, "a bag-of-words file from BagOfWords.save")
        bow = cls(BoWConfig(**meta["config"]))
        bow.tree = VocabularyTree(arrays["centres"], arrays["children"], arrays["word"], int(meta["depth"]))
        bow.idf = arrays["idf"]
        bow.train_info = meta.get("train_info", {})
        return bow
