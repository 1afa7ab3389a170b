"""The lean runtime: imports only numpy, OpenCV and onnxruntime (never torch).

Modules:
    classes  the project's semantic class table and mappings from SYNTHIA and AirSim/X-View.
    frame    the ``Frame`` record every data source produces.
    places   place labels from camera positions.
    readers  dataset readers: our simulator's format, SYNTHIA-SEQS, X-View AirSim.
"""

from importlib.metadata import PackageNotFoundError, version


def code_version() -> str:
    """The installed graphvpr version (written into datasets, graph files and checkpoints)."""
    try:
        return version("graphvpr")
    except PackageNotFoundError:
        return "unknown"
