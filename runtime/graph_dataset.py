"""Graph datasets: the graphs of every frame of a dataset, in one ``.npz`` file (format
``graphvpr-graphs``, version 1; specified in ``docs/graph-contract.md``), and their Table-1 summary.

``build_graph_dataset(dataset, out, config)`` builds them in parallel over processes with a progress
bar and returns the file it wrote; ``GraphDataset.load(path)`` reads it back (``allow_pickle=False``:
nothing in the file is executable).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vpr.runtime.classes import class_table_json
from vpr.runtime.files import atomic_path, check_format, read_npz
from vpr.runtime.graph import GraphConfig, SceneGraph, build_graph, feature_names
from vpr.runtime.readers import Dataset, open_dataset
from vpr.runtime.readers.base import world_offsets, world_prefix
from vpr.runtime.segmenter import Segmenter

FORMAT_NAME = "graphvpr-graphs"
FORMAT_VERSION = 1
CHUNK = 32


@dataclass(frozen=True)
class GraphRecord:
    """Which frame a graph comes from."""

    place: int
    sequence: str
    condition: str
    camera: str
    frame_index: int
    source: str


def graph_of_frame(
    dataset: Dataset, i: int, config: GraphConfig, segmenter: Segmenter | None = None
) -> tuple[SceneGraph, GraphRecord]:
    """The graph of frame ``i``: of the segmenter's labels when a segmenter is given, else of the frame's
    own label image."""
    frame = dataset[i]
    if segmenter is not None:
        labels = segmenter.segment(frame.rgb, frame.depth)
    elif frame.labels is None:
        raise ValueError(f"{frame.meta.source}: the frame has no label image; graphs need labels (or --segmenter)")
    else:
        labels = frame.labels
    g = build_graph(labels, frame.depth, frame.intrinsics, config)
    m = frame.meta
    return g, GraphRecord(m.place, m.sequence, m.condition, m.camera, m.index, m.source)


_WORKER: dict[str, object] = {}


def _init_worker(dataset: Dataset, config: GraphConfig, segmenter: str | None = None) -> None:
    import cv2

    cv2.setNumThreads(1)
    _WORKER["dataset"], _WORKER["config"] = dataset, config
    _WORKER["segmenter"] = None if segmenter is None else Segmenter(segmenter, threads=1)


def _build_chunk(indices: list[int]) -> list[tuple[int, SceneGraph, GraphRecord]]:
    ds, cfg, seg = _WORKER["dataset"], _WORKER["config"], _WORKER["segmenter"]
    return [(i, *graph_of_frame(ds, i, cfg, seg)) for i in indices]  # type: ignore[arg-type]


def build_graph_dataset(
    dataset: Dataset | str | Path,
    out: str | Path,
    config: GraphConfig,
    workers: int | None = None,
    progress: bool = True,
    segmenter: str | Path | None = None,
) -> Path:
    """Build the graph of every frame of ``dataset`` and write them to ``out`` (``.npz``); returns ``out``.
    With ``segmenter`` (an ONNX file, ``docs/segmenter.md``) every graph is built from its labels instead
    of the dataset's label images (a model trained on such graphs sees what the runtime gives it on
    RGB-D-only frames); the file records the segmenter's id in ``labels``."""
    ds = dataset if isinstance(dataset, Dataset) else open_dataset(dataset)
    if len(ds) == 0:
        raise ValueError(f"{ds.root}: no frames to build graphs of (check the filters)")
    out = Path(out)
    if out.suffix != ".npz":
        raise ValueError(f"the graph dataset file must end in .npz, got {out}")
    chunks = [list(range(s, min(s + CHUNK, len(ds)))) for s in range(0, len(ds), CHUNK)]
    results: list[tuple[SceneGraph, GraphRecord] | None] = [None] * len(ds)
    workers = workers or os.cpu_count() or 1
    seg_path = None if segmenter is None else str(segmenter)
    labels = "frame" if seg_path is None else f"segmenter {Segmenter(seg_path).info.model_id}"  # checks it early
    bar = tqdm(total=len(ds), desc="graphs", unit="frame", disable=not progress)
    if workers == 1:
        _init_worker(ds, config, seg_path)
        done = map(_build_chunk, chunks)
        pool = None
    else:
        pool = mp.get_context("spawn").Pool(workers, initializer=_init_worker, initargs=(ds, config, seg_path))
        done = pool.imap_unordered(_build_chunk, chunks)
    try:
        for chunk in done:
            for i, g, rec in chunk:
                results[i] = (g, rec)
            bar.update(len(chunk))
    finally:
        if pool is not None:
            pool.close()
            pool.join()
        bar.close()
    graphs = [r[0] for r in results if r is not None]
    records = [r[1] for r in results if r is not None]
    assert len(graphs) == len(ds)
    write_graphs(out, graphs, records, config, source=str(ds.root), source_format=type(ds).__name__, labels=labels)
    return out


def write_graphs(
    out: Path,
    graphs: list[SceneGraph],
    records: list[GraphRecord],
    config: GraphConfig,
    source: str,
    source_format: str,
    labels: str = "frame",
) -> Path:
    node_ptr = np.concatenate(([0], np.cumsum([g.num_nodes for g in graphs]))).astype(np.int64)
    edge_ptr = np.concatenate(([0], np.cumsum([g.num_edges for g in graphs]))).astype(np.int64)
    f = config.num_features

    def cat(name: str, shape: tuple[int, ...], dtype: type) -> np.ndarray:
        parts = [getattr(g, name) for g in graphs]
        return np.concatenate(parts).astype(dtype) if parts else np.zeros((0, *shape), dtype)

    arrays = {
        "format": np.array(FORMAT_NAME),
        "format_version": np.array(FORMAT_VERSION),
        "config": np.array(json.dumps(config.to_json(), sort_keys=True)),
        "feature_names": np.array(feature_names(config)),
        "classes": np.array(json.dumps(class_table_json())),
        "source": np.array(source),
        "source_format": np.array(source_format),
        "labels": np.array(labels),  # "frame" (the dataset's label images) or "segmenter <id>"
        "node_ptr": node_ptr,
        "edge_ptr": edge_ptr,
        "features": cat("features", (f,), np.float32).reshape(-1, f),
        "node_labels": cat("labels", (), np.uint8),
        "node_uv": cat("uv", (2,), np.float32).reshape(-1, 2),
        "node_xyz": cat("xyz", (3,), np.float32).reshape(-1, 3),
        "node_boxes": cat("boxes", (4,), np.int32).reshape(-1, 4),
        "node_areas": cat("areas", (), np.int32),
        "node_contour_areas": cat("contour_areas", (), np.float32),
        "edges": cat("edges", (2,), np.int32).reshape(-1, 2),
        "image_size": np.array([g.image_size for g in graphs], dtype=np.int32).reshape(-1, 2),
        "dropped": np.array([g.dropped for g in graphs], dtype=np.int32),
        "place": np.array([r.place for r in records], dtype=np.int64),
        "sequence": np.array([r.sequence for r in records], dtype=str),
        "condition": np.array([r.condition for r in records], dtype=str),
        "camera": np.array([r.camera for r in records], dtype=str),
        "frame_index": np.array([r.frame_index for r in records], dtype=np.int64),
        "frame_source": np.array([r.source for r in records], dtype=str),
    }
    with atomic_path(out, suffix=".npz") as tmp:
        np.savez_compressed(tmp, **arrays)
    return out


#: graph files as ``GraphDataset.load_many`` takes them: one file, or a list of worlds, each a file or a list
#: of one world's files from several label sources
GraphFiles = str | Path | Sequence[str | Path | Sequence[str | Path]]


def graph_files(text: str) -> Path | tuple[Path, ...]:
    """A command line's graph-file argument: a file, or ``A.npz+B.npz``, one world's files from several
    label sources (``GraphDataset.union``; a file whose name holds ``+`` is that file)."""
    if "+" not in text or Path(text).exists():
        return Path(text)
    return tuple(Path(t) for t in text.split("+"))


#: the arrays of a graph file with one row per graph (besides place, frame_index and sequence) and per node
_PER_GRAPH = ("image_size", "dropped", "camera", "condition", "frame_source")
_PER_NODE = ("features", "node_labels", "node_uv", "node_xyz", "node_boxes", "node_areas", "node_contour_areas")


def _check_settings(parts: list[GraphDataset]) -> None:
    """Files joined into one dataset must share the graph settings (``GraphConfig``)."""
    for gd in parts[1:]:
        if gd.config != parts[0].config:
            raise ValueError(f"{gd.path} was built with other graph settings than {parts[0].path}: {gd.config}")


def _pointers(parts: list[GraphDataset]) -> dict[str, np.ndarray]:
    """``node_ptr`` and ``edge_ptr`` of the files' graphs one after another."""
    return {
        ptr: np.concatenate(([0], np.cumsum(np.concatenate([getattr(gd, n) for gd in parts])))).astype(np.int64)
        for ptr, n in (("node_ptr", "num_nodes"), ("edge_ptr", "num_edges"))
    }


class GraphDataset:
    """A ``graphvpr-graphs`` file, read back. ``ds[i]`` is the ``SceneGraph`` of graph ``i``."""

    def __init__(self, arrays: dict[str, np.ndarray], path: Path) -> None:
        self.path = path
        self._a = arrays
        self.config = GraphConfig.from_json(json.loads(str(arrays["config"])))
        self.feature_names = [str(x) for x in arrays["feature_names"]]
        self.place = arrays["place"]
        self.sequence = arrays["sequence"]
        self.condition = arrays["condition"]
        self.camera = arrays["camera"]
        self.frame_index = arrays["frame_index"]
        #: where the node labels came from: "frame" (label images) or "segmenter <id>" (files of older
        #: versions have no such field: label images)
        self.labels = str(arrays["labels"]) if "labels" in arrays else "frame"
        #: which file (world) of a ``concat`` each graph came from; 0 for one file
        self.world = arrays["world"] if "world" in arrays else np.zeros(len(self.place), np.int64)

    @classmethod
    def load_many(cls, paths: GraphFiles) -> GraphDataset:
        """One graph file, or several joined as separate worlds (``concat``); an item that is itself a list
        of files is one world's graphs from several label sources (``union``)."""
        if isinstance(paths, str | Path):
            return cls.load(paths)
        return cls.concat(
            [cls.load(p) if isinstance(p, str | Path) else cls.union([cls.load(q) for q in p]) for p in paths]
        )

    @classmethod
    def load(cls, path: str | Path) -> GraphDataset:
        path = Path(path)
        arrays = read_npz(path, "graph dataset", " (vpr-graphs writes them)")
        version = arrays.get("format_version")
        meta = {"format": str(arrays.get("format", "")), "format_version": None if version is None else int(version)}
        check_format(meta, path, FORMAT_NAME, FORMAT_VERSION)
        return cls(arrays, path)

    @classmethod
    def union(cls, parts: list[GraphDataset]) -> GraphDataset:
        """One world's graphs from several label sources as one world: the files hold the graphs of the
        same frames (same places, route positions, sequences, cameras and conditions, in the same order)
        from different labels, for example of two segmenters. Place ids and route positions are kept, so
        the versions of a frame are one place and fall into one split; sequence names get the source's
        number (``l1/t00-dawn-spring``) and ``labels`` names every source, joined by `` + ``."""
        if not parts:
            raise ValueError("no graph files to join")
        if len(parts) == 1:
            return parts[0]
        _check_settings(parts)
        first = parts[0]
        for gd in parts[1:]:
            for name in ("place", "frame_index", "sequence", "camera", "condition"):
                if not np.array_equal(gd._a[name], first._a[name]):
                    raise ValueError(
                        f"{gd.path} and {first.path} are not graphs of the same frames (their {name} differ); "
                        "a union joins one world's graphs from several label sources"
                    )
        sources = [gd.labels for gd in parts]
        if len(set(sources)) != len(sources):
            raise ValueError(f"a union needs labels from different sources, got {sources}")
        a: dict[str, np.ndarray] = {k: first._a[k] for k in ("format", "format_version", "config", "feature_names")}
        a |= {k: first._a[k] for k in ("classes", "source_format", "source") if k in first._a}
        a["labels"] = np.array(" + ".join(sources))
        for k in (*_PER_GRAPH, "place", "frame_index", *_PER_NODE, "edges"):
            a[k] = np.concatenate([gd._a[k] for gd in parts])
        a["sequence"] = np.concatenate([np.char.add(f"l{i}/", gd.sequence.astype(str)) for i, gd in enumerate(parts)])
        a |= _pointers(parts)
        return cls(a, first.path)

    @classmethod
    def concat(cls, parts: list[GraphDataset]) -> GraphDataset:
        """The graphs of several files as one dataset, each file a world of its own: place ids and frame
        indices (route positions) are shifted past the previous files' so that no two worlds share a
        place or a position, and sequence names get the file's number (``w1/t00-dawn-spring``). The files
        must agree on the graph config and on where their labels came from."""
        if not parts:
            raise ValueError("no graph files to join")
        if len(parts) == 1:
            return parts[0]
        _check_settings(parts)
        first = parts[0]
        for gd in parts:
            if gd.labels != first.labels:
                raise ValueError(f"{gd.path} has labels from {gd.labels!r}, {first.path} from {first.labels!r}")
            if (gd.place < 0).any():
                raise ValueError(f"{gd.path}: some graphs have no place id (-1); worlds are joined by place")
        a: dict[str, np.ndarray] = {k: first._a[k] for k in ("format", "format_version", "config", "feature_names")}
        a |= {k: first._a[k] for k in ("classes", "source_format") if k in first._a}
        a["labels"] = np.array(first.labels)
        a["source"] = np.array(" + ".join(str(gd._a["source"]) for gd in parts))
        for k in (*_PER_GRAPH, *_PER_NODE, "edges"):
            a[k] = np.concatenate([gd._a[k] for gd in parts])
        place_off = world_offsets([int(gd.place.max(initial=-1)) for gd in parts])
        pos_off = world_offsets([int(gd.frame_index.max(initial=-1)) for gd in parts])
        a["place"] = np.concatenate([gd.place + o for gd, o in zip(parts, place_off, strict=True)])
        a["frame_index"] = np.concatenate([gd.frame_index + o for gd, o in zip(parts, pos_off, strict=True)])
        a["sequence"] = np.concatenate(
            [np.char.add(world_prefix(w), gd.sequence.astype(str)) for w, gd in enumerate(parts)]
        )
        a["world"] = np.concatenate([np.full(len(gd), w, np.int64) for w, gd in enumerate(parts)])
        a |= _pointers(parts)
        return cls(a, first.path)

    def __len__(self) -> int:
        return len(self.place)

    def __getitem__(self, i: int) -> SceneGraph:
        a = self._a
        if not -len(self) <= i < len(self):
            raise IndexError(f"graph {i} out of range (0..{len(self) - 1})")
        i %= len(self)
        n0, n1 = a["node_ptr"][i], a["node_ptr"][i + 1]
        e0, e1 = a["edge_ptr"][i], a["edge_ptr"][i + 1]
        return SceneGraph(
            labels=a["node_labels"][n0:n1],
            uv=a["node_uv"][n0:n1],
            xyz=a["node_xyz"][n0:n1],
            boxes=a["node_boxes"][n0:n1],
            areas=a["node_areas"][n0:n1],
            contour_areas=a["node_contour_areas"][n0:n1],
            edges=a["edges"][e0:e1],
            features=a["features"][n0:n1],
            image_size=tuple(int(v) for v in a["image_size"][i]),
            config=self.config,
            dropped=int(a["dropped"][i]),
        )

    @property
    def num_nodes(self) -> np.ndarray:
        return np.diff(self._a["node_ptr"])

    @property
    def num_edges(self) -> np.ndarray:
        return np.diff(self._a["edge_ptr"])

    def table1(self) -> dict[str, object]:
        """The paper's Table 1 for these graphs."""
        per_place = Counter(int(p) for p in self.place)
        counts = sorted(per_place.values())
        return {
            "graphs": len(self),
            "classes": len(per_place),
            "class_imbalance": bool(counts and counts[-1] > counts[0]),
            "graphs_per_class": (counts[0], counts[-1]) if counts else (0, 0),
            "mean_nodes": float(self.num_nodes.mean()) if len(self) else 0.0,
            "mean_edges": float(self.num_edges.mean()) if len(self) else 0.0,
            "graphs_truncated_to_kmax": int((self._a["dropped"] > 0).sum()),
        }

    def summary(self) -> str:
        t = self.table1()
        lo, hi = t["graphs_per_class"]
        lines = [
            f"graph dataset   {self.path}",
            f"number of graphs            {t['graphs']}",
            f"number of classes (places)  {t['classes']}",
            f"class imbalance             {'yes' if t['class_imbalance'] else 'no'} ({lo}..{hi} graphs per class)",
            f"average nodes per graph     {t['mean_nodes']:.2f}",
            f"average edges per graph     {t['mean_edges']:.2f}",
            f"graphs cut to kmax          {t['graphs_truncated_to_kmax']} (kmax {self.config.kmax})",
            f"features                    {len(self.feature_names)} ({self.config.features})",
        ]
        conds = Counter(zip((str(c) for c in self.condition), (str(c) for c in self.camera), strict=True))
        lines.append(
            "graphs per condition/camera " + ", ".join(f"{c or '-'}/{k}: {n}" for (c, k), n in sorted(conds.items()))
        )
        return "\n".join(lines)
