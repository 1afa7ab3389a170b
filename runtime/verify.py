"""Geometric verification of place matches: does the candidate's scene have the query's 3-D structure?

Every node of a scene graph is a blob of one class with a 3-D centre in its camera's frame (x right,
y down, z forward; ``docs/graph-contract.md``). Two views of the same place see many of the same objects
(poles, signs, trees, cars, facades), so the blob centres of one view, moved by the one rigid motion
between the two cameras, land on the blob centres of the other. A wrong place has no such motion. The
verifier, for each of the top-k candidates of a query, all at once (numpy, vectorised over candidates
and hypotheses):

1. **Putative correspondences**: pairs of a query blob and a candidate blob of the same class, both with
   depth, whose pixel areas differ by at most ``max_area_ratio`` and (4-DoF) whose heights differ by at
   most ``max_height_diff_m``. Each pair gets a weight ``1 / sqrt(n_q n_c)`` (``n_q``: how many candidate
   blobs the query blob could match, ``n_c`` likewise): a blob of a rare class counts for more than one of
   a row of lamp posts (the distinctiveness weighting of bag-of-words verification).
2. **Hypotheses** from random minimal sets (seeded: the same input gives the same answer): two
   correspondences for the 4-DoF motion, three for 6-DoF (Kabsch). Minimal sets whose pairwise distances
   disagree by more than the inlier bound are discarded before scoring.
3. **Scoring**: a correspondence is an inlier when the moved query centre lies within ``inlier_m +
   inlier_rel * Z`` of the candidate centre (the bound grows with depth, as a blob centre's error does:
   depth noise grows with Z^2 and the visible part of a large object changes with the viewpoint). The
   hypothesis with the largest inlier weight wins, each inlier counting ``1 - r^2 / bound^2`` (MSAC,
   ``score="msac"``; ``"count"``: 1), so that of two motions with as many inliers the closer one wins.
4. **Refinement**: weighted least squares (closed form for both models) on the inliers thinned to
   one-to-one pairs (each query blob keeps its closest candidate blob, then each candidate blob its
   closest query blob), then the inliers are found again, ``refine_iterations`` times.
5. **Decision**: at least ``min_inliers`` one-to-one pairs agree, and their query blobs' spread (the
   second largest standard deviation along a principal axis; for 4-DoF, of their horizontal positions)
   is at least ``min_spread_m``, else ``verified`` is false with a reason (``REASONS``).

Its cost per query is measured by ``bench/verification.py`` (``bench/verification.md``).

**4-DoF or 6-DoF** (``VerifyConfig.dof``). A ground robot's or a car's camera is level, or its tilt is
known from an IMU: the camera's y axis is then the direction of gravity, and the motion between two views
is a rotation about y (yaw) and a 3-D translation. That model needs two correspondences instead of three,
so a random minimal set is all inliers far more often when few blobs agree (with 30% inliers: 9% of pairs
against 2.7% of triples), and it cannot fit a spurious tilt to noisy centres. ``dof=4`` is the default;
use ``dof=6`` for cameras of unknown tilt (a hand-held or a UAV camera).

The pose: ``T`` (4x4) maps query-camera coordinates to candidate-camera coordinates, ``p_c = R p_q + t``:
it is the query camera's pose in the candidate's camera frame. With the candidate's camera-to-world pose
``W``, the query camera's world pose is ``W @ T``.

Imports numpy only.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from vpr.runtime.classes import CLASS_IDS

#: Why a candidate was not verified (``Verification.reason``).
REASONS = {
    "unverifiable": "the database entry keeps no scene structure (a database of format version 1)",
    "too_few_blobs": "fewer blobs with depth than a fit needs",
    "no_correspondences": "no blob of the query has a counterpart of the same class in the candidate",
    "too_few_inliers": "too few blobs agree with one rigid motion",
    "degenerate": "the agreeing blobs lie too close together (or on a line) to fix a pose",
    "unchecked": "further down the list than the candidates verified for this query",
}
DOFS = (4, 6)
SCORES = ("msac", "count")
_DRAW_FACTOR = 4  # minimal sets drawn per scored hypothesis (most fail the distance test)
# Blob classes that are too large or too shapeless for their centre to be a landmark: the centre of the
# road, the sidewalk or the lane markings moves with whatever part of them is in view.
_DEFAULT_EXCLUDE = tuple(CLASS_IDS[n] for n in ("road", "sidewalk", "lane_marking", "terrain"))


@dataclass(frozen=True)
class VerifyConfig:
    """How candidates are verified (module docstring). Distances in metres. The defaults were chosen on the
    ``small`` worlds of seeds 31 and 32 (``docs/verification.md``); ``VERIFY_PRESETS`` names the two
    motion models."""

    dof: int = 4
    hypotheses: int = 40  # scored minimal sets per candidate
    max_correspondences: int = 96  # per candidate, the most distinctive first
    inlier_m: float = 0.75
    inlier_rel: float = 0.06  # of the candidate blob's depth
    max_area_ratio: float = 6.0
    score: str = "msac"
    similarity_weight: float = 1.0  # re-ranking key: support + similarity_weight * similarity
    max_height_diff_m: float = 2.0  # 4-DoF only: the camera's y axis is vertical
    max_depth_m: float = 60.0
    exclude_labels: tuple[int, ...] = _DEFAULT_EXCLUDE
    min_inliers: int = 6
    min_spread_m: float = 1.0
    refine_iterations: int = 2
    seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "exclude_labels", tuple(int(c) for c in self.exclude_labels))
        if not all(0 <= c < 256 for c in self.exclude_labels):
            raise ValueError(f"exclude_labels must be class ids 0..255, got {list(self.exclude_labels)}")
        if self.dof not in DOFS:
            raise ValueError(f"dof must be one of {DOFS} (4: gravity known, 6: unknown tilt), got {self.dof}")
        for name in ("hypotheses", "max_correspondences", "min_inliers"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        for name in ("inlier_m", "max_area_ratio", "max_height_diff_m", "max_depth_m"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"{name} must be a positive number, got {v}")
        if self.score not in SCORES:
            raise ValueError(f"unknown score {self.score!r}; valid: {', '.join(SCORES)}")
        if self.inlier_rel < 0 or self.min_spread_m < 0 or self.refine_iterations < 0:
            raise ValueError("inlier_rel, min_spread_m and refine_iterations must be non-negative")

    def rank_key(self, support: np.ndarray | float, similarity: np.ndarray | float) -> np.ndarray | float:
        """The re-ranking key of candidates: ``support + similarity_weight * similarity``."""
        return support + self.similarity_weight * similarity

    def to_json(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in self.__dict__.items()}

    @classmethod
    def from_json(cls, obj: dict) -> VerifyConfig:
        obj = dict(obj)
        if "exclude_labels" in obj:
            obj["exclude_labels"] = tuple(obj["exclude_labels"])
        return cls(**obj)


#: Named configurations: ``level`` for ground robots and cars (the default), ``free`` for cameras of
#: unknown tilt.
VERIFY_PRESETS: dict[str, VerifyConfig] = {"level": VerifyConfig(), "free": VerifyConfig(dof=6)}


@dataclass(frozen=True, eq=False)
class Structure:
    """What verification needs of one view: its blobs (nodes in graph order).

    Attributes:
        labels: (N,) uint8 class ids.
        xyz: (N, 3) float32 metres in the camera frame; NaN where the blob has no depth.
        areas: (N,) int32 pixel counts.
        boxes: (N, 4) int16 x, y, w, h in pixels.
        image_size: (width, height) of the frame.
    """

    labels: np.ndarray
    xyz: np.ndarray
    areas: np.ndarray
    boxes: np.ndarray
    image_size: tuple[int, int]
    _usable_cache: dict = field(default_factory=dict, init=False, repr=False)  # ``_usable``'s answers

    def __post_init__(self) -> None:
        n = len(self.labels)
        if self.xyz.shape != (n, 3) or self.areas.shape != (n,) or self.boxes.shape != (n, 4):
            raise ValueError(
                f"structure arrays disagree: labels {self.labels.shape}, xyz {self.xyz.shape}, "
                f"areas {self.areas.shape}, boxes {self.boxes.shape}"
            )

    @property
    def num_nodes(self) -> int:
        return len(self.labels)

    @classmethod
    def of_graph(cls, graph) -> Structure:
        """The structure of a ``SceneGraph``."""
        return cls(
            labels=np.asarray(graph.labels, np.uint8),
            xyz=np.asarray(graph.xyz, np.float32),
            areas=np.asarray(graph.areas, np.int32),
            boxes=np.clip(graph.boxes, -32768, 32767).astype(np.int16),
            image_size=(int(graph.image_size[0]), int(graph.image_size[1])),
        )


@dataclass(frozen=True)
class Verification:
    """The geometric check of one candidate.

    Attributes:
        verified: at least ``min_inliers`` blobs agree with one rigid motion that is well determined.
        reason: a key of ``REASONS`` when not verified, else None.
        inliers: blob pairs, one to one, that agree with the fitted motion.
        correspondences: putative correspondences tried.
        support: the inliers' summed distinctiveness weight.
        rmse_m: root mean square residual of the inliers, metres (NaN without a fit).
        spread_m: the inliers' spread (module docstring), metres.
        relative_pose: (4, 4) query camera in the candidate's camera frame, or None without a fit.
        pairs: (I, 2) int indices (query node, candidate node) of the inliers, one to one: each blob
            of either side in one pair at most.
        outlier_pairs: (O, 2) the other putative correspondences (for drawing).
    """

    verified: bool
    reason: str | None
    inliers: int
    correspondences: int
    support: float
    rmse_m: float
    spread_m: float
    relative_pose: np.ndarray | None
    pairs: np.ndarray = field(repr=False)
    outlier_pairs: np.ndarray = field(repr=False)

    def to_json(self) -> dict:
        return {
            "verified": self.verified,
            "reason": self.reason,
            "inliers": self.inliers,
            "correspondences": self.correspondences,
            "support": self.support,
            "rmse_m": None if math.isnan(self.rmse_m) else self.rmse_m,
            "relative_pose": None if self.relative_pose is None else self.relative_pose.tolist(),
        }


def unverifiable() -> Verification:
    """The verification of a candidate without structure."""
    return _failed("unverifiable", 0)


def unchecked() -> Verification:
    """The verification of a candidate that was not verified (beyond those the query looked at)."""
    return _failed("unchecked", 0)


def _failed(reason: str, correspondences: int) -> Verification:
    empty = np.zeros((0, 2), np.int64)
    return Verification(False, reason, 0, correspondences, 0.0, math.nan, 0.0, None, empty, empty)


def _usable(s: Structure, cfg: VerifyConfig) -> np.ndarray:
    """Indices of the blobs that can take part: with depth within range, not of an excluded class. Kept on
    the structure per (depth range, excluded classes): a database entry is a candidate again and again."""
    key = (cfg.max_depth_m, cfg.exclude_labels)
    idx = s._usable_cache.get(key)
    if idx is None:
        z = s.xyz[:, 2]
        ok = (z > 0) & (z <= cfg.max_depth_m) & np.isfinite(s.xyz[:, 0]) & np.isfinite(s.xyz[:, 1])
        idx = np.flatnonzero(ok & ~_excluded(cfg.exclude_labels)[s.labels])
        idx.flags.writeable = False
        if len(s._usable_cache) < 4:  # one configuration in practice; a few at most
            s._usable_cache[key] = idx
    return idx


@functools.lru_cache(maxsize=16)
def _excluded(labels: tuple[int, ...]) -> np.ndarray:
    """A lookup table over uint8 class ids: True for ``labels``."""
    table = np.zeros(256, bool)
    table[list(labels)] = True
    table.flags.writeable = False
    return table


@functools.lru_cache(maxsize=16)
def _uniforms(shape: tuple[int, ...], seed: int) -> np.ndarray:
    """Seeded uniform numbers in [0, 1) of ``shape``, made once (a generator costs more than a query's fit)."""
    u = np.random.default_rng(seed).random(shape)
    u.flags.writeable = False
    return u


def verify(
    query: Structure, candidates: list[Structure | None], config: VerifyConfig | None = None
) -> list[Verification]:
    """Verify each candidate against the query (module docstring); one ``Verification`` per candidate,
    in order (a None candidate is ``unverifiable``). Never raises on degenerate or empty scenes."""
    cfg = config or VerifyConfig()
    out: list[Verification | None] = [None] * len(candidates)
    min_set = 2 if cfg.dof == 4 else 3
    qi_all = _usable(query, cfg)
    todo = []
    for c, s in enumerate(candidates):
        if s is None:
            out[c] = unverifiable()
        elif len(qi_all) < min_set:
            out[c] = _failed("too_few_blobs", 0)
        else:
            ci = _usable(s, cfg)
            if len(ci) < min_set:
                out[c] = _failed("too_few_blobs", 0)
            else:
                todo.append((c, ci))
    if todo:
        done = _verify_batch(query, qi_all, [(candidates[c], ci) for c, ci in todo], cfg)
        for (c, _), v in zip(todo, done, strict=True):
            out[c] = v
    return out  # type: ignore[return-value]


# ---------------------------------------------------------------------------------------------- the batch


def _verify_batch(
    query: Structure, qi: np.ndarray, cands: list[tuple[Structure, np.ndarray]], cfg: VerifyConfig
) -> list[Verification]:
    k = len(cands)
    m = len(qi)
    nmax = max(len(ci) for _, ci in cands)
    q_xyz = query.xyz[qi].astype(np.float64)  # (m, 3)
    q_lab = query.labels[qi]
    q_area = query.areas[qi].astype(np.float64)
    # Candidates padded to nmax blobs.
    c_xyz = np.zeros((k, nmax, 3))
    c_lab = np.full((k, nmax), -1, np.int64)
    c_area = np.ones((k, nmax))
    c_node = np.zeros((k, nmax), np.int64)  # candidate row -> node index in its structure
    for j, (s, ci) in enumerate(cands):
        n = len(ci)
        c_xyz[j, :n] = s.xyz[ci]
        c_lab[j, :n] = s.labels[ci]
        c_area[j, :n] = s.areas[ci]
        c_node[j, :n] = ci

    # 1. putative correspondences: compat[k, m, nmax]
    compat = q_lab[None, :, None].astype(np.int64) == c_lab[:, None, :]
    compat &= np.abs(np.log(q_area[None, :, None] / c_area[:, None, :])) <= math.log(cfg.max_area_ratio)
    if cfg.dof == 4:
        compat &= np.abs(q_xyz[None, :, None, 1] - c_xyz[:, None, :, 1]) <= cfg.max_height_diff_m
    nq = compat.sum(axis=2, keepdims=True)
    nc = compat.sum(axis=1, keepdims=True)
    weight = np.where(compat, 1.0 / np.sqrt(np.maximum(nq * nc, 1)), 0.0)
    flat = weight.reshape(k, -1)
    mc = min(cfg.max_correspondences, flat.shape[1])
    # The mc heaviest pairs per candidate, heaviest first; ties by index (deterministic).
    order = np.argsort(-flat, axis=1, kind="stable")[:, :mc]
    sel = np.arange(k)
    rows = sel[:, None]  # indexes the first axis against (k, ...) index arrays
    w = flat[rows, order]  # (k, mc)
    valid = w > 0
    count = valid.sum(axis=1)  # (k,)
    a_idx, b_idx = np.divmod(order, nmax)  # query row (into qi), candidate row (into ci)
    qp = q_xyz[a_idx]  # (k, mc, 3)
    cp = c_xyz[rows, b_idx]  # (k, mc, 3)
    thr = cfg.inlier_m + cfg.inlier_rel * cp[..., 2]  # (k, mc)

    # 2. hypotheses from minimal sets drawn among each candidate's valid correspondences; sets whose
    # pairwise distances disagree are discarded, and the first ``hypotheses`` that pass are scored
    min_set = 2 if cfg.dof == 4 else 3
    h = cfg.hypotheses
    draws = _DRAW_FACTOR * h
    picks = (_uniforms((k, draws, min_set), cfg.seed) * np.maximum(count, 1)[:, None, None]).astype(np.int64)
    ok = np.repeat(count[:, None] >= min_set, draws, axis=1)
    kk = rows[:, :, None]
    pa_q, pa_c = a_idx[kk, picks], b_idx[kk, picks]  # (k, draws, s)
    sq, sc, st = qp[kk, picks], cp[kk, picks], thr[kk, picks]  # (k, draws, s, 3), ..., (k, draws, s)
    for x in range(min_set):
        for y in range(x + 1, min_set):
            ok &= (pa_q[..., x] != pa_q[..., y]) & (pa_c[..., x] != pa_c[..., y])  # distinct blobs on both sides
            # a rigid motion keeps distances (and, about y, height differences)
            dq = np.linalg.norm(sq[:, :, x] - sq[:, :, y], axis=-1)
            dc = np.linalg.norm(sc[:, :, x] - sc[:, :, y], axis=-1)
            ok &= np.abs(dq - dc) <= st[:, :, x] + st[:, :, y]
            if cfg.dof == 4:
                dyq = sq[:, :, x, 1] - sq[:, :, y, 1]
                ok &= np.abs(dyq - (sc[:, :, x, 1] - sc[:, :, y, 1])) <= st[:, :, x] + st[:, :, y]
    keep = np.argsort(~ok, axis=1, kind="stable")[:, :h]  # passing sets first, in draw order
    ok, sq, sc = ok[rows, keep], sq[rows, keep], sc[rows, keep]
    rot, trans = _fit(sq, sc, None, cfg.dof)  # (k, h, 3, 3), (k, h, 3)

    # 3. score every hypothesis on every correspondence
    thr2 = (thr * thr)[:, None]  # (k, 1, mc)
    r2 = _residual_sq_all(rot, trans, qp, cp)  # (k, h, mc)
    # each inlier's weight times its gain, summed per hypothesis; the gain is zero beyond the bound and the
    # weight zero for the padding, so only the sets that failed the distance test need masking
    score = np.where(ok, (_gain(r2, thr2, cfg) @ w[..., None])[..., 0], -1.0)
    best = np.argmax(score, axis=1)  # (k,)
    inlier = (r2[sel, best] <= thr2[:, 0]) & valid & ok[sel, best][:, None]  # (k, mc)
    r, t = rot[sel, best], trans[sel, best]

    # 4. refinement on the inliers, thinned to one-to-one pairs (a blob near two of the same class must
    # not pull the fit twice)
    res2 = _residual_sq(r, t, qp, cp, cfg.dof)
    for _ in range(cfg.refine_iterations):
        pairs = _one_to_one(inlier, res2, a_idx, b_idx, m, nmax)
        enough = pairs.sum(axis=1) >= min_set
        if not enough.any():
            break
        rr, tt = _fit(qp, cp, w * pairs, cfg.dof)
        r = np.where(enough[:, None, None], rr, r)
        t = np.where(enough[:, None], tt, t)
        res2 = _residual_sq(r, t, qp, cp, cfg.dof)
        inlier = np.where(enough[:, None], (res2 <= thr * thr) & valid, inlier)

    # 5. the decision, for all candidates at once
    fitted = inlier.sum(axis=1) >= min_set
    inlier = _one_to_one(inlier, res2, a_idx, b_idx, m, nmax)
    q_used = np.zeros((k, m), bool)
    q_used[np.nonzero(inlier)[0], a_idx[inlier]] = True
    n_inl = inlier.sum(axis=1)
    support = (w * inlier * _gain(res2, thr * thr, cfg)).sum(axis=1)
    rmse = np.sqrt((res2 * inlier).sum(axis=1) / np.maximum(n_inl, 1))
    spread = _spread(q_used, q_xyz, cfg.dof)
    reason = np.where(n_inl < cfg.min_inliers, "too_few_inliers", np.where(spread < cfg.min_spread_m, "degenerate", ""))
    pairs_all = np.stack([qi[a_idx], c_node[rows, b_idx]], axis=2)  # (k, mc, 2) node indices
    poses = np.zeros((k, 4, 4))
    poses[:, :3, :3], poses[:, :3, 3], poses[:, 3, 3] = r, t, 1.0
    results = []
    for j in range(k):
        nvalid = int(count[j])
        if nvalid == 0:
            results.append(_failed("no_correspondences", 0))
            continue
        inl_j = inlier[j, :nvalid]
        pairs = pairs_all[j, :nvalid]
        pose = poses[j] if fitted[j] else None
        why = str(reason[j]) or None
        results.append(
            Verification(
                verified=why is None,
                reason=why,
                inliers=int(n_inl[j]),
                correspondences=nvalid,
                support=float(support[j]),
                rmse_m=float(rmse[j]) if n_inl[j] else math.nan,
                spread_m=float(spread[j]),
                relative_pose=pose,
                pairs=pairs[inl_j],
                outlier_pairs=pairs[~inl_j],
            )
        )
    return results


def _one_to_one(
    inlier: np.ndarray, res2: np.ndarray, a_idx: np.ndarray, b_idx: np.ndarray, m: int, nmax: int
) -> np.ndarray:
    """The inliers (k, mc) thinned to one-to-one pairs: each query blob keeps its closest candidate blob,
    then each candidate blob its closest query blob among those (greedy, by residual)."""
    kk, jj = np.nonzero(inlier)
    order = np.lexsort((res2[kk, jj], kk))
    kk, jj = kk[order], jj[order]
    _, first = np.unique(kk * m + a_idx[kk, jj], return_index=True)
    kept = np.sort(first)  # back in (candidate, residual) order
    _, second = np.unique(kk[kept] * nmax + b_idx[kk[kept], jj[kept]], return_index=True)
    out = np.zeros_like(inlier)
    out[kk[kept[second]], jj[kept[second]]] = True
    return out


def _residual_sq(rot: np.ndarray, trans: np.ndarray, q: np.ndarray, c: np.ndarray, dof: int) -> np.ndarray:
    """``|R q + t - c|^2`` for batches: R (..., 3, 3), t (..., 3), q and c (..., n, 3) broadcasting
    against them; (..., n). Written out per coordinate (numpy's einsum and matmul are slow on 3x3
    blocks); for 4-DoF the zeros and the one of a rotation about y are skipped."""
    if dof == 4:
        cs, sn = rot[..., 0, 0, None], rot[..., 0, 2, None]
        qx, qz = q[..., 0], q[..., 2]
        dx = cs * qx + sn * qz + (trans[..., 0, None] - c[..., 0])
        dy = q[..., 1] + (trans[..., 1, None] - c[..., 1])
        dz = cs * qz - sn * qx + (trans[..., 2, None] - c[..., 2])
        return dx * dx + dy * dy + dz * dz
    out = None
    for i in range(3):
        d = (
            rot[..., i, 0, None] * q[..., 0]
            + rot[..., i, 1, None] * q[..., 1]
            + rot[..., i, 2, None] * q[..., 2]
            + (trans[..., i, None] - c[..., i])
        )
        out = d * d if out is None else out + d * d
    return out


def _residual_sq_all(rot: np.ndarray, trans: np.ndarray, q: np.ndarray, c: np.ndarray) -> np.ndarray:
    """``|R_h q_n + t_h - c_n|^2`` of every hypothesis h against every correspondence n, per candidate:
    R (k, h, 3, 3), t (k, h, 3), q and c (k, n, 3); (k, h, n). The square expanded, ``|q|^2 + |c|^2 + |t|^2
    + 2 (R^T t).q - 2 t.c - 2 c^T R q``, is one matrix product of per-hypothesis and per-correspondence
    terms (17 each), far fewer array passes than moving every point by every hypothesis; the cancellation
    costs ~1e-12 m^2 at street distances (float64), and the result is clipped at zero."""
    k, n = q.shape[:2]
    f = np.empty((k, n, 17))
    f[..., 0] = (q * q).sum(axis=-1) + (c * c).sum(axis=-1)
    f[..., 1] = 1.0
    f[..., 2:5] = q
    f[..., 5:8] = c
    f[..., 8:] = (c[..., :, None] * q[..., None, :]).reshape(k, n, 9)
    g = np.empty((*trans.shape[:-1], 17))
    g[..., 0] = 1.0
    g[..., 1] = (trans * trans).sum(axis=-1)
    g[..., 2:5] = 2.0 * (rot * trans[..., :, None]).sum(axis=-2)
    g[..., 5:8] = -2.0 * trans
    g[..., 8:] = -2.0 * rot.reshape(*rot.shape[:-2], 9)
    return np.maximum(g @ np.swapaxes(f, -1, -2), 0.0)


def _gain(r2: np.ndarray, thr2: np.ndarray, cfg: VerifyConfig) -> np.ndarray:
    """What a correspondence (squared residual ``r2``, squared bound ``thr2``) adds to a hypothesis' score,
    zero beyond the bound: 1 within it (``score="count"``, RANSAC), or ``1 - r2 / thr2`` (``"msac"``),
    which prefers the motion that aligns its inliers closely."""
    if cfg.score == "count":
        return (r2 <= thr2).astype(np.float64)
    return np.clip(1.0 - r2 / thr2, 0.0, 1.0)


def _spread(used: np.ndarray, pts: np.ndarray, dof: int) -> np.ndarray:
    """For each candidate, the spread of the query blobs ``used`` (k, m) among ``pts`` (m, 3): the second
    largest standard deviation along a principal axis, metres (4-DoF: of their x, z; 6-DoF: in 3-D).
    Zero for fewer than two blobs: collinear or coincident blobs do not fix a pose."""
    p = pts[:, [0, 2]] if dof == 4 else pts
    n = used.sum(axis=1)
    wn = used / np.maximum(n, 1)[:, None]
    mean = wn @ p
    cov = np.einsum("km,kmi,kmj->kij", wn, p[None] - mean[:, None], p[None] - mean[:, None])
    ev = np.linalg.eigvalsh(cov)  # ascending
    out = np.sqrt(np.maximum(ev[:, -2], 0.0))
    return np.where(n >= 2, out, 0.0)


def _fit(q: np.ndarray, c: np.ndarray, w: np.ndarray | None, dof: int) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least-squares rigid motions ``c ~ R q + t`` for batches: ``q``, ``c`` (..., n, 3), weights
    (..., n) (None: equal). Returns R (..., 3, 3) and t (..., 3). A batch item with zero total weight gets
    the identity.
    4-DoF: R is a rotation about the y axis (closed form from the horizontal cross-covariance); 6-DoF:
    Kabsch/Umeyama with the reflection fix."""
    if w is None:
        w = np.ones(q.shape[:-1])
    ws = w.sum(axis=-1, keepdims=True)
    wn = w / np.where(ws > 0, ws, 1.0)
    cq = (wn[..., None, :] @ q)[..., 0, :]
    cc = (wn[..., None, :] @ c)[..., 0, :]
    q0 = q - cq[..., None, :]
    c0 = c - cc[..., None, :]
    if dof == 4:
        # Rotation about y by theta: x' = cos x + sin z, z' = -sin x + cos z. With complex numbers
        # u = z + i x, u' = e^{i theta} u, so theta is the angle of sum w conj(u_q) u_c.
        uq = q0[..., 2] + 1j * q0[..., 0]
        uc = c0[..., 2] + 1j * c0[..., 0]
        s = (wn * np.conj(uq) * uc).sum(axis=-1)
        theta = np.angle(s)
        cs, sn = np.cos(theta), np.sin(theta)
        rot = np.zeros((*theta.shape, 3, 3))
        rot[..., 0, 0] = cs
        rot[..., 0, 2] = sn
        rot[..., 1, 1] = 1.0
        rot[..., 2, 0] = -sn
        rot[..., 2, 2] = cs
    else:
        cov = np.einsum("...n,...ni,...nj->...ij", wn, c0, q0)
        u, _, vt = np.linalg.svd(cov)
        d = np.sign(np.linalg.det(u @ vt))
        d = np.where(d == 0, 1.0, d)
        fix = np.ones((*d.shape, 3))
        fix[..., 2] = d
        rot = (u * fix[..., None, :]) @ vt
    trans = cc - (rot @ cq[..., None])[..., 0]
    return rot, trans
