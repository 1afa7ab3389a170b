import numpy as np
import pytest

from vpr.sim.engine import make_engine
from vpr.sim.geometry import Kind, SceneBuilder


def _random_scene(rng: np.random.Generator) -> np.ndarray:
    b = SceneBuilder()
    for _ in range(12):
        kind = Kind(int(rng.integers(3)))
        c = rng.uniform(-5, 5, size=3)
        size = rng.uniform(0.5, 3.0, size=3)
        b.add(kind, tuple(c), tuple(size), 2, (0.5, 0.5, 0.5), yaw=float(rng.uniform(0, np.pi)))
    return b.build().triangles


def test_embree_matches_the_numpy_reference():
    pytest.importorskip("embreex")
    rng = np.random.default_rng(7)
    tris = _random_scene(rng)
    origins = rng.uniform(-9, 9, size=(400, 3)).astype(np.float32)
    targets = rng.uniform(-4, 4, size=(400, 3)).astype(np.float32)
    dirs = targets - origins
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    t_e, p_e = make_engine("embree", tris).intersect(origins, dirs)
    t_n, p_n = make_engine("numpy", tris).intersect(origins, dirs)
    np.testing.assert_array_equal(p_e >= 0, p_n >= 0)
    hit = p_n >= 0
    assert hit.mean() > 0.3  # the test rays do hit things
    np.testing.assert_allclose(t_e[hit], t_n[hit], rtol=1e-4, atol=1e-4)
    assert np.isinf(t_e[~hit]).all()
    # The same triangle, except where two triangles are hit at the same distance (shared edges).
    assert (p_e[hit] == p_n[hit]).mean() > 0.97


def test_a_literal_triangle():
    tri = np.array([[[0, -1, -1], [0, 1, -1], [0, 0, 1]]], dtype=np.float32)
    eng = make_engine("numpy", tri)
    t, p = eng.intersect(np.array([[-3, 0, 0], [-3, 5, 0]], np.float32), np.array([[1, 0, 0], [1, 0, 0]], np.float32))
    assert p.tolist() == [0, -1]
    assert t[0] == pytest.approx(3.0)


def test_unknown_engine_and_empty_scene_are_refused():
    with pytest.raises(ValueError, match="valid: embree, numpy"):
        make_engine("optix", np.zeros((1, 3, 3), np.float32))
    with pytest.raises(ValueError, match="non-empty"):
        make_engine("numpy", np.zeros((0, 3, 3), np.float32))
