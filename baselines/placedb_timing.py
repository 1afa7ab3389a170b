"""Timing of the place database's exact search (``vpr.runtime.placedb.PlaceDB``) against faiss
``IndexFlatIP``: what ``bench/placedb.py`` prints and ``bench/runtime.py``'s database table.

``run`` imports numpy when it is called, not this module: the caller sets numpy's thread variables
(``vpr.runtime.THREAD_VARIABLES``) first, before anything imports numpy. faiss is optional (``pip install faiss-cpu``):
without it its columns are left out.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Sequence
from functools import partial
from typing import Any

BATCH = 64


def median_seconds(fn: Callable[[Any], Any], inputs: Sequence[Any]) -> float:
    """Median wall time of ``fn(x)`` over the inputs."""
    times = []
    for x in inputs:
        t0 = time.perf_counter()
        fn(x)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def import_faiss() -> Any:
    """The faiss module, or None where faiss-cpu is not installed."""
    try:
        import faiss
    except ImportError:
        return None
    return faiss


def run(
    sizes: Sequence[int], dim: int = 256, queries: int = 200, k: int = 5, threads: int = 1, seed: int = 0
) -> list[dict[str, Any]]:
    """Time PlaceDB (float32, float16) and faiss IndexFlatIP (if installed) at each database size.

    Returns one dict per size: ``entries``, ``dim``, ``k``, ``<impl>_ms`` (median single-query latency),
    ``<impl>_mvps`` (million vectors scanned per second, single query), ``<impl>_batch_mvps`` (the same for a
    batch of 64 queries) for impl in ``float32``, ``float16``, ``faiss``; and with faiss ``ratio`` /
    ``batch_ratio`` (PlaceDB float32 throughput / faiss throughput) and ``top1_agree`` (fraction of queries
    whose best entry is the same in PlaceDB and faiss); ``turned_ms`` and ``turned_batch_mvps``: PlaceDB
    float32 with two turned views per entry (``PlaceDB(turns=(30, -30))``, three rows scanned per entry;
    throughput counted in entries).
    """
    import numpy as np

    from vpr.runtime.placedb import PlaceDB

    faiss = import_faiss()
    if faiss is not None:
        faiss.omp_set_num_threads(threads)
    rng = np.random.default_rng(seed)

    def unit(rows: int) -> np.ndarray:
        x = rng.standard_normal((rows, dim), dtype=np.float32)
        return x / np.linalg.norm(x, axis=1, keepdims=True)

    results = []
    for n in sizes:
        base = unit(n)
        single = unit(queries)
        batch = unit(BATCH)
        batch_reps = 3 if n * BATCH <= 20_000_000 else 1
        row: dict[str, Any] = {"entries": n, "dim": dim, "k": k}
        top1 = None
        for dtype in ("float32", "float16"):
            db = PlaceDB(dim, "bench", dtype=dtype)
            for s in range(0, n, 65536):  # chunks bound add's float64 normalisation copy
                db.add(base[s : s + 65536], np.arange(s, min(n, s + 65536)) // 10)
            db.query(single[0], k)  # warm-up (for float16: builds the float32 search copy)
            lat = median_seconds(partial(db.query, k=k), single)
            row[f"{dtype}_ms"] = lat * 1e3
            row[f"{dtype}_mvps"] = n / lat / 1e6
            tb = median_seconds(partial(db.query_batch, k=k), [batch] * batch_reps)
            row[f"{dtype}_batch_mvps"] = BATCH * n / tb / 1e6
            if dtype == "float32":
                top1 = db.query_batch(single, 1)[0][:, 0]
            del db
        db = PlaceDB(dim, "bench", turns=(30, -30))
        for s in range(0, n, 65536):
            part = base[s : s + 65536]
            views = np.stack([np.roll(part, 1, axis=1), np.roll(part, -1, axis=1)], axis=1)
            db.add(part, np.arange(s, min(n, s + 65536)) // 10, turned=views)
        db.query(single[0], k)
        row["turned_ms"] = median_seconds(partial(db.query, k=k), single) * 1e3
        row["turned_batch_mvps"] = BATCH * n / median_seconds(partial(db.query_batch, k=k), [batch] * batch_reps) / 1e6
        del db
        if faiss is not None:
            index = faiss.IndexFlatIP(dim)
            index.add(base)
            index.search(single[:1], k)
            lat = median_seconds(partial(index.search, k=k), single[:, None, :])
            row["faiss_ms"] = lat * 1e3
            row["faiss_mvps"] = n / lat / 1e6
            tb = median_seconds(partial(index.search, k=k), [batch] * batch_reps)
            row["faiss_batch_mvps"] = BATCH * n / tb / 1e6
            row["ratio"] = row["float32_mvps"] / row["faiss_mvps"]
            row["batch_ratio"] = row["float32_batch_mvps"] / row["faiss_batch_mvps"]
            _, ids = index.search(single, 1)
            row["top1_agree"] = float(np.mean(ids[:, 0] == top1))
            del index
        results.append(row)
    return results


def table(results: list[dict[str, Any]]) -> str:
    """The results as a markdown table (faiss columns only if faiss ran)."""
    with_faiss = bool(results) and "faiss_ms" in results[0]
    cols = [
        ("entries", "entries", "{:,}"),
        ("float32_ms", "f32 ms", "{:.2f}"),
        ("float32_mvps", "f32 M/s", "{:.1f}"),
        ("float16_ms", "f16 ms", "{:.2f}"),
        ("float16_mvps", "f16 M/s", "{:.1f}"),
        ("turned_ms", "f32 +2 turned views ms", "{:.2f}"),
    ]
    if with_faiss:
        cols += [
            ("faiss_ms", "faiss ms", "{:.2f}"),
            ("faiss_mvps", "faiss M/s", "{:.1f}"),
            ("ratio", "f32/faiss", "{:.2f}"),
        ]
    cols += [
        ("float32_batch_mvps", "batch64 f32 M/s", "{:.1f}"),
        ("float16_batch_mvps", "batch64 f16 M/s", "{:.1f}"),
        ("turned_batch_mvps", "batch64 f32 +2 turned M/s", "{:.1f}"),
    ]
    if with_faiss:
        cols += [
            ("faiss_batch_mvps", "batch64 faiss M/s", "{:.1f}"),
            ("batch_ratio", "batch f32/faiss", "{:.2f}"),
            ("top1_agree", "top-1 agree", "{:.0%}"),
        ]
    lines = ["| " + " | ".join(c[1] for c in cols) + " |", "|" + "|".join("---:" for _ in cols) + "|"]
    for r in results:
        lines.append("| " + " | ".join(fmt.format(r[key]) for key, _, fmt in cols) + " |")
    return "\n".join(lines)
