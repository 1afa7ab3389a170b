"""Retrieval metrics (numpy only, shared by training-side evaluation and the runtime's ``vpr-db eval``).

A query is matched against a database by cosine similarity (embeddings are unit length).

- **Recall@K**: the fraction of queries with their place among the K nearest database entries.
- **Precision-recall** as VPR-Bench defines it: each query keeps only its top-1 match and that match's
  score (the similarity); a threshold ``t`` accepts the matches scoring at least ``t``. An accepted
  match is a true positive if its place is the query's, else a false positive; precision is
  TP / accepted, recall is TP / (queries whose place is in the database). Sweeping ``t`` over every
  score gives the curve; its area (AUC, trapezoids over recall) and the recall at 100% precision (the
  largest recall reached before the first false positive) summarise it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def top_k(query: np.ndarray, db: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices [Q, k] of the k most similar database rows (cosine), and their similarities."""
    if query.ndim != 2 or db.ndim != 2 or query.shape[1] != db.shape[1]:
        raise ValueError(f"query {query.shape} and database {db.shape} must be (N, D) with the same D")
    if len(db) == 0:
        raise ValueError("the database is empty")
    sims = query @ db.T
    k = min(k, len(db))
    idx = np.argpartition(-sims, k - 1, axis=1)[:, :k]
    part = np.take_along_axis(sims, idx, axis=1)
    order = np.lexsort((idx, -part), axis=1)  # by similarity, ties by index: deterministic
    idx = np.take_along_axis(idx, order, axis=1)
    return idx, np.take_along_axis(sims, idx, axis=1)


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
