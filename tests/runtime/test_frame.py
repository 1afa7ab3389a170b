import numpy as np
import pytest

from vpr.runtime.frame import Frame, FrameMeta, Intrinsics


def _frame(**kw):
    args = {
        "rgb": np.zeros((4, 6, 3), np.uint8),
        "depth": np.full((4, 6), np.nan, np.float32),
        "labels": np.zeros((4, 6), np.uint8),
        "intrinsics": Intrinsics(5.0, 5.0, 3.0, 2.0),
        "meta": FrameMeta(source="a.png"),
    }
    args.update(kw)
    return Frame(**args)


def test_a_valid_frame():
    f = _frame(pose=np.eye(4))
    assert f.size == (6, 4)
    assert f.intrinsics.scaled(2, 2).as_tuple() == (10.0, 10.0, 6.0, 4.0)
    np.testing.assert_array_equal(f.intrinsics.matrix(), [[5, 0, 3], [0, 5, 2], [0, 0, 1]])


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"rgb": np.zeros((4, 6), np.uint8)}, "rgb must be an HxWx3 uint8"),
        ({"depth": np.zeros((4, 6), np.uint16)}, "depth must be an HxW float32"),
        ({"depth": np.zeros((4, 5), np.float32)}, "differ in size"),
        ({"labels": np.zeros((3, 6), np.uint8)}, "differ in size"),
        ({"labels": np.zeros((4, 6), np.int32)}, "labels must be an HxW uint8"),
        ({"pose": np.eye(3)}, "4x4"),
        ({"pose": np.full((4, 4), np.nan)}, "finite"),
    ],
)
def test_malformed_frames_are_refused_with_the_source_named(kw, message):
    with pytest.raises(ValueError, match=message) as exc:
        _frame(**kw)
    assert "a.png" in str(exc.value)


def test_bad_intrinsics():
    with pytest.raises(ValueError, match="positive"):
        Intrinsics(0.0, 1.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="finite"):
        Intrinsics(float("nan"), 1.0, 0.0, 0.0)
