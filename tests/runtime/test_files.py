"""``vpr.runtime.files``: atomic replacement keeps the old file on failure; format checks name what they found."""

from __future__ import annotations

import os
import stat

import numpy as np
import pytest

from vpr.runtime.files import atomic_path, check_format


@pytest.mark.parametrize("durable", [False, True])
def test_atomic_path_replaces_only_on_success(tmp_path, durable):
    dst = tmp_path / "sub" / "a.npz"
    with atomic_path(dst, suffix=".npz", durable=durable) as tmp:
        assert tmp.parent == dst.parent and tmp.name.endswith(".npz") and tmp != dst
        np.savez(tmp, x=np.arange(3))
    np.testing.assert_array_equal(np.load(dst)["x"], np.arange(3))
    with pytest.raises(RuntimeError), atomic_path(dst, durable=durable) as tmp:
        tmp.write_bytes(b"half a file")
        raise RuntimeError("the writer failed")
    np.testing.assert_array_equal(np.load(dst)["x"], np.arange(3))  # the old file is untouched
    assert sorted(p.name for p in dst.parent.iterdir()) == ["a.npz"]  # no temporary left behind


def test_atomic_path_removes_a_half_written_folder(tmp_path):
    dst = tmp_path / "bag"
    with pytest.raises(ValueError), atomic_path(dst) as tmp:
        tmp.mkdir()
        (tmp / "part").write_text("x")
        raise ValueError("no frames")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.skipif(not hasattr(os, "fchmod"), reason="POSIX modes")
def test_durable_keeps_the_mode_of_the_file_it_replaces(tmp_path):
    dst = tmp_path / "db.npz"
    dst.write_bytes(b"old")
    dst.chmod(0o640)
    with atomic_path(dst, durable=True) as tmp:
        tmp.write_bytes(b"new")
    assert stat.S_IMODE(dst.stat().st_mode) == 0o640 and dst.read_bytes() == b"new"


def test_check_format_names_what_it_found():
    assert check_format({"format": "f", "format_version": np.int64(2)}, "x.npz", "f", (1, 2)) == 2
    with pytest.raises(ValueError, match=r"x\.npz is not a graph file \(format 'g', expected 'f'\)"):
        check_format({"format": "g"}, "x.npz", "f", 1, "a graph file")
    with pytest.raises(ValueError, match=r"x\.npz: format is None, expected 'f'"):
        check_format({}, "x.npz", "f", 1)
    with pytest.raises(ValueError, match=r"format_version 3; this code reads version 1, 2"):
        check_format({"format": "f", "format_version": 3}, "x.npz", "f", (1, 2))
    with pytest.raises(ValueError, match="format_version True"):
        check_format({"format": "f", "format_version": True}, "x.npz", "f", 1)
