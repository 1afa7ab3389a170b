"""The lean runtime and the service import no torch, and only the libraries the design card allows."""

import json
import subprocess
import sys

import pytest

# The embedding path: numpy, OpenCV, onnxruntime (and tqdm's progress bars). The service adds ZeroMQ and
# msgspec, its declared wire protocol (msgspec pulls typing_extensions on Pythons before 3.12).
ALLOWED = {
    "vpr.runtime": {"numpy", "cv2", "onnxruntime", "tqdm", "vpr"},
    "vpr.service": {"numpy", "cv2", "onnxruntime", "tqdm", "vpr", "zmq", "msgspec", "typing_extensions"},
}

PROBE = r"""
import importlib, json, pkgutil, sys

before = set(sys.modules)
pkg = importlib.import_module(sys.argv[1])
names = [pkg.__name__]
for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
    importlib.import_module(m.name)
    names.append(m.name)
top = {m.split(".")[0] for m in set(sys.modules) - before}
# cython_runtime: a module object Cython's extension modules (pyzmq's) put in sys.modules, not a package
third = sorted(t for t in top if t not in sys.stdlib_module_names and not t.startswith("_") and t != "cython_runtime")
print(json.dumps({"modules": names, "third_party": third, "torch": "torch" in sys.modules}))
"""


@pytest.mark.parametrize(
    ("package", "sample"), [("vpr.runtime", "vpr.runtime.readers.synthia"), ("vpr.service", "vpr.service.schema")]
)
def test_runtime_and_service_never_import_torch(without_torch, package, sample):
    report = json.loads(without_torch(PROBE, package, timeout=120))
    assert report["torch"] is False
    assert sample in report["modules"]  # the walk really imported the package
    extra = set(report["third_party"]) - ALLOWED[package]
    assert not extra, f"{package} imports {sorted(extra)}; allowed: {sorted(ALLOWED[package])}"


E2E = r"""
import json, sys
from vpr.runtime.db_cli import build_db
from vpr.runtime.embedder import Embedder
from vpr.runtime.placedb import PlaceDB
from vpr.runtime.readers import open_dataset
from vpr.runtime.recognizer import Recognizer
world, model, out = sys.argv[1:4]
path = build_db(world, out, model, progress=False)
emb = Embedder(model)
rec = Recognizer(emb, PlaceDB.load(path, model_id=emb.model_id))
ranks = []
for frame in open_dataset(world):
    r = rec.recognize(frame)
    ranks.append([m.place for m in r.matches].index(frame.meta.place) + 1)
print(json.dumps({"ranks": ranks, "entries": len(rec.db), "torch": "torch" in sys.modules}))
"""


def test_a_torch_free_runtime_builds_a_db_and_finds_every_frames_place_first(
    tiny_world, tiny_model, tmp_path, without_torch
):
    report = json.loads(without_torch(E2E, tiny_world, tiny_model, tmp_path / "places.npz"))
    assert report["torch"] is False and report["entries"] == 32
    assert report["ranks"] == [1] * 32


E2E_RGBD = r"""
import json, sys
from vpr.runtime.db_cli import build_db
from vpr.runtime.embedder import Embedder
from vpr.runtime.placedb import PlaceDB
from vpr.runtime.readers import open_dataset
from vpr.runtime.recognizer import Recognizer
from vpr.runtime.segmenter import Segmenter
world, model, seg, out = sys.argv[1:5]
path = build_db(world, out, model, progress=False, segmenter=seg)
emb = Embedder(model)
rec = Recognizer(emb, PlaceDB.load(path, model_id=emb.model_id), segmenter=Segmenter(seg))
best, sources = [], set()
for frame in open_dataset(world):
    r = rec.recognize(frame)
    best.append(r.matches[0].similarity)
    sources.add(r.labels_from)
print(json.dumps({"best": best, "sources": sorted(sources), "entries": len(rec.db), "torch": "torch" in sys.modules}))
"""


def test_a_torch_free_runtime_enrolls_and_recognises_rgbd_only_frames(
    tiny_rgbd_world, tiny_model, tiny_segmenter, tmp_path, without_torch
):
    args = (tiny_rgbd_world, tiny_model, tiny_segmenter, tmp_path / "places.npz")
    report = json.loads(without_torch(E2E_RGBD, *args))
    assert report["torch"] is False and report["entries"] == 32 and report["sources"] == ["segmenter"]
    # every frame, segmented again at query time, finds its own entry's embedding (or an equal one)
    assert min(report["best"]) > 0.9999


def test_the_client_side_does_not_import_the_server():
    probe = "import sys, vpr.service.query_cli, vpr.service.client; print('vpr.service.server' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120, check=False)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"  # vpr-query and the Client load the protocol, not the server
