"""What bounding the GSAP scores does to int8: node-score range and the int8 embedding's cosine to fp32.

    .venv/bin/python bench/score_bounds.py data/paper-graphs.npz \\
        bench/table4-runs/gsap-mixed-s0/checkpoint.pt bench/table4-runs/gsap-raw-scores-mixed-s0/checkpoint.pt

For each checkpoint (trained by ``bench/table4.py``): the largest and 99th-percentile node score ``s_i``
on the test graphs, then the model exported to ONNX fp32 and quantised (onnxruntime dynamic int8, per
tensor), and the cosine of the int8 embeddings to the fp32 ones over the test graphs (min, 1st
percentile, mean). Prints a markdown table.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description="GSAP score range and int8 cosine per checkpoint.")
    ap.add_argument("graphs", type=Path, help="the graph dataset the checkpoints were trained on")
    ap.add_argument("checkpoints", type=Path, nargs="+", help="checkpoint.pt files")
    ap.add_argument("--limit", type=int, default=2000, help="test graphs used")
    args = ap.parse_args()

    import numpy as np

    from vpr.export import exporter as ex
    from vpr.models.data import PaddedSet
    from vpr.models.evaluate import gsap_score_stats, load_checkpoint
    from vpr.runtime.embedder import open_session

    lines = [
        "| checkpoint | scores | max s_i | p99 s_i | int8 cosine min | p1 | mean |",
        "|---|---|---|---|---|---|---|",
    ]
    for ckpt in args.checkpoints:
        net, meta = load_checkpoint(ckpt)
        real, _ = ex.real_graphs(meta, args.graphs, limit=args.limit)
        n = len(real["mask"])
        data = PaddedSet(real["features"], real["mask"], real["adjacency"], np.zeros(n, np.int64), np.zeros(n), None)
        stats = gsap_score_stats(net, data)
        with tempfile.TemporaryDirectory() as tmp:
            fp32, int8 = Path(tmp) / "f.onnx", Path(tmp) / "q.onnx"
            wrapped = ex.ExportedNet(net, False).eval()
            ex.export_onnx(wrapped, fp32, meta["kmax"], net.config.in_channels, ex.ExportConfig())
            ex.quantize(fp32, int8)
            a = ex.run_embeddings(open_session(int8, threads=1), real)
            b = ex.run_embeddings(open_session(fp32, threads=1), real)
        cos = np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
        lines.append(
            f"| {ckpt.parent.name} | {net.config.gsap_scores} | {stats['gsap_score_max']:.3g} | "
            f"{stats['gsap_score_p99']:.3g} | {cos.min():.4f} | {np.percentile(cos, 1):.4f} | {cos.mean():.4f} |"
        )
        print(lines[-1], flush=True)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
