"""The place database's exact cosine top-k: a float32 matrix product scans every entry, ``argpartition``
takes the top k, and the few candidates are re-scored in float64, so results are reproducible (a batch gives
the same answer as single queries) and ties go to the lower row. It needs nothing beyond numpy; how it
compares with faiss' ``IndexFlatIP`` is measured by bench/placedb.py (bench/runtime.md).

A database with turned views (``PlaceDB(turns=...)``) keeps V unit rows per entry (the straight view and
one per turn); an entry then scores its best view, each turned view's similarity lowered by the database's
``turn_margin``: ``max_v (q . e_v - penalty_v)``. The same bound on the float32 error holds for the maximum,
so the candidates and their float64 re-scoring work unchanged.

This is ``PlaceDB.query_batch``'s search; ``vpr.runtime.metrics.top_k`` is the plain top-k of evaluations.
"""

from __future__ import annotations

import numpy as np

# search scores queries in blocks so the [block, N] score matrix stays below this many floats (64 MB).
_SCORE_BLOCK = 1 << 24


def search(
    mat: np.ndarray, queries: np.ndarray, k: int, penalty: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Rows and similarities ([Q, k] int64 and float32, clipped to [-1, 1]) of the ``k`` best of the [N, D]
    float32 unit rows ``mat`` for each of the [Q, D] float64 unit ``queries``, best first; ``k <= N``.

    With views, ``mat`` is [V, N, D] (V unit rows per entry) and ``penalty`` [V] what each view's similarity
    is lowered by before the best view counts (module docstring); the similarity returned is that score."""
    views = mat[None] if mat.ndim == 2 else mat
    pen = np.zeros(len(views)) if penalty is None else np.asarray(penalty, np.float64)
    assert pen.shape == (len(views),), "one penalty per view"
    q32 = queries.astype(np.float32)
    nq, n = len(q32), views.shape[1]
    rows = np.empty((nq, k), dtype=np.int64)
    sims = np.empty((nq, k), dtype=np.float32)
    if nq == 1:  # matrix-vector product: the single-query path the runtime takes per frame
        rows[:], sims[:] = _top_k(views, pen, _scores(views, pen, lambda v: (v @ q32[0])[None, :]), queries, k)
    else:
        block = max(1, _SCORE_BLOCK // n)
        for s in range(0, nq, block):
            b = slice(s, s + block)
            rows[b], sims[b] = _top_k(views, pen, _scores(views, pen, lambda v, b=b: q32[b] @ v.T), queries[b], k)
    np.clip(sims, -1.0, 1.0, out=sims)
    return rows, sims


def _scores(views: np.ndarray, pen: np.ndarray, product) -> np.ndarray:
    """[Q, N] float32 scores: each entry's best view, ``product(view)`` [Q, N] less its penalty."""
    out = product(views[0])
    if pen[0]:
        out = out - np.float32(pen[0])
    for v in range(1, len(views)):
        np.maximum(out, product(views[v]) - np.float32(pen[v]), out=out)
    return out


def _top_k(
    views: np.ndarray, pen: np.ndarray, scores: np.ndarray, queries: np.ndarray, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """Rows and similarities of the ``k`` best entries for each query, best first.

    ``scores`` [Q, N] are the float32 BLAS products of the entries' views ``views`` [V, N, D] with the unit
    ``queries`` [Q, D], the best view of each entry less its penalty ``pen`` [V] (``_scores``)
    (float64). BLAS rounds differently from row to row (tail rows, blocking), so identical vectors can score
    an ulp apart and a batch can disagree with single queries. Hence: every entry within a float32 error
    margin of the k-th score is a candidate, the candidates are re-scored in float64 by one elementwise
    product and sum (the same arithmetic for every row), and ordered by (-similarity, row).
    """
    nq, n = scores.shape
    rows = np.empty((nq, k), dtype=np.int64)
    sims = np.empty((nq, k), dtype=np.float32)
    if k >= n:
        cand = np.broadcast_to(np.arange(n, dtype=np.int64), (nq, n))
        return _rescore(views, pen, cand, queries, k, rows, sims)
    part = np.argpartition(scores, n - k, axis=1)[:, n - k :]
    # |float32 score - exact| <= (D + 1) 2^-24 for unit vectors (D products and the query's rounding to float32),
    # so an entry of the true top k scores at least kth - 2 (D + 1) 2^-24; twice that for safety.
    low = np.take_along_axis(scores, part, axis=1).min(axis=1) - 4 * (views.shape[2] + 1) * 2.0**-24
    wide = np.count_nonzero(scores >= low[:, None], axis=1)
    plain = np.flatnonzero(wide == k)  # the usual case: no other entry near the k-th score
    if len(plain):
        rows[plain], sims[plain] = _rescore(views, pen, part[plain], queries[plain], k)
    for i in np.flatnonzero(wide != k):
        cand = np.flatnonzero(scores[i] >= low[i])[None, :]
        rows[i], sims[i] = _rescore(views, pen, cand, queries[i : i + 1], k)
    return rows, sims


def _rescore(
    views: np.ndarray,
    pen: np.ndarray,
    cand: np.ndarray,
    queries: np.ndarray,
    k: int,
    rows: np.ndarray | None = None,
    sims: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The best ``k`` of the candidate rows ``cand`` [Q, C] by float64 score (best view less its penalty),
    ties by row."""
    nq, c = cand.shape
    if rows is None or sims is None:
        rows = np.empty((nq, k), dtype=np.int64)
        sims = np.empty((nq, k), dtype=np.float32)
    step = max(1, (1 << 22) // max(1, c * views.shape[2]))  # bound the [step, C, D] float64 block to 32 MB
    for s in range(0, nq, step):
        cnd = cand[s : s + step]
        q = queries[s : s + step, None, :]
        exact = (views[0][cnd].astype(np.float64) * q).sum(axis=2) - pen[0]
        for v in range(1, len(views)):
            np.maximum(exact, (views[v][cnd].astype(np.float64) * q).sum(axis=2) - pen[v], out=exact)
        order = np.lexsort((cnd, -exact), axis=1)[:, :k]
        rows[s : s + step] = np.take_along_axis(cnd, order, axis=1)
        sims[s : s + step] = np.take_along_axis(exact, order, axis=1)
    return rows, sims
