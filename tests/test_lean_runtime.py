"""The lean runtime and the service import no torch, and only the libraries the design card allows."""

import json
import subprocess
import sys

ALLOWED = {"numpy", "cv2", "onnxruntime", "zmq", "tqdm", "vpr"}

PROBE = r"""
import importlib, json, pkgutil, sys

class BlockTorch:
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            raise ImportError("torch is blocked: the lean runtime must not import it")
        return None

sys.meta_path.insert(0, BlockTorch())
before = set(sys.modules)
import vpr.runtime, vpr.service
names = []
for pkg in (vpr.runtime, vpr.service):
    names.append(pkg.__name__)
    for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
        importlib.import_module(m.name)
        names.append(m.name)
top = {m.split(".")[0] for m in set(sys.modules) - before}
third = sorted(t for t in top if t not in sys.stdlib_module_names and not t.startswith("_"))
print(json.dumps({"modules": names, "third_party": third, "torch": "torch" in sys.modules}))
"""


def test_runtime_and_service_never_import_torch():
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=120, check=False)
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report["torch"] is False
    assert "vpr.runtime.readers.synthia" in report["modules"]  # the walk really imported the runtime
    extra = set(report["third_party"]) - ALLOWED
    assert not extra, f"the lean runtime imports {sorted(extra)}; allowed: {sorted(ALLOWED)}"
