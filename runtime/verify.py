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
from vpr.runtime.rigid_fit import fit_rigid, residual_sq, residual_sq_all, spread_of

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
    """Steps 1 to 5 of the module docstring for the candidates ``cands`` (each with its usable blobs
    ``ci``), all at once; ``qi``: the query's usable blobs."""
    pc = _putative(query, qi, cands, cfg)
    ok, rot, trans = _hypotheses(pc, cfg)
    inlier, r, t = _best_hypothesis(pc, ok, rot, trans, cfg)
    inlier, r, t, res2 = _refine(pc, inlier, r, t, cfg)
    return _decide(pc, inlier, r, t, res2, cfg)


@dataclass(frozen=True)
class _Putative:
    """The putative correspondences of ``k`` candidates: per candidate the ``mc`` heaviest pairs, heaviest
    first, padded with zero weight."""

    qi: np.ndarray  # (m,) the query's usable blobs
    q_xyz: np.ndarray  # (m, 3) their centres
    c_node: np.ndarray  # (k, nmax) candidate row -> node index in its structure
    w: np.ndarray  # (k, mc) weights
    valid: np.ndarray  # (k, mc) w > 0
    count: np.ndarray  # (k,) valid pairs
    a_idx: np.ndarray  # (k, mc) query row (into qi)
    b_idx: np.ndarray  # (k, mc) candidate row (into ci)
    qp: np.ndarray  # (k, mc, 3) query centres
    cp: np.ndarray  # (k, mc, 3) candidate centres
    thr: np.ndarray  # (k, mc) the inlier bound

    @property
    def rows(self) -> np.ndarray:
        """(k, 1): indexes the first axis against (k, ...) index arrays."""
        return np.arange(len(self.w))[:, None]

    def one_to_one(self, inlier: np.ndarray, res2: np.ndarray) -> np.ndarray:
        return _one_to_one(inlier, res2, self.a_idx, self.b_idx, len(self.qi), self.c_node.shape[1])


def _putative(
    query: Structure, qi: np.ndarray, cands: list[tuple[Structure, np.ndarray]], cfg: VerifyConfig
) -> _Putative:
    """1. Putative correspondences (module docstring) and their distinctiveness weights."""
    k = len(cands)
    nmax = max(len(ci) for _, ci in cands)
    q_xyz = query.xyz[qi].astype(np.float64)  # (m, 3)
    q_lab = query.labels[qi]
    q_area = query.areas[qi].astype(np.float64)
    # Candidates padded to nmax blobs.
    c_xyz = np.zeros((k, nmax, 3))
    c_lab = np.full((k, nmax), -1, np.int64)
    c_area = np.ones((k, nmax))
    c_node = np.zeros((k, nmax), np.int64)
    for j, (s, ci) in enumerate(cands):
        n = len(ci)
        c_xyz[j, :n] = s.xyz[ci]
        c_lab[j, :n] = s.labels[ci]
        c_area[j, :n] = s.areas[ci]
        c_node[j, :n] = ci
    # compat[k, m, nmax]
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
    rows = np.arange(k)[:, None]
    w = flat[rows, order]  # (k, mc)
    a_idx, b_idx = np.divmod(order, nmax)
    cp = c_xyz[rows, b_idx]  # (k, mc, 3)
    return _Putative(
        qi=qi,
        q_xyz=q_xyz,
        c_node=c_node,
        w=w,
        valid=w > 0,
        count=(w > 0).sum(axis=1),
        a_idx=a_idx,
        b_idx=b_idx,
        qp=q_xyz[a_idx],
        cp=cp,
        thr=cfg.inlier_m + cfg.inlier_rel * cp[..., 2],
    )


def _hypotheses(pc: _Putative, cfg: VerifyConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """2. Hypotheses from minimal sets drawn among each candidate's valid correspondences; sets whose
    pairwise distances disagree are discarded, and the first ``hypotheses`` that pass are fitted.
    Returns which passed (k, h) and the motions (k, h, 3, 3), (k, h, 3)."""
    min_set = 2 if cfg.dof == 4 else 3
    k = len(pc.w)
    h = cfg.hypotheses
    draws = _DRAW_FACTOR * h
    picks = (_uniforms((k, draws, min_set), cfg.seed) * np.maximum(pc.count, 1)[:, None, None]).astype(np.int64)
    ok = np.repeat(pc.count[:, None] >= min_set, draws, axis=1)
    rows = pc.rows
    kk = rows[:, :, None]
    pa_q, pa_c = pc.a_idx[kk, picks], pc.b_idx[kk, picks]  # (k, draws, s)
    sq, sc, st = pc.qp[kk, picks], pc.cp[kk, picks], pc.thr[kk, picks]  # (k, draws, s, 3), ..., (k, draws, s)
    for x in range(min_set):
        for y in range(x + 1, min_set):
            ok &= (pa_q[..., x] != pa_q[..., y]) & (pa_c[..., x] != pa_c[..., y])  # distinct blobs on both sides
            ok &= _keeps_distances(sq[:, :, x], sq[:, :, y], sc[:, :, x], sc[:, :, y], st[:, :, x] + st[:, :, y], cfg)
    keep = np.argsort(~ok, axis=1, kind="stable")[:, :h]  # passing sets first, in draw order
    ok, sq, sc = ok[rows, keep], sq[rows, keep], sc[rows, keep]
    rot, trans = fit_rigid(sq, sc, None, cfg.dof)
    return ok, rot, trans


def _keeps_distances(
    qx: np.ndarray, qy: np.ndarray, cx: np.ndarray, cy: np.ndarray, bound: np.ndarray, cfg: VerifyConfig
) -> np.ndarray:
    """Whether a rigid motion can move the query points ``qx``, ``qy`` onto ``cx``, ``cy`` within ``bound``:
    it keeps their distance (and, about y, their height difference)."""
    dq = np.linalg.norm(qx - qy, axis=-1)
    dc = np.linalg.norm(cx - cy, axis=-1)
    ok = np.abs(dq - dc) <= bound
    if cfg.dof == 4:
        ok &= np.abs((qx[..., 1] - qy[..., 1]) - (cx[..., 1] - cy[..., 1])) <= bound
    return ok


def _best_hypothesis(
    pc: _Putative, ok: np.ndarray, rot: np.ndarray, trans: np.ndarray, cfg: VerifyConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """3. Every hypothesis scored on every correspondence; the best one's inliers (k, mc) and motion."""
    sel = np.arange(len(pc.w))
    thr2 = (pc.thr * pc.thr)[:, None]  # (k, 1, mc)
    r2 = residual_sq_all(rot, trans, pc.qp, pc.cp)  # (k, h, mc)
    # each inlier's weight times its gain, summed per hypothesis; the gain is zero beyond the bound and the
    # weight zero for the padding, so only the sets that failed the distance test need masking
    score = np.where(ok, (_gain(r2, thr2, cfg) @ pc.w[..., None])[..., 0], -1.0)
    best = np.argmax(score, axis=1)  # (k,)
    inlier = (r2[sel, best] <= thr2[:, 0]) & pc.valid & ok[sel, best][:, None]  # (k, mc)
    return inlier, rot[sel, best], trans[sel, best]


def _refine(
    pc: _Putative, inlier: np.ndarray, r: np.ndarray, t: np.ndarray, cfg: VerifyConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """4. Refinement on the inliers, thinned to one-to-one pairs (a blob near two of the same class must
    not pull the fit twice). Returns the inliers, the motion and the squared residuals."""
    min_set = 2 if cfg.dof == 4 else 3
    res2 = residual_sq(r, t, pc.qp, pc.cp, cfg.dof)
    for _ in range(cfg.refine_iterations):
        pairs = pc.one_to_one(inlier, res2)
        enough = pairs.sum(axis=1) >= min_set
        if not enough.any():
            break
        rr, tt = fit_rigid(pc.qp, pc.cp, pc.w * pairs, cfg.dof)
        r = np.where(enough[:, None, None], rr, r)
        t = np.where(enough[:, None], tt, t)
        res2 = residual_sq(r, t, pc.qp, pc.cp, cfg.dof)
        inlier = np.where(enough[:, None], (res2 <= pc.thr * pc.thr) & pc.valid, inlier)
    return inlier, r, t, res2


def _decide(
    pc: _Putative, inlier: np.ndarray, r: np.ndarray, t: np.ndarray, res2: np.ndarray, cfg: VerifyConfig
) -> list[Verification]:
    """5. The decision, for all candidates at once; one ``Verification`` per candidate."""
    k, m = len(pc.w), len(pc.qi)
    fitted = inlier.sum(axis=1) >= (2 if cfg.dof == 4 else 3)
    inlier = pc.one_to_one(inlier, res2)
    q_used = np.zeros((k, m), bool)
    q_used[np.nonzero(inlier)[0], pc.a_idx[inlier]] = True
    n_inl = inlier.sum(axis=1)
    support = (pc.w * inlier * _gain(res2, pc.thr * pc.thr, cfg)).sum(axis=1)
    rmse = np.sqrt((res2 * inlier).sum(axis=1) / np.maximum(n_inl, 1))
    spread = spread_of(q_used, pc.q_xyz, cfg.dof)
    reason = np.where(n_inl < cfg.min_inliers, "too_few_inliers", np.where(spread < cfg.min_spread_m, "degenerate", ""))
    pairs_all = np.stack([pc.qi[pc.a_idx], pc.c_node[pc.rows, pc.b_idx]], axis=2)  # (k, mc, 2) node indices
    poses = np.zeros((k, 4, 4))
    poses[:, :3, :3], poses[:, :3, 3], poses[:, 3, 3] = r, t, 1.0
    results = []
    for j in range(k):
        nvalid = int(pc.count[j])
        if nvalid == 0:
            results.append(_failed("no_correspondences", 0))
            continue
        inl_j = inlier[j, :nvalid]
        pairs = pairs_all[j, :nvalid]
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
                relative_pose=poses[j] if fitted[j] else None,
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


def _gain(r2: np.ndarray, thr2: np.ndarray, cfg: VerifyConfig) -> np.ndarray:
    """What a correspondence (squared residual ``r2``, squared bound ``thr2``) adds to a hypothesis' score,
    zero beyond the bound: 1 within it (``score="count"``, RANSAC), or ``1 - r2 / thr2`` (``"msac"``),
    which prefers the motion that aligns its inliers closely."""
    if cfg.score == "count":
        return (r2 <= thr2).astype(np.float64)
    return np.clip(1.0 - r2 / thr2, 0.0, 1.0)
