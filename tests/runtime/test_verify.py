"""Geometric verification: synthetic scenes moved by known rigid motions, outliers, degenerate sets, the
vectorised fit against a slow reference."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from vpr.runtime.classes import CLASS_IDS
from vpr.runtime.rigid_fit import fit_rigid
from vpr.runtime.verify import REASONS, Structure, VerifyConfig, verify

LANDMARKS = [CLASS_IDS[n] for n in ("building", "vegetation", "pole", "car", "traffic_sign", "fence")]


def scene(rng: np.random.Generator, n: int, labels: list[int] | None = None) -> Structure:
    """``n`` blobs in front of a level camera: 2-25 m ahead, spread across, near the camera's height."""
    xyz = np.stack([rng.uniform(-8, 8, n), rng.uniform(-3, 1.5, n), rng.uniform(4, 25, n)], axis=1)
    lab = np.array(labels if labels is not None else rng.choice(LANDMARKS, n), np.uint8)
    areas = rng.integers(60, 3000, n).astype(np.int32)
    boxes = np.stack([rng.integers(0, 300, n), rng.integers(0, 200, n), np.full(n, 12), np.full(n, 20)], 1)
    return Structure(lab, xyz.astype(np.float32), areas, boxes.astype(np.int16), (320, 240))


def yaw(theta_deg: float) -> np.ndarray:
    t = math.radians(theta_deg)
    return np.array([[math.cos(t), 0, math.sin(t)], [0, 1, 0], [-math.sin(t), 0, math.cos(t)]])


def rotation(axis: np.ndarray, angle_deg: float) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = math.radians(angle_deg)
    return np.eye(3) + math.sin(t) * k + (1 - math.cos(t)) * k @ k


def moved(s: Structure, r: np.ndarray, t: np.ndarray, noise: float = 0.0, rng=None) -> Structure:
    """The same blobs seen from a camera whose pose in ``s``'s frame is ``[r | t]``: ``p_s = r p + t``, so
    ``p = r^T (p_s - t)``."""
    xyz = (s.xyz.astype(float) - t) @ r
    if noise:
        xyz = xyz + rng.normal(0, noise, xyz.shape)
    return Structure(s.labels, xyz.astype(np.float32), s.areas, s.boxes, s.image_size)


def pose_error(est: np.ndarray, r: np.ndarray, t: np.ndarray) -> tuple[float, float]:
    dt = float(np.linalg.norm(est[:3, 3] - t))
    dr = est[:3, :3].T @ r
    return dt, math.degrees(math.acos(np.clip((np.trace(dr) - 1) / 2, -1, 1)))


@pytest.mark.parametrize("seed", range(5))
def test_known_level_motion_is_recovered(seed):
    rng = np.random.default_rng(seed)
    cand = scene(rng, 25)
    r, t = yaw(rng.uniform(-25, 25)), np.array([rng.uniform(-2, 2), 0.0, rng.uniform(-6, 6)])
    query = moved(cand, r, t, noise=0.05, rng=rng)
    (v,) = verify(query, [cand])
    assert v.verified and v.reason is None
    assert v.inliers == 25
    dt, dr = pose_error(v.relative_pose, r, t)
    assert dt < 0.15 and dr < 1.0
    assert (v.pairs[:, 0] == v.pairs[:, 1]).all()  # the blobs were paired with themselves


@pytest.mark.parametrize("seed", range(3))
def test_tilted_motion_needs_six_dof(seed):
    rng = np.random.default_rng(seed)
    cand = scene(rng, 25)
    r = rotation([0.3, 1.0, 0.2], 20)  # roll and pitch too: no rotation about y alone explains it
    t = np.array([1.0, 0.5, -3.0])
    query = moved(cand, r, t, noise=0.03, rng=rng)
    (v6,) = verify(query, [cand], VerifyConfig(dof=6))
    # 25 true pairs among ~100 same-class ones: the cap of 96 correspondences may drop a true one
    assert v6.verified and v6.inliers >= 23
    dt, dr = pose_error(v6.relative_pose, r, t)
    assert dt < 0.15 and dr < 1.0
    (v4,) = verify(query, [cand], VerifyConfig(dof=4))
    assert v4.inliers < v6.inliers


def test_outliers_are_rejected():
    rng = np.random.default_rng(7)
    cand = scene(rng, 20)
    r, t = yaw(10), np.array([0.5, 0.0, 4.0])
    inl = moved(cand, r, t, noise=0.05, rng=rng)
    junk = scene(rng, 14)  # blobs of the same classes at random places: 41% outliers
    query = Structure(
        np.concatenate([inl.labels, junk.labels]),
        np.concatenate([inl.xyz, junk.xyz]),
        np.concatenate([inl.areas, junk.areas]),
        np.concatenate([inl.boxes, junk.boxes]),
        (320, 240),
    )
    (v,) = verify(query, [cand])
    assert v.verified
    assert 18 <= v.inliers <= 21  # the 20 true ones; a junk blob may land within the bound by chance
    assert (v.pairs[:, 0] < 20).mean() > 0.9
    dt, dr = pose_error(v.relative_pose, r, t)
    assert dt < 0.3 and dr < 2.0


@pytest.mark.parametrize("seed", range(4))
def test_another_place_is_not_verified(seed):
    rng = np.random.default_rng(seed)
    query, other = scene(rng, 25), scene(rng, 25)
    (v,) = verify(query, [other])
    assert not v.verified and v.reason == "too_few_inliers"
    assert v.inliers < VerifyConfig().min_inliers


def test_degenerate_and_empty_scenes_give_reasons_not_exceptions():
    rng = np.random.default_rng(0)
    # blobs on one line through the camera's horizontal plane: the yaw is not fixed
    n = 8
    xyz = np.stack([np.zeros(n), np.zeros(n), np.linspace(5, 20, n)], 1).astype(np.float32)
    line = Structure(
        np.full(n, LANDMARKS[2], np.uint8), xyz, np.full(n, 100, np.int32), np.zeros((n, 4), np.int16), (320, 240)
    )
    (v,) = verify(moved(line, yaw(5), np.array([0, 0, 1.0])), [line])
    assert not v.verified and v.reason == "degenerate"
    # too few blobs with depth: NaN depth and out of range
    few = scene(rng, 6)
    nan = few.xyz.copy()
    nan[1:] = np.nan
    nodepth = Structure(few.labels, nan, few.areas, few.boxes, few.image_size)
    (v,) = verify(nodepth, [few])
    assert not v.verified and v.reason == "too_few_blobs"
    (v,) = verify(few, [nodepth])
    assert v.reason == "too_few_blobs"
    empty = Structure(
        np.zeros(0, np.uint8),
        np.zeros((0, 3), np.float32),
        np.zeros(0, np.int32),
        np.zeros((0, 4), np.int16),
        (320, 240),
    )
    assert verify(empty, [few])[0].reason == "too_few_blobs"
    # no blob of a shared class
    a = scene(rng, 10, labels=[LANDMARKS[0]] * 10)
    b = scene(rng, 10, labels=[LANDMARKS[1]] * 10)
    (v,) = verify(a, [b])
    assert v.reason == "no_correspondences" and v.relative_pose is None
    # an entry without structure
    (v,) = verify(a, [None])
    assert v.reason == "unverifiable" and not v.verified
    assert all(r in REASONS for r in ("degenerate", "too_few_blobs", "no_correspondences", "unverifiable"))
    # road and sidewalk blobs are no landmarks: a scene of only those cannot be verified
    road = scene(rng, 10, labels=[CLASS_IDS["road"]] * 5 + [CLASS_IDS["sidewalk"]] * 5)
    assert verify(road, [road])[0].reason == "too_few_blobs"


def test_batch_of_candidates_is_each_verified_on_its_own():
    rng = np.random.default_rng(11)
    cands = [scene(rng, 20) for _ in range(6)]
    r, t = yaw(-12), np.array([-1.0, 0.0, 3.0])
    query = moved(cands[3], r, t, noise=0.05, rng=rng)
    batch = verify(query, [*cands, None])
    alone = [verify(query, [c])[0] for c in cands]
    assert [v.verified for v in batch[:6]] == [False, False, False, True, False, False]
    assert batch[6].reason == "unverifiable"
    assert batch[3].inliers == alone[3].inliers == 20
    np.testing.assert_allclose(batch[3].relative_pose, alone[3].relative_pose, atol=1e-6)
    # deterministic: the same input gives the same answer
    again = verify(query, [*cands, None])
    assert [(v.inliers, v.support) for v in again] == [(v.inliers, v.support) for v in batch]


def _reference_fit(q: np.ndarray, c: np.ndarray, w: np.ndarray, dof: int) -> tuple[np.ndarray, np.ndarray]:
    """One weighted least-squares fit, written plainly: 4-DoF by scanning the yaw (then polishing it by
    golden-section search), 6-DoF by Kabsch with the reflection fix."""
    wn = w / w.sum()
    cq, cc = wn @ q, wn @ c

    def cost(r):
        t = cc - r @ cq
        return float(wn @ ((q @ r.T + t - c) ** 2).sum(axis=1))

    if dof == 4:
        grid = np.linspace(-180, 180, 721)
        best = grid[int(np.argmin([cost(yaw(g)) for g in grid]))]
        lo, hi = best - 0.5, best + 0.5
        for _ in range(60):
            m1, m2 = lo + (hi - lo) * 0.382, lo + (hi - lo) * 0.618
            if cost(yaw(m1)) < cost(yaw(m2)):
                hi = m2
            else:
                lo = m1
        r = yaw((lo + hi) / 2)
    else:
        h = sum(wi * np.outer(ci - cc, qi - cq) for wi, qi, ci in zip(wn, q, c, strict=True))
        u, _, vt = np.linalg.svd(h)
        d = np.sign(np.linalg.det(u @ vt))
        r = u @ np.diag([1, 1, d]) @ vt
    return r, cc - r @ cq


@pytest.mark.parametrize("dof", [4, 6])
def test_vectorised_fit_equals_slow_reference(dof):
    rng = np.random.default_rng(dof)
    b, n = 6, 9
    q = rng.normal(0, 5, (b, n, 3))
    c = q @ rotation([0.2, 1, 0.1], 30).T + rng.normal(0, 0.4, (b, n, 3)) + [1, 0.2, -2]  # noisy, not exact
    w = rng.uniform(0.1, 1.0, (b, n))
    w[0, :4] = 0.0  # some correspondences out
    rot, trans = fit_rigid(q, c, w, dof)
    for i in range(b):
        r_ref, t_ref = _reference_fit(q[i], c[i], w[i], dof)
        np.testing.assert_allclose(rot[i], r_ref, atol=1e-5)
        np.testing.assert_allclose(trans[i], t_ref, atol=1e-4)
        assert np.linalg.det(rot[i]) == pytest.approx(1.0)
    # an item with no weight gets the identity
    r0, t0 = fit_rigid(q[:1], c[:1], np.zeros((1, n)), dof)
    np.testing.assert_allclose(r0[0], np.eye(3)) and np.testing.assert_allclose(t0[0], 0, atol=1e-12)


def _slow_search(query: Structure, cand: Structure, cfg: VerifyConfig) -> float:
    """The largest hypothesis score over *every* minimal set (a pair of correspondences of distinct blobs
    that keeps distances), for blobs of distinct classes (one correspondence each, weight 1), scored by
    counting inliers: the optimum the random search aims at."""
    pairs = [(i, j) for i in range(query.num_nodes) for j in range(cand.num_nodes) if query.labels[i] == cand.labels[j]]
    bound = [cfg.inlier_m + cfg.inlier_rel * cand.xyz[j, 2] for _, j in pairs]
    best = 0.0
    for (a, b), (c, d) in itertools.combinations(pairs, 2):
        r, t = _reference_fit(query.xyz[[a, c]].astype(float), cand.xyz[[b, d]].astype(float), np.ones(2), 4)
        moved_q = query.xyz.astype(float) @ r.T + t
        best = max(
            best, sum(np.linalg.norm(moved_q[i] - cand.xyz[j]) <= e for (i, j), e in zip(pairs, bound, strict=True))
        )
    return best


def test_random_search_finds_the_exhaustive_optimum():
    cfg = VerifyConfig(score="count", refine_iterations=0, min_inliers=1)
    for seed in range(4):
        rng = np.random.default_rng(100 + seed)
        labels = list(rng.permutation(np.arange(2, 18))[:10])
        cand = scene(rng, 10, labels=[int(c) for c in labels])
        if np.isin(cand.labels, cfg.exclude_labels).any():
            keep = ~np.isin(cand.labels, cfg.exclude_labels)
            cand = Structure(cand.labels[keep], cand.xyz[keep], cand.areas[keep], cand.boxes[keep], (320, 240))
        query = moved(cand, yaw(rng.uniform(-20, 20)), np.array([0.5, 0, 2.0]), noise=0.3, rng=rng)
        junk = scene(rng, cand.num_nodes).xyz
        xyz = query.xyz.copy()
        xyz[-3:] = junk[-3:]  # three blobs elsewhere
        query = Structure(query.labels, xyz, query.areas, query.boxes, (320, 240))
        (v,) = verify(query, [cand], cfg)
        assert v.support == _slow_search(query, cand, cfg)


def test_config_is_checked():
    with pytest.raises(ValueError, match="dof"):
        VerifyConfig(dof=5)
    with pytest.raises(ValueError, match="score"):
        VerifyConfig(score="best")
    with pytest.raises(ValueError, match="exclude_labels"):
        VerifyConfig(exclude_labels=(300,))
    cfg = VerifyConfig(exclude_labels=[3, 4])  # a list from JSON is taken as a tuple
    assert cfg.exclude_labels == (3, 4) and VerifyConfig.from_json(cfg.to_json()) == cfg
    with pytest.raises(ValueError, match="disagree"):
        Structure(
            np.zeros(2, np.uint8),
            np.zeros((3, 3), np.float32),
            np.zeros(2, np.int32),
            np.zeros((2, 4), np.int16),
            (1, 1),
        )
