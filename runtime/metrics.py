"""Retrieval metrics (numpy only, shared by training-side evaluation and the runtime's ``vpr-db eval``).

A query is matched against a database by cosine similarity (embeddings are unit length).

- **Recall@K**: the fraction of queries with their place among the K nearest database entries.
- **Precision-recall** as VPR-Bench defines it: each query keeps only its top-1 match and that match's
  score (the similarity); a threshold ``t`` accepts the matches scoring at least ``t``. An accepted
  match is a true positive if its place is the query's, else a false positive; precision is
  TP / accepted, recall is TP / (queries whose place is in the database). Sweeping ``t`` over every
  score gives the curve; its area (AUC, trapezoids over recall) and the recall at 100% precision (the
  largest recall reached before the first false positive) summarise it.
- **Ground truth from poses** (recordings: poses, no place ids): a database entry is a correct match for
  a query when its camera-to-world pose is within ``PoseTolerance.metres`` of the query's (camera
  centres) and, if ``PoseTolerance.degrees`` is set, its rotation within that many degrees (the angle of
  the relative rotation). An entry without a pose is never correct. ``PoseTolerance.within`` is that
  rule; ``vpr-db eval`` uses it for Recall@K, the PR curve and the queries that have a match.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def top_k(query: np.ndarray, db: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices [Q, k] of the k most similar database rows (cosine), and their similarities."""
    if query.ndim != 2 or db.ndim != 2 or query.shape[1] != db.shape[1]:
        raise ValueError(f"query {query.shape} and database {db.shape} must be (N, D) with the same D")
    if len(db) == 0:
        raise ValueError("the database is empty")
    return top_k_scores(query @ db.T, k)


def top_k_scores(scores: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices [Q, k] of each row's k highest ``scores`` [Q, N] (k clipped to N), best first and ties by
    index (deterministic), and those scores."""
    k = min(k, scores.shape[1])
    idx = np.argpartition(-scores, k - 1, axis=1)[:, :k]
    part = np.take_along_axis(scores, idx, axis=1)
    order = np.lexsort((idx, -part), axis=1)
    idx = np.take_along_axis(idx, order, axis=1)
    return idx, np.take_along_axis(scores, idx, axis=1)


def recall_at_k(
    query: np.ndarray, query_place: np.ndarray, db: np.ndarray, db_place: np.ndarray, ks: tuple[int, ...] = (1, 5, 10)
) -> dict[str, float]:
    idx, _ = top_k(query, db, max(ks))
    hit = db_place[idx] == np.asarray(query_place)[:, None]
    return {f"recall@{k}": float(hit[:, :k].any(axis=1).mean()) for k in ks}


@dataclass(frozen=True)
class PRCurve:
    precision: np.ndarray
    recall: np.ndarray
    thresholds: np.ndarray
    auc: float
    recall_at_100_precision: float

    def recall_at_precision(self, p: float) -> float:
        """The largest recall at a threshold whose precision is at least ``p``."""
        return float(self.recall[self.precision >= p].max())


def pr_curve(top1_score: np.ndarray, top1_correct: np.ndarray, has_match: np.ndarray) -> PRCurve:
    """VPR-Bench precision-recall from each query's top-1 score and correctness (see module docstring)."""
    score = np.asarray(top1_score, dtype=np.float64)
    correct = np.asarray(top1_correct, dtype=bool)
    positives = int(np.asarray(has_match, dtype=bool).sum())
    if len(score) == 0 or positives == 0:
        raise ValueError("a precision-recall curve needs queries whose place is in the database")
    order = np.argsort(-score, kind="stable")
    s, c = score[order], correct[order]
    tp, fp = np.cumsum(c), np.cumsum(~c)
    last = np.r_[np.flatnonzero(s[1:] != s[:-1]), len(s) - 1]  # one point per distinct threshold
    precision = tp[last] / (tp[last] + fp[last])
    recall = tp[last] / positives
    precision = np.r_[1.0, precision]
    recall = np.r_[0.0, recall]
    auc = float(np.sum(np.diff(recall) * (precision[1:] + precision[:-1]) / 2))
    perfect = recall[precision >= 1.0]
    return PRCurve(precision, recall, np.r_[np.inf, s[last]], auc, float(perfect.max()))


def evaluate_retrieval(
    query: np.ndarray, query_place: np.ndarray, db: np.ndarray, db_place: np.ndarray, ks: tuple[int, ...] = (1, 5, 10)
) -> tuple[dict[str, float], PRCurve]:
    """Recall@K, PR-curve AUC and recall at 100% precision of queries against a database."""
    query_place = np.asarray(query_place)
    db_place = np.asarray(db_place)
    idx, sims = top_k(query, db, max(ks))
    hit = db_place[idx] == query_place[:, None]
    out = {f"recall@{k}": float(hit[:, :k].any(axis=1).mean()) for k in ks}
    curve = pr_curve(sims[:, 0], hit[:, 0], np.isin(query_place, db_place))
    out |= {"pr_auc": curve.auc, "recall@100%precision": curve.recall_at_100_precision}
    return out, curve


def pose_distances(pose: np.ndarray, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-centre distance (metres) and rotation angle (degrees, in [0, 180]) from the camera-to-world
    ``pose`` (4, 4) to each of ``poses`` (K, 4, 4) (or one (4, 4): then 0-d results); NaN where a pose of
    ``poses`` is NaN (no pose)."""
    a = np.asarray(pose, np.float64)
    b = np.asarray(poses, np.float64)
    if a.shape != (4, 4) or b.shape[-2:] != (4, 4) or b.ndim not in (2, 3):
        raise ValueError(f"poses must be 4x4 camera-to-world matrices, got {a.shape} and {b.shape}")
    metres = np.linalg.norm(b[..., :3, 3] - a[:3, 3], axis=-1)
    # trace(Ra^T Rb) = 1 + 2 cos(angle), summed elementwise without forming the product
    trace = np.einsum("ij,...ij->...", a[:3, :3], b[..., :3, :3])
    degrees = np.degrees(np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0)))
    return metres, degrees


@dataclass(frozen=True)
class PoseTolerance:
    """When a database entry's pose counts as the query's place (module docstring): its camera within
    ``metres`` (> 0) of the query's and, unless ``degrees`` is None, its rotation within ``degrees``
    (0 < degrees <= 180)."""

    metres: float = 5.0
    degrees: float | None = None

    def __post_init__(self) -> None:
        if isinstance(self.metres, bool) or not isinstance(self.metres, int | float) or not self.metres > 0:
            raise ValueError(f"the pose tolerance must be a positive number of metres, got {self.metres!r}")
        if not math.isfinite(self.metres):
            raise ValueError(f"the pose tolerance must be a finite number of metres, got {self.metres!r}")
        if self.degrees is not None and (
            isinstance(self.degrees, bool) or not isinstance(self.degrees, int | float) or not 0 < self.degrees <= 180
        ):
            raise ValueError(
                f"the rotation tolerance must be degrees in (0, 180], or None to not check it; got {self.degrees!r}"
            )

    def within(self, pose: np.ndarray, poses: np.ndarray) -> np.ndarray:
        """[K] bool: which of ``poses`` [K, 4, 4] (NaN rows: entries without a pose, never within) are within
        the tolerance of the query's ``pose`` [4, 4]."""
        metres, degrees = pose_distances(pose, np.asarray(poses, np.float64).reshape(-1, 4, 4))
        ok = metres <= self.metres  # False for NaN
        if self.degrees is not None:
            ok &= degrees <= self.degrees
        return ok

    def describe(self) -> str:
        """``"5 m"`` or ``"5 m and 20 degrees"``, for messages."""
        return f"{self.metres:g} m" + ("" if self.degrees is None else f" and {self.degrees:g} degrees")


def fit_logistic(x: np.ndarray, correct: np.ndarray, l2: float = 0.0, iterations: int = 50) -> np.ndarray:
    """Logistic regression by Newton's method: weights ``w`` [F] such that ``1 / (1 + exp(-(x @ w)))``
    estimates P(correct | x) for the rows of ``x`` [N, F] (include a column of ones for a bias). Platt's
    smoothed targets keep the weights finite where every example is right (or wrong); ``l2`` adds a ridge
    penalty (not on a bias: give the features as they are)."""
    x = np.asarray(x, np.float64)
    y = np.asarray(correct, bool).ravel()
    if x.ndim != 2 or len(x) != len(y) or len(y) < 2 or not np.all(np.isfinite(x)):
        raise ValueError(f"a logistic fit needs >= 2 finite rows with one label each, got {x.shape}, {y.shape}")
    pos, neg = int(y.sum()), int((~y).sum())
    t = np.where(y, (pos + 1.0) / (pos + 2.0), 1.0 / (neg + 2.0))
    w = np.zeros(x.shape[1])
    ridge = l2 * np.eye(x.shape[1])
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-(x @ w)))
        grad = x.T @ (p - t) + ridge @ w
        hess = x.T @ (x * (p * (1.0 - p))[:, None]) + ridge + 1e-9 * np.eye(x.shape[1])
        step = np.linalg.solve(hess, grad)
        w -= step
        if np.abs(step).max() < 1e-10:
            break
    return w


def fit_match_calibration(similarity: np.ndarray, correct: np.ndarray, iterations: int = 50) -> tuple[float, float]:
    """Platt scaling of top-1 match scores: ``a, b`` such that ``match_probability(s, a, b) =
    1 / (1 + exp(-(a s + b)))`` estimates P(the top-1 match is the right place | similarity s)
    (``fit_logistic`` on the similarity and a bias)."""
    s = np.asarray(similarity, np.float64).ravel()
    y = np.asarray(correct, bool).ravel()
    if s.shape != y.shape or len(s) < 2 or not np.all(np.isfinite(s)):
        raise ValueError(f"calibration needs >= 2 finite similarities with one label each, got {s.shape}, {y.shape}")
    a, b = fit_logistic(np.stack([s, np.ones_like(s)], axis=1), y, iterations=iterations)
    return float(a), float(b)


def match_probability(similarity: np.ndarray | float, a: float, b: float) -> np.ndarray:
    """The calibrated match score of ``fit_match_calibration``: in (0, 1), increasing in similarity
    when ``a > 0``."""
    return 1.0 / (1.0 + np.exp(-(a * np.asarray(similarity, np.float64) + b)))


# ------------------------------------------------------------------------------------------ all pairs


@dataclass(frozen=True)
class PairwisePR(PRCurve):
    """The paper's precision-recall (its section 4.2, ``pairwise_pr``): every unordered pair of one set of
    items, a pair accepted when it scores at least the threshold, a true positive when its two items show
    the same place. ``thresholds`` are the pair scores (``-distance`` for ``pairwise_pr``); ``auc`` is the
    trapezoid area over recall as ``pr_curve``'s, ``average_precision`` the step sum
    ``sum (R_k - R_{k-1}) P_k`` over the distinct thresholds; ``positives`` of the ``pairs`` are same-place
    pairs (``chance`` is the precision of accepting every pair)."""

    average_precision: float
    positives: int
    pairs: int

    @property
    def chance(self) -> float:
        return self.positives / self.pairs


def pairwise_pr_scores(scores: np.ndarray, places: np.ndarray) -> PairwisePR:
    """The paper's PR curve of a set of ``N`` items from their pair scores ``scores`` [N, N] (higher: more
    alike; only the pairs ``i < j`` above the diagonal are read, so a method whose score is not symmetric is
    taken as it scores item ``i`` against ``j``) and their place ids ``places`` [N].

    Every unordered pair is one prediction, ranked by its score, positive when both items show the same
    place: ``pr_curve`` over the pairs, with the same-place pairs as the ones that have a match. One sort
    of the ``N (N - 1) / 2`` scores: 2,000 items are 2M pairs (some 100 MB while sorting)."""
    s = np.asarray(scores)
    p = np.asarray(places).ravel()
    if s.ndim != 2 or s.shape != (len(p), len(p)):
        raise ValueError(f"pair scores must be (N, N) for N = {len(p)} places, got {s.shape}")
    if len(p) < 2:
        raise ValueError(f"all-pairs precision-recall needs at least 2 items, got {len(p)}")
    i, j = np.triu_indices(len(p), 1)
    score = s[i, j].astype(np.float64)
    if not np.all(np.isfinite(score)):
        raise ValueError("pair scores must be finite")
    same = p[i] == p[j]
    del i, j
    if not same.any():
        raise ValueError("all-pairs precision-recall needs two items of one place; every place here has one item")
    curve = pr_curve(score, same, same)
    ap = float(np.sum(np.diff(curve.recall) * curve.precision[1:]))
    return PairwisePR(
        curve.precision,
        curve.recall,
        curve.thresholds,
        curve.auc,
        curve.recall_at_100_precision,
        average_precision=ap,
        positives=int(same.sum()),
        pairs=len(same),
    )


def euclidean_distances(x: np.ndarray) -> np.ndarray:
    """[N, N] Euclidean distances between the rows of ``x`` [N, D] (float64; the squared distance is
    ``|a|^2 + |b|^2 - 2 a.b``, clipped at 0, so a zero diagonal and exact distances of integer rows)."""
    x = np.asarray(x, np.float64)
    if x.ndim != 2:
        raise ValueError(f"embeddings must be (N, D), got {x.shape}")
    sq = np.einsum("ij,ij->i", x, x)
    d2 = sq[:, None] + sq[None, :] - 2.0 * (x @ x.T)
    np.maximum(d2, 0.0, out=d2)
    np.fill_diagonal(d2, 0.0)
    return np.sqrt(d2, out=d2)


def pairwise_pr(embeddings: np.ndarray, places: np.ndarray) -> PairwisePR:
    """The paper's protocol (section 4.2): the Euclidean distance of every two embeddings [N, D] of one
    test set, pairs of the same place positive, the nearer pairs accepted first
    (``pairwise_pr_scores`` of ``-distance``: thresholds are negated distances). For unit embeddings the
    ranking is the cosine's (``d^2 = 2 - 2 cos``)."""
    return pairwise_pr_scores(-euclidean_distances(embeddings), places)
