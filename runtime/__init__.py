"""The lean runtime: imports only numpy, OpenCV and onnxruntime (never torch).

Modules:
    classes  the project's semantic class table and mappings from SYNTHIA and AirSim/X-View.
    frame    the ``Frame`` record every data source produces.
    places   place labels from camera positions.
    readers  dataset readers: our simulator's format, SYNTHIA-SEQS, X-View AirSim.
    graph    scene graphs from semantic labels and depth (the paper's Algorithm 1).
    segmenter  ONNX semantic segmentation: RGB(-D) to labels, for frames that come without them;
             ``segmenter_info`` reads what it needs of a model (its metadata, or a ``class_map`` file).
    embedder the ONNX model (from ``vpr-export``) on onnxruntime; ``onnx_model`` opens the sessions of both.
    placedb  the in-memory place database (``places.npz``).
    recognizer  frame -> graph -> embedding -> matches; ``db_cli`` is ``vpr-db``.

The package ships a default model, a default segmenter and a demo database (``default_model_path()``,
``default_segmenter_path()``, ``default_db_path()``); ``docs/default-model.md`` tells how they were made.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

_DATA = Path(__file__).resolve().parent / "data"

#: Environment variables that set the threads of numpy's BLAS and OpenMP libraries; read once, when numpy
#: is first imported, so set them before that (this module imports only the standard library).
THREAD_VARIABLES = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "NUMEXPR_NUM_THREADS",
)


def code_version() -> str:
    """The installed graphvpr version (written into datasets, graph files and checkpoints)."""
    try:
        return version("graphvpr")
    except PackageNotFoundError:
        return "unknown"


def _shipped(name: str, what: str) -> Path:
    path = _DATA / name
    if not path.is_file():
        raise FileNotFoundError(
            f"the shipped {what} is missing ({path}); docs/default-model.md tells how to rebuild it"
        )
    return path


def default_model_path() -> Path:
    """The shipped default model (ONNX, from ``vpr-export``)."""
    return _shipped("default.onnx", "default model")


def default_db_path() -> Path:
    """The shipped demo place database, built with the default model from the ``tiny`` world's
    ``day``/``forward`` traversal (``vpr-sim --preset tiny --seed 1``)."""
    return _shipped("places.npz", "demo place database")


def default_segmenter_path() -> Path:
    """The shipped default segmenter (ONNX, from ``vpr-train-seg`` and ``vpr-export``)."""
    return _shipped("segmenter.onnx", "default segmenter")
