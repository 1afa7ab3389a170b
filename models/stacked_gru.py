"""Several GRUs of one size run side by side over their own sequences, with a hand-written backward
pass: how GSAP's three GRUs (one per unit, eq. 8) train fast on a CPU.

.. math::
    \\mathbf{r}_t = \\sigma(W_{ir} \\mathbf{x}_t + b_{ir} + W_{hr} \\mathbf{h}_{t-1} + b_{hr}), \\quad
    \\mathbf{z}_t = \\sigma(W_{iz} \\mathbf{x}_t + b_{iz} + W_{hz} \\mathbf{h}_{t-1} + b_{hz})

.. math::
    \\mathbf{n}_t = \\tanh\\big(W_{in} \\mathbf{x}_t + b_{in}
    + \\mathbf{r}_t \\odot (W_{hn} \\mathbf{h}_{t-1} + b_{hn})\\big),
    \\quad \\mathbf{h}_t = (1 - \\mathbf{z}_t) \\odot \\mathbf{n}_t + \\mathbf{z}_t \\odot \\mathbf{h}_{t-1}, \\quad
    \\mathbf{h}_0 = \\mathbf{0}

These are ``torch.nn.GRU``'s equations and weights (gates in its order r, z, n), so ``stacked_gru`` gives
the same numbers as calling each GRU (up to float rounding; a test compares outputs and gradients).
What differs is the cost. ``nn.GRU`` on a CPU records about 15 autograd operations per step and runs the
GRUs one after the other: GSAP's three GRUs over ``kmax = 100`` steps are 300 sequential steps, ~4,500
tiny operations forward and more backward, each dominated by its fixed cost. Here the GRUs advance
together, one batched matrix product (``baddbmm``) per step for all of them, the input projections are
computed once for the whole sequence, and a step is five operations forward and six backward (the
factors that do not depend on the incoming gradient are computed for all steps at once).
``bench/training_speed.md`` has the measured difference.

The two loops over the steps run compiled where they can (``models/stacked_gru_steps.cpp``, built once
per machine by PyTorch's extension loader, ``compiled_steps``): the same arithmetic without Python and
a dispatch between a step's operations. Where it cannot be built (no C++ compiler or ninja), or with
``compiled=False``, the loops run in Python, to the same numbers up to float rounding (a test compares
both with ``nn.GRU``).

Steps past the end of a sequence (``steps > K``) get a zero input, as GSAP's zero padding to ``kmax``
does (eq. 7): the input projection is then the bias alone, and the padded rows are never multiplied.

.. warning::
    The recurrence is **order-sensitive**: the GRUs read their sequences in the order given. GSAP puts
    its nodes in score order first (``GSAP.sequence``).
"""

from __future__ import annotations

import contextlib
import ctypes.util
import functools
import os
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from types import ModuleType

import torch
from torch import nn

try:
    import fcntl
except ImportError:  # Windows: no flock, PyTorch's own lock file alone (build_lock)
    fcntl = None

#: The compiled loops' source, and the name of their build.
STEPS_SOURCE = Path(__file__).with_name("stacked_gru_steps.cpp")
EXTENSION = "vpr_stacked_gru_steps"


def build_directory() -> Path:
    """Where the compiled loops are built and cached: the folder PyTorch's extension loader picks for a
    CPU build, ``$TORCH_EXTENSIONS_DIR/vpr_stacked_gru_steps``, by default
    ``~/.cache/torch_extensions/py311_cpu/vpr_stacked_gru_steps`` (for Python 3.11)."""
    from torch.utils.cpp_extension import get_default_build_root

    if root := os.environ.get("TORCH_EXTENSIONS_DIR"):
        return Path(root) / EXTENSION
    version = f"py{sys.version_info.major}{sys.version_info.minor}{getattr(sys, 'abiflags', '')}"
    return Path(get_default_build_root()) / f"{version}_cpu" / EXTENSION


@contextlib.contextmanager
def build_lock(folder: Path) -> Iterator[None]:
    """This machine's lock on building (or loading) the loops in ``folder``, held while in the block.

    PyTorch's loader marks a build in progress with a file ``lock`` in the folder, which every process
    holds for its first load (even when there is nothing to build) and waits on, without a limit, while
    it exists. A process killed in that time (SIGKILL, SIGTERM, out of memory) leaves the file, and every
    later process would hang on it. This lock is an ``flock`` on a file beside it, which the system
    releases when its holder dies; while it is held no other process of this code is in the loader, so
    a ``lock`` file there was left by a dead one and is removed (a line on stderr says so)."""
    folder.mkdir(parents=True, exist_ok=True)
    if fcntl is None:
        yield
        return
    with open(folder / "vpr-build.flock", "a") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            print("stacked_gru: waiting for another process building the compiled loops", file=sys.stderr)
            fcntl.flock(f, fcntl.LOCK_EX)
        stale = folder / "lock"
        if stale.exists():
            print(f"stacked_gru: removing {stale}, left by a process killed while building", file=sys.stderr)
            stale.unlink(missing_ok=True)
        yield  # closing the file releases the lock


@functools.cache
def compiled_steps() -> ModuleType | None:
    """The loops of ``models/stacked_gru_steps.cpp`` compiled, or None where they cannot be built.

    The first call on a machine builds them into ``build_directory()`` (about a minute, once), later
    calls and processes load the build; processes building at once wait on each other (``build_lock``).
    ``-ffast-math`` lets GCC vectorise ``exp`` and ``tanh`` with glibc's vector maths (``libmvec``),
    linked where the system has it (glibc declares the vector functions only where it ships them:
    x86_64, and aarch64 since glibc 2.38; elsewhere the calls stay scalar)."""
    from torch.utils.cpp_extension import load

    folder = build_directory()
    try:
        with build_lock(folder):
            return load(
                EXTENSION,
                [str(STEPS_SOURCE)],
                extra_cflags=["-O3", "-ffast-math"],
                extra_ldflags=["-lmvec"] if ctypes.util.find_library("mvec") else [],
                build_directory=str(folder),
            )
    except (RuntimeError, OSError, ImportError) as e:  # no compiler, no ninja, a failed build or link
        print(f"stacked_gru: the compiled loops could not be built, they run in Python: {e}", file=sys.stderr)
        return None


class _StackedGRU(torch.autograd.Function):
    """``P`` GRUs with hidden size ``H`` over ``steps`` steps of their sequences (zero inputs past ``K``).

    Shapes:
        w_ih: [P, 3H, C], b_ih: [P, 3H], w_hh: [P, 3H, H], b_hh: [P, 3H] (each GRU's weights, stacked),
        xs: P tensors [B, K, C] -> [B, P * steps * H] (GRU-major, then step-major); ``compiled`` picks the
        loops (``compiled_steps`` or ``_forward_loop`` and ``_backward_loop``)
    """

    @staticmethod
    def forward(ctx, steps: int, compiled: bool, w_ih, b_ih, w_hh, b_hh, *xs: torch.Tensor) -> torch.Tensor:
        p, (b, k, c), hid = len(xs), xs[0].shape, w_hh.shape[-1]
        # The input projections W_i x + b_i of the real steps, then what each step's one product starts
        # from: the r, z inputs with b_hr, b_hz added, and b_hn (in the n slot, which the product fills
        # with W_hn h + b_hn). Past step K the input is zero, so both are the biases alone.
        proj = xs[0].new_empty(p, b, k, 3 * hid)
        for i, x in enumerate(xs):
            torch.addmm(b_ih[i], x.reshape(b * k, c), w_ih[i].t(), out=proj[i].view(b * k, 3 * hid))
        # step-major ([K, P, B, ...]) so that each step reads contiguous rows
        steps_first = proj.permute(2, 0, 1, 3)
        # g: each step's start (the product adds W_h h_{t-1} to it), then r_t, z_t (after the sigmoid)
        # and W_hn h_{t-1} + b_hn
        g = proj.new_empty(steps, p, b, 3 * hid)
        torch.add(steps_first[..., : 2 * hid], b_hh[:, None, : 2 * hid], out=g[:k, ..., : 2 * hid])
        g[:k, ..., 2 * hid :] = b_hh[:, None, 2 * hid :]
        g[k:] = torch.cat([b_ih[:, : 2 * hid] + b_hh[:, : 2 * hid], b_hh[:, 2 * hid :]], -1)[:, None]
        gi_n = steps_first[..., 2 * hid :].contiguous()
        tail_n = b_ih[:, None, 2 * hid :].expand(p, b, -1).contiguous()
        w = w_hh.transpose(1, 2).contiguous()  # [P, H, 3H]
        hs = proj.new_zeros(steps + 1, p, b, hid)  # hs[0] = h_0
        n = proj.new_empty(steps, p, b, hid)
        (compiled_steps().forward_steps if compiled else _forward_loop)(g, gi_n, tail_n, w, hs, n, k)
        ctx.compiled = compiled
        ctx.save_for_backward(w_ih, w_hh, hs, g, n, *xs)
        return hs[1:].permute(2, 1, 0, 3).reshape(b, p * steps * hid)

    @staticmethod
    def backward(ctx, dout: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        w_ih, w_hh, hs, g, n, *xs = ctx.saved_tensors
        steps, p, b, hid = n.shape
        k = xs[0].shape[1]
        dgh = dout.new_empty(steps, p, b, 3 * hid)  # dL/d(W_h h_{t-1} + b_h), gates r, z, n
        dan = dout.new_empty(steps, p, b, hid)  # dL/da_n
        dout_steps = dout.view(b, p, steps, hid).permute(2, 1, 0, 3)  # [steps, P, B, H]
        loop = compiled_steps().backward_steps if ctx.compiled else _backward_loop
        loop(dout_steps.contiguous(), hs, g, n, w_hh.contiguous(), dgh, dan)
        # the input projections' gradient, real steps only (past K the input was zero), as [P, B, K, 3H]
        dproj = dout.new_empty(p, b, k, 3 * hid)
        dproj.permute(2, 0, 1, 3)[..., : 2 * hid].copy_(dgh[:k, ..., : 2 * hid])
        dproj.permute(2, 0, 1, 3)[..., 2 * hid :].copy_(dan[:k])
        dxs, dw_ih = [], torch.empty_like(w_ih)
        for i, x in enumerate(xs):
            rows = dproj[i].view(b * k, 3 * hid)
            dxs.append((rows @ w_ih[i]).view(b, k, -1))
            torch.mm(rows.t(), x.reshape(b * k, -1), out=dw_ih[i])
        db_hh = dgh.sum(dim=0).sum(dim=1)  # over steps, then graphs (a reduction over dims 0 and 2 at once is slow)
        db_ih = torch.cat([db_hh[:, : 2 * hid], dan.sum(dim=0).sum(dim=1)], dim=-1)
        h_prev = hs[:-1].permute(1, 3, 0, 2).reshape(p, hid, steps * b)
        dw_hh = torch.bmm(h_prev, dgh.permute(1, 0, 2, 3).reshape(p, steps * b, 3 * hid)).transpose(1, 2)
        return None, None, dw_ih, db_ih, dw_hh, db_hh, *dxs


def _forward_loop(g, gi_n, tail_n, w, hs, n, k: int) -> None:
    """The forward recurrence in Python: fills ``g``, ``hs`` and ``n`` (``forward_steps`` of the compiled
    loops, ``models/stacked_gru_steps.cpp``, which documents the arguments; the same arithmetic)."""
    hid = n.shape[-1]
    h_, g_, n_, gi_n_ = hs.unbind(0), g.unbind(0), n.unbind(0), gi_n.unbind(0)
    rz_, r_, z_, gn_ = (g[..., i:j].unbind(0) for i, j in ((0, 2 * hid), (0, hid), (hid, 2 * hid), (2 * hid, None)))
    for t in range(g.shape[0]):
        g_[t].baddbmm_(h_[t], w)  # the step's start + W_h h_{t-1}
        rz_[t].sigmoid_()
        torch.addcmul(gi_n_[t] if t < k else tail_n, r_[t], gn_[t], out=n_[t]).tanh_()
        torch.lerp(n_[t], h_[t], z_[t], out=h_[t + 1])  # (1 - z) n + z h


def _backward_loop(dout_steps, hs, g, n, w_hh, dgh, dan) -> None:
    """The backward recurrence in Python: fills ``dgh`` and ``dan`` (``backward_steps`` of the compiled
    loops, the same arithmetic)."""
    steps, hid = n.shape[0], n.shape[-1]
    r, z, gn = g[..., :hid], g[..., hid : 2 * hid], g[..., 2 * hid :]
    # The factors that do not depend on the incoming gradient dh, for every step at once (a_* are the
    # pre-activations): dL/da_n = dh (1 - z)(1 - n^2); dL/da_z = dh (h - n) z (1 - z);
    # dL/da_r = dL/da_n (W_hn h + b_hn) r (1 - r); dL/d(W_hn h + b_hn) = dL/da_n r.
    f_n = (1 - z) * (1 - n * n)
    f_z = (hs[:-1] - n) * z * (1 - z)
    f_r = gn * r * (1 - r)
    d_r, d_z, d_gn = (dgh[..., i * hid : (i + 1) * hid].unbind(0) for i in range(3))
    dgh_, dan_, f_n_, f_z_, f_r_, r_, z_ = (t.unbind(0) for t in (dgh, dan, f_n, f_z, f_r, r, z))
    dout_ = dout_steps.unbind(0)
    dh = dout_[steps - 1].contiguous()
    for t in range(steps - 1, -1, -1):
        torch.mul(dh, f_n_[t], out=dan_[t])
        torch.mul(dh, f_z_[t], out=d_z[t])
        torch.mul(dan_[t], f_r_[t], out=d_r[t])
        torch.mul(dan_[t], r_[t], out=d_gn[t])
        if t > 0:  # dL/dh_{t-1} = the output's own gradient + dh z + dL/d(W_h h + b_h) W_h
            dh = torch.baddbmm(torch.addcmul(dout_[t - 1], dh, z_[t]), dgh_[t], w_hh)  # w_hh: [P, 3H, H]


def stacked_gru(
    grus: Sequence[nn.GRU], sequences: Sequence[torch.Tensor], steps: int, compiled: bool | None = None
) -> torch.Tensor:
    """Each GRU of ``grus`` over its sequence, zero-padded to ``steps``; every step's output kept.

    Equal to ``torch.cat([gru(F.pad(x, (0, 0, 0, steps - K)))[0].reshape(B, -1) for gru, x in ...], -1)``.

    Args:
        grus: one-layer, unidirectional, batch-first ``nn.GRU`` modules with biases, all of one input
            and hidden size.
        sequences: one [B, K, C] tensor per GRU, all of one shape, ``K <= steps``.
        steps: the length the sequences are zero-padded to.
        compiled: run the loops compiled (``compiled_steps``; an error where they cannot be built) or in
            Python; by default compiled where they are built and the tensors are float32 on the CPU.

    Shapes:
        -> [B, len(grus) * steps * H]: the first GRU's outputs, step 0's H values first, then the next GRU's.
    """
    first = grus[0]
    for g in grus:
        if (g.num_layers, g.bidirectional, g.batch_first, g.bias) != (1, False, True, True):
            raise ValueError("stacked_gru runs one-layer, unidirectional, batch-first GRUs with biases")
        if (g.input_size, g.hidden_size) != (first.input_size, first.hidden_size):
            raise ValueError("stacked_gru runs GRUs of one input and hidden size")
    if len(sequences) != len(grus):
        raise ValueError(f"{len(grus)} GRUs but {len(sequences)} sequences")
    if len({tuple(x.shape) for x in sequences}) != 1:
        raise ValueError("stacked_gru runs sequences of one shape [B, K, C]")
    if sequences[0].shape[1] > steps:
        raise ValueError(f"sequences of {sequences[0].shape[1]} steps are longer than the {steps} to pad them to")
    weights = (
        torch.stack([getattr(g, name) for g in grus])
        for name in ("weight_ih_l0", "bias_ih_l0", "weight_hh_l0", "bias_hh_l0")
    )
    if compiled is None:
        x = sequences[0]
        compiled = x.dtype == torch.float32 and x.device.type == "cpu" and compiled_steps() is not None
    elif compiled and compiled_steps() is None:
        raise RuntimeError("the compiled loops of stacked_gru could not be built (see the line above)")
    return _StackedGRU.apply(steps, compiled, *weights, *(x.contiguous() for x in sequences))
