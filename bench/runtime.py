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

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # numpy's BLAS on one core (the database table); torch is set below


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


def _checkpoint(path: Path) -> Path:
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


def _lean_latency(model: Path, repeats: int) -> list[str]:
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


def main() -> None:
    ap = argparse.ArgumentParser(description="Runtime benchmark: ORT vs torch, fp32 vs int8, database vs faiss.")
    ap.add_argument("--checkpoint", type=Path, help="a vpr-train checkpoint (default: seeded default-size weights)")
    ap.add_argument("--repeats", type=int, default=300, help="timed calls per cell")
    ap.add_argument("--db-sizes", default="10000,100000", help="database sizes (comma-separated)")
    ap.add_argument("--out", type=Path, help="also write the tables to this markdown file")
    args = ap.parse_args()

    import numpy as np
    import onnxruntime as ort
    import torch

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import placedb as db_bench

    from vpr.export.exporter import ExportConfig, export_model, parity_graphs
    from vpr.models.evaluate import load_checkpoint

    torch.set_flush_denormal(True)  # the same treatment of denormals as onnxruntime gets: a fair race
    lines = [
        f"Runtime benchmark ({platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"onnxruntime {ort.__version__}, torch {torch.__version__}); median of {args.repeats} calls.",
        "",
    ]
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = args.checkpoint or _checkpoint(Path(tmp) / "bench.pt")
        fp32 = export_model(ckpt, Path(tmp) / "fp32.onnx")
        int8 = export_model(ckpt, Path(tmp) / "int8.onnx", ExportConfig(int8=True, min_int8_cosine=-1.0))
        net, ck = load_checkpoint(ckpt)
        g = parity_graphs(ck["kmax"], net.config.in_channels, seed=1)
        singles = [{k: v[i : i + 1] for k, v in g.items()} for i in range(len(g["mask"]))]
        batches = [{k: v[s : s + 32] for k, v in g.items()} for s in range(0, len(g["mask"]) - 31, 17)]

        def session(path: Path, threads: int) -> ort.InferenceSession:
            o = ort.SessionOptions()
            o.intra_op_num_threads = threads
            o.inter_op_num_threads = 1
            o.add_session_config_entry("session.set_denormal_as_zero", "1")  # as the runtime's Embedder does
            return ort.InferenceSession(str(path), o, providers=["CPUExecutionProvider"])

        def torch_fn(x: dict) -> None:
            with torch.inference_mode():
                net(*(torch.from_numpy(x[k]) for k in ("features", "mask", "adjacency")))

        lines += [
            f"Embedding latency, ms (hidden {net.config.hidden}, GRU {net.config.gru_size}, kmax {ck['kmax']}, "
            f"{net.config.embedding_dim}-d; weights: {args.checkpoint or 'seeded, untrained'})",
            "",
            "| threads | batch | onnxruntime fp32 | torch eager | torch / ORT |",
            "|---|---|---|---|---|",
        ]
        for threads in (1, 2):
            torch.set_num_threads(threads)
            s = session(fp32.path, threads)

            def ort_fn(x: dict, s: ort.InferenceSession = s) -> None:
                s.run(["embedding"], x)

            for batch, inputs in ((1, singles), (32, batches)):
                reps = args.repeats if batch == 1 else max(20, args.repeats // 10)
                o = _median_ms(ort_fn, inputs, reps)
                t = _median_ms(torch_fn, inputs, reps)
                lines.append(f"| {threads} | {batch} | {o:.3f} | {t:.3f} | {t / o:.1f}x |")
        torch.set_num_threads(1)
        sq, sf = session(int8.path, 1), session(fp32.path, 1)
        a = np.concatenate([sq.run(["embedding"], x)[0] for x in batches])
        b = np.concatenate([sf.run(["embedding"], x)[0] for x in batches])
        cos = np.sum(a * b, axis=1)
        lq = _median_ms(lambda x: sq.run(["embedding"], x), singles, args.repeats)
        lf = _median_ms(lambda x: sf.run(["embedding"], x), singles, args.repeats)
        lines += [
            "",
            "fp32 vs int8 (onnxruntime dynamic quantisation, per tensor), batch 1, one thread",
            "",
            "| model | file MB | latency ms | cosine to fp32 (min / mean) |",
            "|---|---|---|---|",
            f"| fp32 | {fp32.bytes / 1e6:.2f} | {lf:.3f} | 1 / 1 |",
            f"| int8 | {int8.bytes / 1e6:.2f} | {lq:.3f} | {cos.min():.4f} / {cos.mean():.4f} |",
        ]
        lines += ["", *_lean_latency(fp32.path, args.repeats)]
    sizes = [int(s) for s in args.db_sizes.split(",") if s.strip()]
    rows = db_bench.run(sizes, dim=256, queries=min(200, args.repeats), k=5, threads=1)
    faiss = "faiss-cpu installed" if db_bench._import_faiss() else "faiss-cpu not installed: its columns are left out"
    lines += ["", f"Place database, d=256, k=5, one thread (bench/placedb.py; {faiss})", "", db_bench.table(rows)]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
