"""The ONNX embedder of the lean runtime: scene graphs in, unit-length embeddings out.

The model file comes from ``vpr-export``; its inputs and outputs follow ``docs/graph-contract.md``
(``features [B, kmax, F]`` float32, ``mask [B, kmax]`` float32, ``adjacency [B, kmax, kmax]`` float32 ->
``embedding [B, D]``), and all the runtime needs rides in its metadata (``ModelInfo``): kmax, the feature
columns, the graph config the graphs must be built with, the model id, the match-score calibration.

    emb = Embedder("model.onnx", threads=1)
    graph = build_graph(labels, depth, intrinsics, emb.graph_config)
    vectors = emb.embed([graph])  # (1, D) float32, unit length

Imports numpy and onnxruntime only.

.. warning::
    Floating-point mode: creating the embedder flushes denormal floats to zero on the creating thread, for
    good (``vpr.runtime.onnx_model``'s warning says what that means and which thread to create it on).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from vpr.runtime.frame import Intrinsics
from vpr.runtime.graph import GraphConfig, SceneGraph, feature_names, pad_batch
from vpr.runtime.json_fields import check_format_fields
from vpr.runtime.onnx_model import METADATA_KEY, InfoField, open_session, read_metadata
from vpr.runtime.turn import Lens, TurnColumns, turn_graphs

# METADATA_KEY and open_session are imported from here by the export side, the benchmarks and tests.
__all__ = [
    "KNOWN_MODEL_VERSIONS",
    "METADATA_KEY",
    "MODEL_FORMAT",
    "MODEL_FORMAT_VERSION",
    "Embedder",
    "ModelInfo",
    "open_session",
]

MODEL_FORMAT = "graphvpr-onnx"
MODEL_FORMAT_VERSION = 1
KNOWN_MODEL_VERSIONS = (1,)
#: The errors for metadata of another format or version (``check_format_fields``).
_FORMAT_ERRORS = (
    "{where} is not a graphvpr model (format {raw!r}, expected {expected!r})",
    "{where} has model format version {raw!r}; this runtime reads {reads}: upgrade graphvpr",
)
#: Graph-config fields that change what a graph's features mean: a graph built with other values does
#: not fit the model (``kmax`` and ``features`` are handled by truncation and column selection).
_GRAPH_FIELDS = ("min_blob_area", "max_edge_distance", "ignore_labels", "no_depth", "xyz_scale")


@dataclass(frozen=True)
class ModelInfo:
    """What ``vpr-export`` wrote into the model file."""

    model_id: str
    kmax: int
    feature_names: tuple[str, ...]
    graph_config: GraphConfig
    embedding_dim: int
    outputs: tuple[str, ...]
    quantization: str
    code_version: str
    calibration: dict | None  # {"a", "b"} of ``metrics.match_probability``, or None
    raw: dict  # the whole metadata document

    @classmethod
    def from_metadata(cls, meta: dict, where: str = "model") -> ModelInfo:
        check_format_fields(meta, where, MODEL_FORMAT, KNOWN_MODEL_VERSIONS, _FORMAT_ERRORS)
        try:
            kmax = int(meta["kmax"])
            graph_config = GraphConfig.from_json(meta["graph_config"])
            return cls(
                model_id=str(meta["model_id"]),
                kmax=kmax,
                feature_names=tuple(meta["feature_names"]),
                graph_config=replace(graph_config, kmax=kmax),
                embedding_dim=int(meta["embedding_dim"]),
                outputs=tuple(meta["outputs"]),
                quantization=str(meta.get("quantization", "fp32")),
                code_version=str(meta.get("code_version", "unknown")),
                calibration=meta.get("calibration"),
                raw=meta,
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(
                f"{where} has incomplete graphvpr metadata ({exc!r}); export it again with vpr-export"
            ) from exc


class Embedder:
    """An ONNX model from ``vpr-export`` on onnxruntime's CPU provider.

    Args:
        model: the ``.onnx`` file.
        threads: onnxruntime intra-op threads (1 suits a robot board that runs other work;
            ``bench/runtime.py`` compares 1 and 2).
    """

    def __init__(self, model: str | Path, threads: int = 1) -> None:
        path = Path(model)
        if not path.is_file():
            raise FileNotFoundError(f"model file not found: {path}")
        if threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        self.session = open_session(path, threads)
        meta = read_metadata(self.session, path)
        if meta is None:
            raise ValueError(f"{path} has no graphvpr metadata: export the model with vpr-export")
        self.path = path
        self.threads = threads
        self.info = ModelInfo.from_metadata(meta, str(path))
        self._check_io()
        self._columns: dict[tuple[str, ...], list[int]] = {}

    def _check_io(self) -> None:
        inputs = {i.name: i.shape for i in self.session.get_inputs()}
        k, f = self.info.kmax, len(self.info.feature_names)
        want = {"features": [k, f], "mask": [k], "adjacency": [k, k]}
        for name, tail in want.items():
            shape = inputs.get(name)
            if shape is None or list(shape[1:]) != tail:
                dims = ", ".join(map(str, tail))
                raise ValueError(f"{self.path}: input {name!r} is {shape}, but its metadata says [batch, {dims}]")
        outputs = [o.name for o in self.session.get_outputs()]
        if "embedding" not in outputs:
            raise ValueError(f"{self.path} has no 'embedding' output (outputs: {outputs})")

    model_id = InfoField()
    kmax = InfoField()
    dim = InfoField("embedding_dim", "The embedding's length D.")
    graph_config = InfoField(doc="Build graphs with this config (``build_graph(..., embedder.graph_config)``).")

    def columns_for(self, config: GraphConfig) -> list[int]:
        """Which feature columns of graphs built with ``config`` the model reads, in its order."""
        bad = [
            f"{f}={getattr(config, f)!r} (model: {getattr(self.graph_config, f)!r})"
            for f in _GRAPH_FIELDS
            if getattr(config, f) != getattr(self.graph_config, f)
        ]
        if bad:
            raise ValueError(
                f"the graph was built with another graph config than the model's: {', '.join(bad)}; "
                "build graphs with Embedder.graph_config"
            )
        have = tuple(feature_names(config))
        if have not in self._columns:
            missing = [n for n in self.info.feature_names if n not in have]
            if missing:
                raise ValueError(
                    f"the graph's {config.features!r} features lack {', '.join(missing)}, which the model reads"
                )
            self._columns[have] = [have.index(n) for n in self.info.feature_names]
        return self._columns[have]

    def pad(self, graphs: Sequence[SceneGraph]) -> dict[str, np.ndarray]:
        """The model inputs of ``graphs`` (``docs/graph-contract.md``), the largest ``kmax`` nodes of each."""
        for b, g in enumerate(graphs):
            if not isinstance(g, SceneGraph):
                raise ValueError(f"graph {b} is a {type(g).__name__}, not a SceneGraph")
        if not graphs:
            return pad_batch([], self.kmax, range(len(self.info.feature_names)))
        cols = [self.columns_for(g.config) for g in graphs]
        if all(c == cols[0] for c in cols):  # the usual batch: one graph config, one column order
            return pad_batch(graphs, self.kmax, cols[0])
        parts = [pad_batch([g], self.kmax, c) for g, c in zip(graphs, cols, strict=True)]
        return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}

    def embed_padded(self, features: np.ndarray, mask: np.ndarray, adjacency: np.ndarray) -> np.ndarray:
        """Embeddings [B, D] of already padded inputs."""
        return self.session.run(["embedding"], {"features": features, "mask": mask, "adjacency": adjacency})[0]

    def embed_turned(self, graph: SceneGraph, turns: Sequence[float], intrinsics: Intrinsics) -> np.ndarray:
        """Embeddings [T, D] of ``graph`` as seen from its camera (``intrinsics``) turned by each of ``turns``
        degrees, left positive (``vpr.runtime.turn``): a place database's turned views.

        Raises:
            ValueError: if the model's features do not move when the camera turns (``invariant``).
        """
        cols = TurnColumns.of(self.info.feature_names)
        if not cols.moves:
            raise ValueError(
                f"model {self.model_id}'s features ({self.graph_config.features}) do not move when the camera "
                "turns: turned views would repeat the embedding; build the database without turns"
            )
        p = self.pad([graph])
        t = len(turns)
        x, m, a = turn_graphs(
            np.repeat(p["features"], t, 0),
            np.repeat(p["mask"], t, 0),
            np.repeat(p["adjacency"], t, 0),
            np.radians(np.asarray(turns, np.float64)),
            cols,
            Lens.of_intrinsics(intrinsics, graph.image_size),
        )
        return self.embed_padded(x, m, a)

    def embed(self, graphs: SceneGraph | Sequence[SceneGraph], batch_size: int = 64) -> np.ndarray:
        """Unit-length embeddings [N, D] float32 of one or many graphs."""
        if isinstance(graphs, SceneGraph):
            graphs = [graphs]
        graphs = list(graphs)
        if not graphs:
            return np.zeros((0, self.dim), np.float32)
        out = []
        for s in range(0, len(graphs), batch_size):
            out.append(self.embed_padded(**self.pad(graphs[s : s + batch_size])))
        return np.concatenate(out)
