"""Rigid motions between two sets of 3-D points, for batches (numpy, vectorised): the weighted least-squares
fit (``fit_rigid``: 4-DoF, a rotation about the y axis and a translation, or 6-DoF), the squared residuals
of a motion (``residual_sq``) and of many motions at once (``residual_sq_all``), and how well a set of
points fixes a pose (``spread_of``). ``vpr.runtime.verify`` checks place matches with them.

Imports numpy only.
"""

from __future__ import annotations

import numpy as np


def residual_sq(rot: np.ndarray, trans: np.ndarray, q: np.ndarray, c: np.ndarray, dof: int) -> np.ndarray:
    """``|R q + t - c|^2`` for batches: R (..., 3, 3), t (..., 3), q and c (..., n, 3) broadcasting
    against them; (..., n). Written out per coordinate (numpy's einsum and matmul are slow on 3x3
    blocks); for 4-DoF the zeros and the one of a rotation about y are skipped."""
    if dof == 4:
        cs, sn = rot[..., 0, 0, None], rot[..., 0, 2, None]
        qx, qz = q[..., 0], q[..., 2]
        dx = cs * qx + sn * qz + (trans[..., 0, None] - c[..., 0])
        dy = q[..., 1] + (trans[..., 1, None] - c[..., 1])
        dz = cs * qz - sn * qx + (trans[..., 2, None] - c[..., 2])
        return dx * dx + dy * dy + dz * dz
    out = None
    for i in range(3):
        d = (
            rot[..., i, 0, None] * q[..., 0]
            + rot[..., i, 1, None] * q[..., 1]
            + rot[..., i, 2, None] * q[..., 2]
            + (trans[..., i, None] - c[..., i])
        )
        out = d * d if out is None else out + d * d
    return out


def residual_sq_all(rot: np.ndarray, trans: np.ndarray, q: np.ndarray, c: np.ndarray) -> np.ndarray:
    """``|R_h q_n + t_h - c_n|^2`` of every hypothesis h against every correspondence n, per candidate:
    R (k, h, 3, 3), t (k, h, 3), q and c (k, n, 3); (k, h, n). The square expanded, ``|q|^2 + |c|^2 + |t|^2
    + 2 (R^T t).q - 2 t.c - 2 c^T R q``, is one matrix product of per-hypothesis and per-correspondence
    terms (17 each), far fewer array passes than moving every point by every hypothesis; the cancellation
    costs ~1e-12 m^2 at street distances (float64), and the result is clipped at zero."""
    k, n = q.shape[:2]
    f = np.empty((k, n, 17))
    f[..., 0] = (q * q).sum(axis=-1) + (c * c).sum(axis=-1)
    f[..., 1] = 1.0
    f[..., 2:5] = q
    f[..., 5:8] = c
    f[..., 8:] = (c[..., :, None] * q[..., None, :]).reshape(k, n, 9)
    g = np.empty((*trans.shape[:-1], 17))
    g[..., 0] = 1.0
    g[..., 1] = (trans * trans).sum(axis=-1)
    g[..., 2:5] = 2.0 * (rot * trans[..., :, None]).sum(axis=-2)
    g[..., 5:8] = -2.0 * trans
    g[..., 8:] = -2.0 * rot.reshape(*rot.shape[:-2], 9)
    return np.maximum(g @ np.swapaxes(f, -1, -2), 0.0)


def spread_of(used: np.ndarray, pts: np.ndarray, dof: int) -> np.ndarray:
    """For each candidate, the spread of the query blobs ``used`` (k, m) among ``pts`` (m, 3): the second
    largest standard deviation along a principal axis, metres (4-DoF: of their x, z; 6-DoF: in 3-D).
    Zero for fewer than two blobs: collinear or coincident blobs do not fix a pose."""
    p = pts[:, [0, 2]] if dof == 4 else pts
    n = used.sum(axis=1)
    wn = used / np.maximum(n, 1)[:, None]
    mean = wn @ p
    cov = np.einsum("km,kmi,kmj->kij", wn, p[None] - mean[:, None], p[None] - mean[:, None])
    ev = np.linalg.eigvalsh(cov)  # ascending
    out = np.sqrt(np.maximum(ev[:, -2], 0.0))
    return np.where(n >= 2, out, 0.0)


def fit_rigid(q: np.ndarray, c: np.ndarray, w: np.ndarray | None, dof: int) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least-squares rigid motions ``c ~ R q + t`` for batches: ``q``, ``c`` (..., n, 3), weights
    (..., n) (None: equal). Returns R (..., 3, 3) and t (..., 3). A batch item with zero total weight gets
    the identity.
    4-DoF: R is a rotation about the y axis (closed form from the horizontal cross-covariance); 6-DoF:
    Kabsch/Umeyama with the reflection fix."""
    if w is None:
        w = np.ones(q.shape[:-1])
    ws = w.sum(axis=-1, keepdims=True)
    wn = w / np.where(ws > 0, ws, 1.0)
    cq = (wn[..., None, :] @ q)[..., 0, :]
    cc = (wn[..., None, :] @ c)[..., 0, :]
    q0 = q - cq[..., None, :]
    c0 = c - cc[..., None, :]
    if dof == 4:
        # Rotation about y by theta: x' = cos x + sin z, z' = -sin x + cos z. With complex numbers
        # u = z + i x, u' = e^{i theta} u, so theta is the angle of sum w conj(u_q) u_c.
        uq = q0[..., 2] + 1j * q0[..., 0]
        uc = c0[..., 2] + 1j * c0[..., 0]
        s = (wn * np.conj(uq) * uc).sum(axis=-1)
        theta = np.angle(s)
        cs, sn = np.cos(theta), np.sin(theta)
        rot = np.zeros((*theta.shape, 3, 3))
        rot[..., 0, 0] = cs
        rot[..., 0, 2] = sn
        rot[..., 1, 1] = 1.0
        rot[..., 2, 0] = -sn
        rot[..., 2, 2] = cs
    else:
        cov = np.einsum("...n,...ni,...nj->...ij", wn, c0, q0)
        u, _, vt = np.linalg.svd(cov)
        d = np.sign(np.linalg.det(u @ vt))
        d = np.where(d == 0, 1.0, d)
        fix = np.ones((*d.shape, 3))
        fix[..., 2] = d
        rot = (u * fix[..., None, :]) @ vt
    trans = cc - (rot @ cq[..., None])[..., 0]
    return rot, trans
