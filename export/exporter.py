"""``vpr-export``: a ``vpr-train`` checkpoint to an ONNX model that the lean runtime runs.

    vpr-export runs/gsap/checkpoint.pt --out model.onnx [--graphs graphs.npz] [--int8] [--json]

The model keeps the checkpoint's fixed ``kmax`` and takes a dynamic batch; its inputs and outputs follow
``docs/graph-contract.md`` (``features [B, kmax, F]``, ``mask [B, kmax]``, ``adjacency [B, kmax, kmax]``
-> ``embedding [B, D]`` unit length, and with ``--log-probs`` also ``log_probs [B, C]``). It is exported
with ``torch.onnx.export(dynamo=True)`` (the current exporter; the TorchScript one is deprecated), opset
18; the GRU stays a native ONNX ``GRU`` op.

Everything the runtime needs rides in the file's metadata (one JSON document under the key ``graphvpr``,
``vpr.runtime.embedder.METADATA_KEY``): kmax, the feature layout (column names, the graph config that
normalises them), the class table and class -> place map, the embedding size, the model id (a hash of
the weights), the code version, the match-score calibration and the export's own checks.

At export: ``onnx.checker``, then a parity check of torch against onnxruntime on graphs of every size
1..kmax (and, with ``--graphs``, on real graphs of the checkpoint's test split); the export fails if
the embeddings differ by more than ``ExportConfig.parity_tolerance``, except on graphs whose difference
is proven to be a near-tie of GSAP scores (``explain_by_a_near_tie``): two nodes whose sort keys are a
few float32 steps apart, which torch and onnxruntime round differently and so feed the order-sensitive
GRU in the other order (both orders are right; the graph is on the edge between them). Such graphs may
make up at most ``ExportConfig.parity_max_tie_share`` of each check set; the report counts them.
``--int8`` quantises the weights
dynamically (onnxruntime, per tensor) and refuses to write the file if the embedding cosine to fp32
falls below ``ExportConfig.min_int8_cosine`` on any parity graph.

``--ensemble B.pt [C.pt ...]`` exports the checkpoint together with others of the same graph contract,
classes and split (``vpr.models.ensemble``): one file whose embedding is the members' side by side, so
that its cosine similarity is the mean of theirs, at one forward pass per member.

``vpr-export`` reads the checkpoint (``weights_only=True``) and hands the command line to the exporter
of its ``format`` (``EXPORTERS``): this module's for a ``vpr-train`` checkpoint, ``vpr.export.segmenter``'s
for a ``vpr-train-seg`` one (whose older checkpoints name it in ``kind``).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from vpr.export.onnx_file import (
    check_output,
    metadata_head,
    model_id,
    quiet,
    report_cli,
    torch_export,
    write_metadata,
    written,
)
from vpr.export.segmenter import main as export_segmenter_main
from vpr.models.checkpoint import CHECKPOINT_FORMAT, checkpoint_format, load_checkpoint, read_checkpoint
from vpr.models.data import GraphSplit, PaddedSet
from vpr.models.ensemble import EnsembleNet
from vpr.models.seg_checkpoint import CHECKPOINT_KIND as SEGMENTER_CHECKPOINT
from vpr.models.train import predict
from vpr.runtime.embedder import MODEL_FORMAT, MODEL_FORMAT_VERSION, open_session
from vpr.runtime.graph_dataset import GraphDataset, GraphFiles, graph_files
from vpr.runtime.metrics import fit_match_calibration, top_k

INPUT_NAMES = ("features", "mask", "adjacency")
#: what the members of an ensemble must share: the graph contract, the classes and the split
ENSEMBLE_FIELDS = ("kmax", "feature_names", "graph_config", "classes", "class_to_place", "split_config")


@dataclass(frozen=True)
class ExportConfig:
    """How ``export_model`` exports and what its checks accept."""

    opset: int = 18
    log_probs: bool = False  # also output the class log-probabilities
    int8: bool = False
    parity_tolerance: float = 1e-4  # max |torch - onnxruntime| over the embeddings
    # a graph above the tolerance passes if swapping two GSAP nodes whose sort keys differ by at most
    # parity_tie_gap (relative to the largest key of that graph and unit) makes torch agree with onnxruntime
    parity_tie_gap: float = 1e-5
    parity_max_tie_share: float = 0.01  # of each check set's graphs
    parity_max_swaps: int = 8  # near-tied pairs tried per graph, closest first
    min_int8_cosine: float = 0.99  # refuse an int8 model whose embeddings drift further
    parity_seed: int = 0


@dataclass(frozen=True)
class ExportReport:
    """What ``export_model`` wrote and what its checks measured (``vpr-export --json`` prints it)."""

    path: Path
    model_id: str
    kmax: int
    embedding_dim: int
    opset: int
    bytes: int
    parity_max_abs: float  # torch vs onnxruntime (fp32), synthetic graphs of 1..kmax nodes
    parity_real_max_abs: float | None  # same on real test graphs (with ``graphs``)
    parity_near_ties: int  # graphs above the tolerance explained by a near-tie of GSAP scores
    parity_near_tie_max_abs: float | None  # their largest difference (None without any)
    int8: bool
    int8_min_cosine: float | None
    int8_mean_cosine: float | None
    calibration: dict | None
    seconds: float

    def to_json(self) -> dict:
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(self).items()}


class ExportedNet(nn.Module):
    """The network as the ONNX file runs it: the embedding, and the log-probabilities with ``log_probs``."""

    def __init__(self, net: nn.Module, log_probs: bool) -> None:
        super().__init__()
        self.net, self.log_probs = net, log_probs

    def forward(self, features: torch.Tensor, mask: torch.Tensor, adjacency: torch.Tensor):
        embedding, log_probs = self.net(features, mask, adjacency)
        return (embedding, log_probs) if self.log_probs else embedding


def parity_graphs(kmax: int, in_channels: int, seed: int = 0) -> dict[str, np.ndarray]:
    """One random graph of every size 1..kmax, padded (``docs/graph-contract.md``): one-hot-like and
    unit-range features, random symmetric adjacency with a ring so every node has an edge."""
    rng = np.random.default_rng(seed)
    feats = np.zeros((kmax, kmax, in_channels), np.float32)
    mask = np.zeros((kmax, kmax), np.float32)
    adj = np.zeros((kmax, kmax, kmax), np.float32)
    for b, n in enumerate(range(1, kmax + 1)):
        feats[b, :n] = rng.uniform(-1.0, 1.0, (n, in_channels)) * (rng.random((n, in_channels)) < 0.5)
        mask[b, :n] = 1.0
        a = np.triu(rng.random((n, n)) < min(1.0, 3.0 / n), 1)
        if n > 1:
            a[np.arange(n - 1), np.arange(1, n)] = True
        a = a | a.T
        adj[b, :n, :n] = a
    return {"features": feats, "mask": mask, "adjacency": adj}


def run_embeddings(sess, inputs: dict[str, np.ndarray], batch: int = 64) -> np.ndarray:
    """The ``embedding`` output of an onnxruntime session on padded ``inputs``, ``batch`` graphs a run."""
    out = []
    for s in range(0, len(inputs["mask"]), batch):
        out.append(sess.run(["embedding"], {k: v[s : s + batch] for k, v in inputs.items()})[0])
    return np.concatenate(out)


@torch.no_grad()
def _run_torch(net: nn.Module, inputs: dict[str, np.ndarray]) -> np.ndarray:
    t = [torch.from_numpy(np.ascontiguousarray(inputs[k])) for k in INPUT_NAMES]
    return net(*t)[0].numpy()


def real_graphs(ckpt: dict, graphs: GraphFiles, limit: int = 512) -> tuple[dict[str, np.ndarray], dict[str, PaddedSet]]:
    """Padded test graphs of the checkpoint's split (parity on real data), and the calibration data:
    validation queries against the training part."""
    sets = GraphSplit.of_checkpoint(GraphDataset.load_many(graphs), ckpt).padded_parts()
    test = sets["test"]
    real = {"features": test.features[:limit], "mask": test.mask[:limit], "adjacency": test.adjacency[:limit]}
    real["adjacency"] = real["adjacency"].astype(np.float32)
    return real, {"val": sets["val"], "train": sets["train"]}


def _calibrate(net: nn.Module, sets: dict[str, PaddedSet]) -> dict | None:
    """Platt scaling of the top-1 similarity (None when the validation matches cannot support one)."""
    db, _ = predict(net, sets["train"])
    q, _ = predict(net, sets["val"])
    idx, sims = top_k(q, db, 1)
    correct = sets["train"].place[idx[:, 0]] == sets["val"].place
    if correct.all() or not correct.any():
        return None  # nothing to tell right from wrong matches by
    a, b = fit_match_calibration(sims[:, 0], correct)
    if a <= 0:  # too few or too mixed validation matches for a score that rises with similarity
        return None
    return {"a": a, "b": b, "fitted_on": "validation queries against the training part", "queries": len(q)}


def _metadata(ckpt: dict, mid: str, cfg: ExportConfig, extra: dict) -> dict:
    mc = ckpt["model_config"]
    fields = {
        "checkpoint_code_version": ckpt.get("code_version"),
        "kmax": ckpt["kmax"],
        "feature_names": list(ckpt["feature_names"]),
        "graph_config": ckpt["graph_config"],
        "embedding_dim": mc["embedding_dim"],
        "outputs": ["embedding", "log_probs"] if cfg.log_probs else ["embedding"],
        "model_config": mc,
        "classes": ckpt["classes"],
        "class_to_place": list(ckpt["class_to_place"]),
        "quantization": "int8-dynamic-per-tensor" if cfg.int8 else "fp32",
        "opset": cfg.opset,
        "train_metrics": {k: v for k, v in ckpt.get("metrics", {}).items() if isinstance(v, int | float)},
    }
    return metadata_head(MODEL_FORMAT, MODEL_FORMAT_VERSION, mid) | fields | extra


def load_ensemble(checkpoints: Sequence[str | Path]) -> tuple[EnsembleNet, dict, list[dict]]:
    """The ``EnsembleNet`` of ``vpr-train`` checkpoints, the first one's dict, and one record per member
    (its model id and checkpoint). ``ValueError`` naming the field where a member differs from the first
    in ``ENSEMBLE_FIELDS``."""
    nets, ckpts = zip(*(load_checkpoint(c) for c in checkpoints), strict=True)
    for path, other in zip(checkpoints[1:], ckpts[1:], strict=True):
        for name in ENSEMBLE_FIELDS:
            if other.get(name) != ckpts[0].get(name):
                raise ValueError(
                    f"{path} cannot join an ensemble with {checkpoints[0]}: its {name} differs (members must "
                    f"share {', '.join(ENSEMBLE_FIELDS)})"
                )
    members = [
        {"model_id": model_id(n.state_dict()), "checkpoint": str(c)} for n, c in zip(nets, checkpoints, strict=True)
    ]
    return EnsembleNet(list(nets)).eval(), ckpts[0], members


def export_model(
    checkpoint: str | Path,
    out: str | Path,
    cfg: ExportConfig | None = None,
    graphs: GraphFiles | None = None,
    ensemble: Sequence[str | Path] = (),
) -> ExportReport:
    """Export ``checkpoint`` (with the checkpoints of ``ensemble``, as one ``EnsembleNet``) to ``out``
    (written only once every check passed); returns the report."""
    import onnx

    cfg = cfg or ExportConfig()
    t0 = time.perf_counter()
    out = check_output(out)
    if ensemble:
        net, ckpt, members = load_ensemble([checkpoint, *ensemble])
        first, dim, extra = net.members[0], net.embedding_dim, {"embedding_dim": net.embedding_dim, "ensemble": members}
    else:
        net, ckpt = load_checkpoint(checkpoint)
        first, dim, extra = net, net.config.embedding_dim, {}
    kmax, in_ch = ckpt["kmax"], first.config.in_channels
    mid = model_id(net.state_dict()) + ("-int8" if cfg.int8 else "")
    real, cal_sets = real_graphs(ckpt, graphs) if graphs is not None else (None, None)
    calibration = _calibrate(net, cal_sets) if cal_sets is not None else None
    checks_on = [parity_graphs(kmax, in_ch, cfg.parity_seed)] + ([real] if real is not None else [])
    with tempfile.TemporaryDirectory(dir=out.parent, prefix=".vpr-export-") as tmp_dir:
        raw = Path(tmp_dir) / "raw.onnx"
        export_onnx(ExportedNet(net, cfg.log_probs).eval(), raw, kmax, in_ch, cfg)
        onnx.checker.check_model(onnx.load(str(raw)))
        fp32 = open_session(raw, threads=1)
        results = [check_parity(net, fp32, g, cfg) for g in checks_on]
        parity, ties = [r[0] for r in results], [d for r in results for d in r[1]]
        final, cos = raw, None
        if cfg.int8:
            final = Path(tmp_dir) / "int8.onnx"
            quantize(raw, final)
            cos = _int8_cosines(open_session(final, threads=1), fp32, checks_on, cfg.min_int8_cosine)
        checks = {
            "parity_max_abs": parity[0],
            "parity_real_max_abs": parity[1] if real is not None else None,
            "parity_near_ties": len(ties),
            "parity_near_tie_max_abs": max(ties) if ties else None,
            "int8_min_cosine": float(cos.min()) if cos is not None else None,
            "int8_mean_cosine": float(cos.mean()) if cos is not None else None,
        }
        extra |= {"calibration": calibration, "export_checks": checks}
        write_metadata(final, out, _metadata(ckpt, mid, cfg, extra))
    facts = written(out, mid, cfg.opset, t0)
    return ExportReport(kmax=kmax, embedding_dim=dim, int8=cfg.int8, calibration=calibration, **checks, **facts)


def check_parity(net: nn.Module, sess, inputs: dict[str, np.ndarray], cfg: ExportConfig) -> tuple[float, list[float]]:
    """torch against onnxruntime on padded ``inputs``: the largest difference over the graphs within
    ``cfg.parity_tolerance``, and the differences of the graphs above it that a near-tie explains.
    ``ValueError`` (nothing is written) for a graph above the tolerance that no near-tie explains, or
    for more near-tie graphs than ``cfg.parity_max_tie_share`` of ``inputs``."""
    got, ref = run_embeddings(sess, inputs), _run_torch(net, inputs)
    diff = np.abs(got - ref).max(axis=1)
    ties = []
    for i in np.flatnonzero(~(diff <= cfg.parity_tolerance)):
        one = {k: v[i : i + 1] for k, v in inputs.items()}
        if not explain_by_a_near_tie(net, one, got[i], cfg):
            raise ValueError(
                f"export parity check failed: torch and onnxruntime embeddings differ by {diff[i]:.2e} "
                f"(> {cfg.parity_tolerance:.0e}) on graph {i} of {len(diff)}, and no near-tie of GSAP scores "
                "explains it; nothing written"
            )
        ties.append(float(diff[i]))
    if len(ties) > cfg.parity_max_tie_share * len(diff):
        raise ValueError(
            f"export parity check failed: {len(ties)} of {len(diff)} graphs differ by near-ties of GSAP scores "
            f"(up to {max(ties):.2e}), more than the {cfg.parity_max_tie_share:.0%} allowed; nothing written"
        )
    within = diff[diff <= cfg.parity_tolerance]
    return (float(within.max()) if within.size else 0.0), ties


def explain_by_a_near_tie(net: nn.Module, graph: dict[str, np.ndarray], other: np.ndarray, cfg: ExportConfig) -> bool:
    """Whether swapping two adjacent nodes of one GSAP unit's score order (``GSAP.sort_order``), whose
    sort keys are within ``cfg.parity_tie_gap`` of each other, makes torch's embedding of the one-graph
    batch ``graph`` agree with ``other`` (onnxruntime's) within ``cfg.parity_tolerance``. Tries the
    ``cfg.parity_max_swaps`` closest pairs."""
    for unit, pos in near_ties(net, graph, cfg.parity_tie_gap)[: cfg.parity_max_swaps]:
        with _swapped(net.pools[unit], pos):
            if np.abs(_run_torch(net, graph)[0] - other).max() <= cfg.parity_tolerance:
                return True
    return False


def near_ties(net: nn.Module, graph: dict[str, np.ndarray], tie_gap: float) -> list[tuple[int, int]]:
    """(unit, position) of every adjacent pair in a GSAP unit's score order of the one-graph batch
    ``graph`` whose sort keys differ by at most ``tie_gap`` relative to that unit's largest key, closest
    first. The key is the raw score, and for equal scores the tie-break projection (``GSAP.sort_order``);
    pairs of nodes without edges are left out (both GRU inputs are zero rows)."""
    pools = {u: p for u, p in enumerate(getattr(net, "pools", [])) if getattr(p, "order", None) == "score"}
    seen: dict[int, tuple[torch.Tensor, ...]] = {}

    def record(unit, pool):
        def keep(order, x, raw, mask):
            seen[unit] = (raw[0], (x @ pool.tiebreak)[0], order[0], int(mask[0].sum()))
            return order

        return _sort_order_changed(pool, keep)

    with ExitStack() as stack:
        for unit, pool in pools.items():
            stack.enter_context(record(unit, pool))
        _run_torch(net, graph)
    pairs = []
    for unit, (raw, tb, order, n) in seen.items():
        k, t = raw[order[:n]].double(), tb[order[:n]].double()
        gap_raw = (k[:-1] - k[1:]).abs() / k.abs().max().clamp_min(1e-30)
        gap_tb = (t[:-1] - t[1:]).abs() / t.abs().max().clamp_min(1e-30)
        gap = torch.where(gap_raw > 0, gap_raw, gap_tb)
        zero = (k[:-1] == 0) & (k[1:] == 0)  # nodes without edges: zero GRU inputs in either order
        pairs += [(float(gap[p]), unit, p) for p in torch.nonzero((gap <= tie_gap) & ~zero).flatten().tolist()]
    return [(unit, p) for _, unit, p in sorted(pairs)]


@contextmanager
def _sort_order_changed(pool: nn.Module, change: Callable[..., torch.Tensor]) -> Iterator[None]:
    """``pool.sort_order`` (``GSAP``) returning ``change(order, x, raw, mask)`` of its own order, on this
    instance until the block ends."""
    plain = pool.sort_order
    pool.sort_order = lambda x, raw, mask: change(plain(x, raw, mask), x, raw, mask)
    try:
        yield
    finally:
        del pool.sort_order


def _swapped(pool: nn.Module, pos: int):
    """``pool.sort_order`` with the nodes at ``pos`` and ``pos + 1`` of its order swapped."""

    def swap(order, *_):
        order = order.clone()
        order[:, [pos, pos + 1]] = order[:, [pos + 1, pos]]
        return order

    return _sort_order_changed(pool, swap)


def _int8_cosines(int8, fp32, inputs: list[dict[str, np.ndarray]], minimum: float) -> np.ndarray:
    """The cosine of every parity graph's int8 embedding to its fp32 one; ``ValueError`` if one falls
    below ``minimum``."""
    cos = []
    for g in inputs:
        a, b = run_embeddings(int8, g), run_embeddings(fp32, g)
        cos.append(np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)))
    c = np.concatenate(cos)
    if not c.min() >= minimum:
        raise ValueError(
            f"int8 model refused: embedding cosine to fp32 is {c.min():.4f} on its worst parity graph "
            f"(< {minimum}); nothing written. Export without --int8."
        )
    return c


def export_onnx(wrapped: nn.Module, path: Path, kmax: int, in_ch: int, cfg: ExportConfig) -> None:
    """The wrapped network (``ExportedNet``) to an ONNX file of fixed ``kmax`` and a dynamic batch."""
    example = (torch.zeros(2, kmax, in_ch), torch.zeros(2, kmax), torch.zeros(2, kmax, kmax))
    outputs = ["embedding", "log_probs"] if cfg.log_probs else ["embedding"]
    torch_export(wrapped, path, example, (INPUT_NAMES, outputs), cfg.opset, max_batch=65536)


def quantize(src: Path, dst: Path) -> None:
    """Dynamic int8 quantisation of the weights, per tensor."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    # per tensor: per_channel=True produced a model onnxruntime would not load (notes/trials.md)
    with quiet():
        quantize_dynamic(str(src), str(dst), per_channel=False, weight_type=QuantType.QInt8)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="vpr-export",
        description="Export a vpr-train checkpoint to ONNX (fixed kmax, dynamic batch) with the metadata the "
        "runtime reads; checks parity torch vs onnxruntime before writing.",
    )
    p.add_argument(
        "checkpoint", type=Path, help="checkpoint.pt from vpr-train (or from vpr-train-seg: exports the segmenter)"
    )
    p.add_argument("--out", type=Path, required=True, help="ONNX file to write")
    p.add_argument(
        "--graphs",
        type=graph_files,
        nargs="+",
        help="the graph dataset(s) the checkpoint was trained on, in vpr-train's order: adds a parity check on "
        "real test graphs and calibrates the match score on the validation part",
    )
    p.add_argument(
        "--ensemble",
        type=Path,
        nargs="+",
        default=[],
        help="more vpr-train checkpoints of the same graphs, classes and split: one model whose embedding is "
        "theirs and the checkpoint's side by side (similarity: the mean of theirs; one pass per member)",
    )
    p.add_argument("--int8", action="store_true", help="dynamic int8 quantisation (refused below cosine 0.99)")
    p.add_argument("--log-probs", action="store_true", help="also output the class log-probabilities")
    p.add_argument("--opset", type=int, default=ExportConfig.opset, help="ONNX opset (17 or newer)")
    p.add_argument("--json", action="store_true", help="print the report as one JSON line")
    return p


def export_graph_model_main(argv: Sequence[str]) -> int:
    """``vpr-export`` for a ``vpr-train`` checkpoint."""
    p = build_parser()
    args = p.parse_args(argv)
    if args.opset < 17:
        p.error(f"--opset must be 17 or newer, got {args.opset}")
    cfg = ExportConfig(opset=args.opset, log_probs=args.log_probs, int8=args.int8)
    return report_cli(
        "vpr-export", lambda: export_model(args.checkpoint, args.out, cfg, args.graphs, args.ensemble), args.json, 22
    )


#: ``vpr-export``'s exporter of each checkpoint format (``checkpoint_format``); each takes the whole
#: command line, with its own flags.
EXPORTERS: dict[str, Callable[[Sequence[str]], int]] = {
    CHECKPOINT_FORMAT: export_graph_model_main,
    SEGMENTER_CHECKPOINT: export_segmenter_main,
}


def main(argv: list[str] | None = None) -> int:
    """``vpr-export``: read the checkpoint named on the command line and hand the command line to the
    exporter of its format (``EXPORTERS``)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)  # the graph model's flags include every exporter's
    try:
        fmt = checkpoint_format(read_checkpoint(args.checkpoint))
        if fmt not in EXPORTERS:
            known = ", ".join(map(repr, EXPORTERS))
            raise ValueError(f"{args.checkpoint} is a checkpoint of format {fmt!r}; vpr-export knows {known}")
    except (ValueError, FileNotFoundError) as exc:
        print(f"vpr-export: error: {exc}", file=sys.stderr)
        return 2
    return EXPORTERS[fmt](argv)


if __name__ == "__main__":
    raise SystemExit(main())
