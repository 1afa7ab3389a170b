import numpy as np
import pytest

from vpr.runtime.places import assign_places, bin_by_distance


def test_binning_follows_horizontal_arc_length():
    # An L-shaped path: 4 m steps east, then north; height changes must not count.
    pts = np.array([[0, 0, 0], [4, 0, 5], [8, 0, 0], [8, 4, 0], [8, 8, 1], [8, 12, 0]], dtype=float)
    assert bin_by_distance(pts, 10.0).tolist() == [0, 0, 0, 1, 1, 2]
    assert bin_by_distance(pts[:, [0, 2, 1]], 10.0, vertical_axis=1).tolist() == [0, 0, 0, 1, 1, 2]


def test_other_frames_take_the_nearest_reference_place():
    ref = np.array([[0, 0, 0], [10, 0, 0], [20, 0, 0]], dtype=float)
    ids = np.array([0, 1, 2])
    aerial = np.array([[9, 1, 30], [19.9, -2, 30], [-3, 0, 30]], dtype=float)
    assert assign_places(aerial, ref, ids).tolist() == [1, 2, 0]


def test_many_queries_are_chunked_exactly():
    rng = np.random.default_rng(0)
    ref = rng.uniform(0, 100, size=(50, 3))
    ids = np.arange(50)
    q = rng.uniform(0, 100, size=(3000, 3))
    brute = np.argmin(((q[:, None, :2] - ref[None, :, :2]) ** 2).sum(-1), axis=1)
    assert (assign_places(q, ref, ids) == brute).all()


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: bin_by_distance(np.zeros((3, 2)), 10.0), r"\(N, 3\)"),
        (lambda: bin_by_distance(np.zeros((3, 3)), 0.0), "spacing must be positive"),
        (lambda: bin_by_distance(np.zeros((3, 3)), 1.0, vertical_axis=3), "vertical_axis"),
        (lambda: assign_places(np.zeros((1, 3)), np.zeros((2, 3)), [0]), "one place id per reference"),
    ],
)
def test_bad_input_is_named(call, message):
    with pytest.raises(ValueError, match=message):
        call()
