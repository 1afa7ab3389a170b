"""Benchmark of the lean runtime: embedding latency onnxruntime vs torch eager, fp32 vs int8, and the
place database against faiss.

    .venv/bin/pip install -c constraints.txt -e '.[bench]'     # faiss-cpu, for the database columns
    .venv/bin/python bench/runtime.py --out bench/runtime.md

The model is the default size (``ModelConfig``: hidden 128, GRU 32, kmax 100, 26 features, 256-d
embedding), seeded weights (latency does not depend on their values), exported with ``vpr-export``'s
own code; ``--checkpoint`` takes a trained one instead (its cosine figures are then the ones that
matter). Inputs are ``parity_graphs`` (one graph of every size 1..kmax); batch 1 cycles through them,
batch 32 takes 32 of them. Latency is the median of ``--repeats`` calls after a warm-up, measured in one
run so that the ratios compare like with like on a shared machine.

Tables: (1) embed latency per backend, threads (1, 2) and batch (1, 32), with the torch / onnxruntime
ratio; (2) fp32 vs int8: file size, batch-1 latency on one thread, embedding cosine to fp32 (min, mean);
(3) the database: ``bench/placedb.py`` at 10k and 100k entries. Both backends flush denormal floats
to zero (``session.set_denormal_as_zero``, ``torch.set_flush_denormal``), as the runtime does.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from vpr.baselines import placedb_timing
from vpr.baselines.report import publish

if TYPE_CHECKING:
    from vpr.export.exporter import ExportReport

BLAS_THREADS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def _median_ms(fn: Callable[[dict], object], inputs: list, repeats: int) -> float:
    for x in inputs[:10]:
        fn(x)
    times = []
    for i in range(repeats):
        x = inputs[i % len(inputs)]
        t0 = time.perf_counter()
        fn(x)
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def seeded_checkpoint(path: Path) -> Path:
    """A checkpoint of the default model size with seeded weights (what the latency depends on)."""
    import torch

    from vpr.models.net import GraphVPRNet, ModelConfig
    from vpr.runtime.classes import class_table_json
    from vpr.runtime.graph import GraphConfig, feature_names

    torch.manual_seed(0)
    gc = GraphConfig()
    names = feature_names(gc)
    mc = ModelConfig(in_channels=len(names), num_classes=100, kmax=100)
    net = GraphVPRNet(mc).eval()
    torch.save(
        {
            "format": "graphvpr-checkpoint",
            "format_version": 1,
            "code_version": "bench",
            "state_dict": net.state_dict(),
            "model_config": mc.to_json(),
            "train_config": {"features": "full"},
            "split_config": {},
            "graph_config": gc.to_json(),
            "feature_names": names,
            "kmax": 100,
            "classes": class_table_json(),
            "class_to_place": list(range(100)),
            "metrics": {},
        },
        path,
    )
    return path


_LEAN_SNIPPET = r"""
import json, statistics, sys, time
import numpy as np
from vpr.runtime.embedder import Embedder
path, repeats = sys.argv[1], int(sys.argv[2])
emb = Embedder(path, threads=1)
rng = np.random.default_rng(1)
k, f = emb.kmax, len(emb.info.feature_names)
xs = []
for n in range(1, k + 1):
    x = np.zeros((1, k, f), np.float32); m = np.zeros((1, k), np.float32); a = np.zeros((1, k, k), np.float32)
    x[0, :n] = rng.uniform(-1, 1, (n, f)) * (rng.random((n, f)) < 0.5); m[0, :n] = 1
    e = np.triu(rng.random((n, n)) < min(1.0, 3.0 / n), 1); e = e | e.T; a[0, :n, :n] = e
    xs.append((x, m, a))
for x in xs[:20]:
    emb.embed_padded(*x)
runs = []
for _ in range(3):
    t = []
    for i in range(repeats):
        x = xs[i % len(xs)]; t0 = time.perf_counter(); emb.embed_padded(*x); t.append(time.perf_counter() - t0)
    runs.append(1e3 * statistics.median(t))
print(json.dumps({"medians_ms": runs, "torch_loaded": "torch" in sys.modules}))
"""


def lean_latency(model: Path, repeats: int) -> list[str]:
    """Batch-1 latency as a robot board sees it: ``Embedder`` in a fresh process without torch."""
    import json
    import subprocess

    out = subprocess.run(
        [sys.executable, "-c", _LEAN_SNIPPET, str(model), str(max(repeats, 300))],
        capture_output=True,
        text=True,
        check=True,
        timeout=600,
    )
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["torch_loaded"] is False
    shown = ", ".join(f"{v:.3f}" for v in r["medians_ms"])
    return [
        "Lean runtime alone (`Embedder.embed_padded`, a fresh process without torch, one thread, batch 1): "
        f"medians of three rounds {shown} ms.",
    ]


def session(path: Path, threads: int) -> Any:
    """An onnxruntime session of ``path`` on ``threads`` threads, denormals flushed as the runtime's
    ``Embedder`` does."""
    import onnxruntime as ort

    o = ort.SessionOptions()
    o.intra_op_num_threads = threads
    o.inter_op_num_threads = 1
    o.add_session_config_entry("session.set_denormal_as_zero", "1")
    return ort.InferenceSession(str(path), o, providers=["CPUExecutionProvider"])


def embed_latency(net: Any, fp32: Path, singles: list[dict], batches: list[dict], repeats: int) -> list[str]:
    """Table (1) without its title: onnxruntime fp32 and torch eager per thread count and batch size."""
    import torch

    def torch_fn(x: dict) -> None:
        with torch.inference_mode():
            net(*(torch.from_numpy(x[k]) for k in ("features", "mask", "adjacency")))

    lines = ["| threads | batch | onnxruntime fp32 | torch eager | torch / ORT |", "|---|---|---|---|---|"]
    for threads in (1, 2):
        torch.set_num_threads(threads)
        s = session(fp32, threads)

        def ort_fn(x: dict, s: Any = s) -> None:
            s.run(["embedding"], x)

        for batch, inputs in ((1, singles), (32, batches)):
            reps = repeats if batch == 1 else max(20, repeats // 10)
            o = _median_ms(ort_fn, inputs, reps)
            t = _median_ms(torch_fn, inputs, reps)
            lines.append(f"| {threads} | {batch} | {o:.3f} | {t:.3f} | {t / o:.1f}x |")
    torch.set_num_threads(1)
    return lines


def int8_table(
    fp32: ExportReport, int8: ExportReport, singles: list[dict], batches: list[dict], repeats: int
) -> list[str]:
    """Table (2): file size, batch-1 latency on one thread and cosine to fp32 of the int8 model."""
    import numpy as np

    sq, sf = session(int8.path, 1), session(fp32.path, 1)
    a = np.concatenate([sq.run(["embedding"], x)[0] for x in batches])
    b = np.concatenate([sf.run(["embedding"], x)[0] for x in batches])
    cos = np.sum(a * b, axis=1)
    lq = _median_ms(lambda x: sq.run(["embedding"], x), singles, repeats)
    lf = _median_ms(lambda x: sf.run(["embedding"], x), singles, repeats)
    return [
        "",
        "fp32 vs int8 (onnxruntime dynamic quantisation, per tensor), batch 1, one thread",
        "",
        "| model | file MB | latency ms | cosine to fp32 (min / mean) |",
        "|---|---|---|---|",
        f"| fp32 | {fp32.bytes / 1e6:.2f} | {lf:.3f} | 1 / 1 |",
        f"| int8 | {int8.bytes / 1e6:.2f} | {lq:.3f} | {cos.min():.4f} / {cos.mean():.4f} |",
    ]


def model_tables(checkpoint: Path | None, repeats: int) -> list[str]:
    """Tables (1) and (2) and the lean runtime's latency, of ``checkpoint`` (None: seeded weights) exported
    to fp32 and int8 in a temporary folder."""
    from vpr.export.exporter import ExportConfig, export_model, parity_graphs
    from vpr.models.evaluate import load_checkpoint

    with tempfile.TemporaryDirectory() as tmp:
        ckpt = checkpoint or seeded_checkpoint(Path(tmp) / "bench.pt")
        fp32 = export_model(ckpt, Path(tmp) / "fp32.onnx")
        int8 = export_model(ckpt, Path(tmp) / "int8.onnx", ExportConfig(int8=True, min_int8_cosine=-1.0))
        net, ck = load_checkpoint(ckpt)
        g = parity_graphs(ck["kmax"], net.config.in_channels, seed=1)
        singles = [{k: v[i : i + 1] for k, v in g.items()} for i in range(len(g["mask"]))]
        batches = [{k: v[s : s + 32] for k, v in g.items()} for s in range(0, len(g["mask"]) - 31, 17)]
        return [
            f"Embedding latency, ms (hidden {net.config.hidden}, GRU {net.config.gru_size}, kmax {ck['kmax']}, "
            f"{net.config.embedding_dim}-d; weights: {checkpoint or 'seeded, untrained'})",
            "",
            *embed_latency(net, fp32.path, singles, batches, repeats),
            *int8_table(fp32, int8, singles, batches, repeats),
            "",
            *lean_latency(fp32.path, repeats),
        ]


def database_table(db_sizes: str, repeats: int) -> list[str]:
    """Table (3): ``vpr.baselines.placedb_timing`` at each size, one thread."""
    sizes = [int(s) for s in db_sizes.split(",") if s.strip()]
    rows = placedb_timing.run(sizes, dim=256, queries=min(200, repeats), k=5, threads=1)
    installed = placedb_timing.import_faiss() is not None
    faiss = "faiss-cpu installed" if installed else "faiss-cpu not installed: its columns are left out"
    title = f"Place database, d=256, k=5, one thread (bench/placedb.py; {faiss})"
    return ["", title, "", placedb_timing.table(rows)]


def main() -> None:
    ap = argparse.ArgumentParser(description="Runtime benchmark: ORT vs torch, fp32 vs int8, database vs faiss.")
    ap.add_argument("--checkpoint", type=Path, help="a vpr-train checkpoint (default: seeded default-size weights)")
    ap.add_argument("--repeats", type=int, default=300, help="timed calls per cell")
    ap.add_argument("--db-sizes", default="10000,100000", help="database sizes (comma-separated)")
    ap.add_argument("--out", type=Path, help="also write the tables to this markdown file")
    args = ap.parse_args()
    for var in BLAS_THREADS:
        os.environ.setdefault(var, "1")  # numpy's BLAS on one core (the database table), before numpy loads
    import onnxruntime as ort
    import torch

    torch.set_flush_denormal(True)  # the same treatment of denormals as onnxruntime gets: a fair race
    lines = [
        f"Runtime benchmark ({platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"onnxruntime {ort.__version__}, torch {torch.__version__}); median of {args.repeats} calls.",
        "",
        *model_tables(args.checkpoint, args.repeats),
        *database_table(args.db_sizes, args.repeats),
    ]
    publish("\n".join(lines) + "\n", args.out)


if __name__ == "__main__":
    main()
