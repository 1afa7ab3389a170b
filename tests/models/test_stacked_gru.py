"""``stacked_gru`` against ``torch.nn.GRU`` itself: outputs and every gradient, with and without padding,
with the compiled loops and the Python ones; the loops' build and its lock."""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys

import pytest
import torch
from torch.nn import functional as F

from vpr.models.stacked_gru import EXTENSION, build_directory, build_lock, compiled_steps, stacked_gru

# where a C++ compiler and ninja are there (CI), the loops must build: a failed build fails the test
NEEDS_COMPILER = pytest.mark.skipif(
    shutil.which("c++") is None or importlib.util.find_spec("ninja") is None,
    reason="no C++ compiler or ninja to build the compiled loops",
)
LOOPS = [pytest.param(False, id="python"), pytest.param(True, id="compiled", marks=NEEDS_COMPILER)]


def _reference(grus, xs, steps):
    """The slow reference: each GRU alone over its zero-padded sequence."""
    outs = [
        g(F.pad(x, (0, 0, 0, steps - x.shape[1])))[0].reshape(x.shape[0], -1) for g, x in zip(grus, xs, strict=True)
    ]
    return torch.cat(outs, dim=-1)


@pytest.mark.parametrize("compiled", LOOPS)
@pytest.mark.parametrize(("pools", "length", "steps"), [(3, 7, 10), (3, 10, 10), (1, 4, 9), (2, 1, 5)])
def test_outputs_and_gradients_are_nn_grus(pools, length, steps, compiled):
    torch.manual_seed(pools * 100 + length)
    grus = [torch.nn.GRU(5, 4, batch_first=True) for _ in range(pools)]
    xs = [torch.randn(6, length, 5, requires_grad=True) for _ in range(pools)]
    weights = torch.randn(6, pools * steps * 4)  # a loss that reads every output
    params = [p for g in grus for p in g.parameters()]

    def grads(out):
        return torch.autograd.grad((out * weights).sum(), xs + params)

    ref, got = _reference(grus, xs, steps), stacked_gru(grus, xs, steps, compiled=compiled)
    assert got.shape == (6, pools * steps * 4)
    torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-6)
    for r, g in zip(grads(ref), grads(got), strict=True):
        torch.testing.assert_close(g, r, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("compiled", LOOPS)
def test_without_gradients_it_gives_the_same_outputs(compiled):
    torch.manual_seed(1)
    grus = [torch.nn.GRU(3, 2, batch_first=True) for _ in range(3)]
    xs = [torch.randn(4, 5, 3) for _ in range(3)]
    with torch.no_grad():
        got = stacked_gru(grus, xs, 8, compiled=compiled)
        torch.testing.assert_close(got, _reference(grus, xs, 8), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("compiled", LOOPS)
def test_gsap_sized_gates_and_saturated_inputs_match(compiled):
    """GSAP's own sizes (three GRUs of 32 over 100 steps, batch 32: the rows the compiled loops
    vectorise) and inputs large enough to saturate the sigmoid and tanh."""
    torch.manual_seed(2)
    grus = [torch.nn.GRU(16, 32, batch_first=True) for _ in range(3)]
    xs = [(torch.randn(32, 40, 16) * 20).requires_grad_() for _ in range(3)]
    ref, got = _reference(grus, xs, 100), stacked_gru(grus, xs, 100, compiled=compiled)
    torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-5)
    weights = torch.randn_like(ref)
    expected, grads = (torch.autograd.grad((out * weights).sum(), xs) for out in (ref, got))
    for r, g in zip(expected, grads, strict=True):
        torch.testing.assert_close(g, r, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("compiled", LOOPS)
@pytest.mark.parametrize("scale", [100.0, 1000.0])
def test_inputs_far_past_saturation_give_nn_grus_numbers_not_nan(compiled, scale):
    """The paper's raw GSAP scores (``scores="raw"``) scale node features by hundreds from the first batch:
    gate arguments below -88, where ``exp(-x)`` overflows. Compiled with -ffast-math, ``1 / (1 + inf)``
    was NaN there (and the whole network with it); the sigmoid must give its ~0, as ``nn.GRU`` does."""
    torch.manual_seed(4)
    grus = [torch.nn.GRU(16, 32, batch_first=True) for _ in range(3)]
    xs = [(torch.randn(8, 12, 16) * scale).requires_grad_() for _ in range(3)]
    ref, got = _reference(grus, xs, 20), stacked_gru(grus, xs, 20, compiled=compiled)
    assert torch.isfinite(got).all()
    torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-5)
    weights = torch.randn_like(ref)
    params = [p for g in grus for p in g.parameters()]
    expected, grads = (torch.autograd.grad((out * weights).sum(), xs + params) for out in (ref, got))
    for r, g in zip(expected, grads, strict=True):
        assert torch.isfinite(g).all()
        torch.testing.assert_close(g, r, rtol=1e-4, atol=1e-4 * max(1.0, float(r.abs().max())))


def test_by_default_the_compiled_loops_run_where_they_are_built():
    torch.manual_seed(3)
    grus = [torch.nn.GRU(3, 2, batch_first=True)]
    x = torch.randn(2, 4, 3, requires_grad=True)
    out = stacked_gru(grus, [x], 6)
    assert out.grad_fn.compiled is (compiled_steps() is not None)
    # float64 has no compiled loops: the Python ones, to the reference's numbers
    grus64 = [torch.nn.GRU(3, 2, batch_first=True).double()]
    out64 = stacked_gru(grus64, [x.double()], 6)
    assert out64.grad_fn.compiled is False
    torch.testing.assert_close(out64, _reference(grus64, [x.double()], 6))


def test_bad_arguments_are_named():
    grus = [torch.nn.GRU(3, 2, batch_first=True), torch.nn.GRU(3, 4, batch_first=True)]
    with pytest.raises(ValueError, match="one input and hidden size"):
        stacked_gru(grus, [torch.zeros(1, 2, 3)] * 2, 4)
    with pytest.raises(ValueError, match="batch-first"):
        stacked_gru([torch.nn.GRU(3, 2)], [torch.zeros(1, 2, 3)], 4)
    with pytest.raises(ValueError, match="of one shape"):
        stacked_gru(grus[:1] * 2, [torch.zeros(1, 2, 3), torch.zeros(1, 3, 3)], 4)
    with pytest.raises(ValueError, match="longer than the 4"):
        stacked_gru(grus[:1], [torch.zeros(1, 5, 3)], 4)
    with pytest.raises(ValueError, match="1 GRUs but 2 sequences"):
        stacked_gru(grus[:1], [torch.zeros(1, 2, 3)] * 2, 4)


def test_a_failed_build_says_so_and_leaves_the_python_loops(monkeypatch, capsys):
    from torch.utils import cpp_extension

    def no_compiler(*args, **kwargs):
        raise RuntimeError("Ninja is required to load C++ extensions")

    monkeypatch.setattr(cpp_extension, "load", no_compiler)
    assert compiled_steps.__wrapped__() is None  # the uncached function: this call's own build
    assert "could not be built, they run in Python: Ninja is required" in capsys.readouterr().err


def test_a_lock_left_by_a_killed_build_is_removed(tmp_path, capsys):
    (tmp_path / "lock").write_text("")  # PyTorch's build marker, its process gone
    with build_lock(tmp_path):
        assert not (tmp_path / "lock").exists()
    assert "left by a process killed while building" in capsys.readouterr().err


def test_a_live_build_is_waited_for_and_its_lock_kept(tmp_path, capsys):
    # another process holds the build lock and PyTorch's marker, then ends its build (removes the marker)
    holder = (
        "import fcntl, pathlib, sys, time\n"
        f"d = pathlib.Path({str(tmp_path)!r})\n"
        "f = open(d / 'vpr-build.flock', 'a'); fcntl.flock(f, fcntl.LOCK_EX)\n"
        "(d / 'lock').write_text(''); print('held', flush=True)\n"
        "time.sleep(0.5); (d / 'lock').unlink()\n"
    )
    child = subprocess.Popen([sys.executable, "-c", holder], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "held"
        with build_lock(tmp_path):
            assert child.wait(timeout=60) == 0  # the lock came free only when the holder had ended
            assert not (tmp_path / "lock").exists()
    finally:
        child.kill()
    err = capsys.readouterr().err
    assert "waiting for another process building" in err
    assert "left by a process killed" not in err


@NEEDS_COMPILER
def test_the_loops_load_past_a_lock_left_by_a_killed_build(tmp_path):
    # the build of this session, copied with a stale marker where PyTorch's loader looks for it: without
    # build_lock the loader would wait on it for ever
    assert compiled_steps() is not None
    shutil.copytree(build_directory(), tmp_path / EXTENSION)
    (tmp_path / EXTENSION / "lock").write_text("")
    load = "from vpr.models.stacked_gru import compiled_steps; print(compiled_steps() is not None)"
    out = subprocess.run(
        [sys.executable, "-c", load],
        env=os.environ | {"TORCH_EXTENSIONS_DIR": str(tmp_path)},
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    assert out.stdout.strip() == "True"
    assert "left by a process killed while building" in out.stderr
