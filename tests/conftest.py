"""Shared test helpers: where the shared/ folder (the real SYNTHIA frame) is, the tiny worlds and models,
and a fresh interpreter in which torch cannot be imported (``without_torch``)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SYNTHIA_LABELS = "SYNTHIA-SEQS-05-SPRING/GT/LABELS/Stereo_Left/Omni_F/000000.png"


def pytest_configure(config: pytest.Config) -> None:
    """Under pytest-xdist (``-n``, pyproject's addopts) each worker is one of the processes that share the
    cores: one thread each for torch, OpenMP and OpenBLAS, in the worker and the commands it starts (each
    would start a thread per core, and the workers would oversubscribe the cores). Set before any test
    module imports torch; a variable the caller set is kept."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        from vpr.runtime import THREAD_VARIABLES  # standard library only: numpy is not loaded yet

        for name in THREAD_VARIABLES:
            os.environ.setdefault(name, "1")


#: Python source that makes every import of torch fail; ``without_torch`` runs it before a probe.
BLOCK_TORCH = """
import sys

class _BlockTorch:
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            raise ImportError("torch is blocked: the lean runtime must not import it")
        return None

sys.meta_path.insert(0, _BlockTorch())
"""


@pytest.fixture
def without_torch():
    """``run(code, *args, timeout=300)``: run Python ``code`` (``sys.argv[1:]`` = ``args``) in a fresh
    interpreter where importing torch raises ImportError; asserts it exits 0 and returns its last line of
    output."""

    def run(code: str, *args: object, timeout: float = 300) -> str:
        argv = [sys.executable, "-c", BLOCK_TORCH + code, *map(str, args)]
        out = subprocess.run(argv, capture_output=True, text=True, timeout=timeout, check=False)
        assert out.returncode == 0, out.stderr
        return out.stdout.strip().splitlines()[-1]

    return run


def shared_dir() -> Path:
    """``$VPR_SHARED`` or ``<repo>/../shared`` (CI puts a copy of shared/ beside the clone)."""
    env = os.environ.get("VPR_SHARED")
    return Path(env) if env else REPO / ".." / "shared"


@pytest.fixture
def paper_text() -> str:
    """The paper's text (shared/paper), or a skip where it is not available."""
    path = shared_dir() / "paper" / "gsap-vpr-remote-sensing-2021.txt"
    if not path.is_file():
        pytest.skip(f"the paper's text is not available at {path} (set VPR_SHARED to the shared folder)")
    return path.read_text()


@pytest.fixture
def synthia_label_file() -> Path:
    path = shared_dir() / "fixtures" / "synthia" / SYNTHIA_LABELS
    if not path.is_file():
        pytest.skip(f"the real SYNTHIA frame is not available at {path} (set VPR_SHARED to the shared folder)")
    return path


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory) -> Path:
    """The `tiny` synthetic dataset (seed 1), made once per test session."""
    pytest.importorskip("embreex")
    from vpr.sim.config import preset
    from vpr.sim.generate import generate_dataset

    return generate_dataset(
        preset("tiny", seed=1), tmp_path_factory.mktemp("world") / "tiny", workers=1, progress=False
    )


@pytest.fixture(scope="session")
def tiny_recordings(tiny_world, tmp_path_factory):
    """``make(to)``: the tiny world's day and night forward traversals as recordings written by ``vpr-data
    convert --to TO`` (``tum``, ``rosbag2``), ``{"day": path, "night": path}``, made once per format."""
    from vpr.runtime.readers.cli import main as data_main

    made: dict[str, dict[str, Path]] = {}

    def make(to: str) -> dict[str, Path]:
        if to not in made:
            root = tmp_path_factory.mktemp(to)
            made[to] = {condition: root / f"{to}-{condition}" for condition in ("day", "night")}
            for condition, out in made[to].items():
                argv = ["convert", str(tiny_world), "--to", to, str(out), "--quiet"]
                assert data_main([*argv, "--condition", condition, "--camera", "forward"]) == 0
        return made[to]

    return make


@pytest.fixture(scope="session")
def tiny_dense_graphs(tmp_path_factory) -> Path:
    """Graphs of the `tiny` world driven with a frame every metre (160 frames): enough positions for a
    6:2:2 split. Made once per test session."""
    pytest.importorskip("embreex")
    pytest.importorskip("torch")
    from vpr.runtime.graph import GraphConfig
    from vpr.runtime.graph_dataset import build_graph_dataset
    from vpr.sim.config import preset
    from vpr.sim.generate import generate_dataset

    root = tmp_path_factory.mktemp("dense")
    ds = generate_dataset(preset("tiny", seed=1, frame_step=1.0), root / "world", workers=2, progress=False)
    return build_graph_dataset(ds, root / "graphs.npz", GraphConfig(kmax=50), workers=1, progress=False)


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory, tiny_dense_graphs) -> Path:
    """A small GSAP model trained briefly on the dense tiny graphs (kmax 50, hidden 32, GRU 8)."""
    from vpr.models.train import TrainConfig, train

    cfg = TrainConfig(kmax=50, hidden=32, gru_size=8, embedding_dim=32, epochs=4, patience=4)
    return train(tiny_dense_graphs, tmp_path_factory.mktemp("ckpt") / "run", cfg, progress=False)


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory, tiny_checkpoint, tiny_dense_graphs) -> Path:
    """``tiny_checkpoint`` exported to ONNX (with the real-graph parity check and calibration)."""
    pytest.importorskip("onnxscript")
    from vpr.export.exporter import export_model

    out = tmp_path_factory.mktemp("onnx") / "model.onnx"
    return export_model(tiny_checkpoint, out, graphs=tiny_dense_graphs).path


@pytest.fixture(scope="session")
def tiny_rgbd_world(tmp_path_factory) -> Path:
    """The `tiny` world (seed 1) written RGB-D only (``vpr-sim --no-labels``): no label images."""
    pytest.importorskip("embreex")
    from vpr.sim.config import preset
    from vpr.sim.generate import generate_dataset

    return generate_dataset(
        preset("tiny", seed=1, labels=False), tmp_path_factory.mktemp("rgbd") / "tiny", workers=1, progress=False
    )


@pytest.fixture(scope="session")
def tiny_segmenter(tmp_path_factory, tiny_world) -> Path:
    """A tiny RGB-D segmenter trained for one epoch on the tiny world, exported to ONNX."""
    pytest.importorskip("torch")
    pytest.importorskip("onnxscript")
    from vpr.export.segmenter import export_segmenter
    from vpr.models.seg_config import SegTrainConfig
    from vpr.models.train_seg import train_segmenter

    root = tmp_path_factory.mktemp("seg")
    cfg = SegTrainConfig(
        preset="tiny", input="rgbd", epochs=1, batch_size=4, crop_width=96, crop_height=64, threads=1, val_frames=2
    )
    return export_segmenter(train_segmenter(tiny_world, root / "run", cfg, progress=False), root / "seg.onnx").path
