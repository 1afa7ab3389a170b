"""``vpr.runtime.files``: atomic replacement keeps the old file on failure; format checks name what they found."""

from __future__ import annotations

import os
import stat

import numpy as np
import pytest

from vpr.runtime.files import atomic_path, check_format, read_npz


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


def test_read_npz_reads_every_array_and_names_a_bad_file(tmp_path):
    np.savez(tmp_path / "ok.npz", a=np.arange(3), b=np.array("x"))
    got = read_npz(tmp_path / "ok.npz", "thing")
    assert sorted(got) == ["a", "b"] and got["b"] == "x"
    with pytest.raises(FileNotFoundError, match="thing not found"):
        read_npz(tmp_path / "missing.npz", "thing")
    (tmp_path / "cut.npz").write_bytes((tmp_path / "ok.npz").read_bytes()[:100])
    with pytest.raises(
        ValueError, match=r"cut\.npz \(100 bytes\) is not a readable thing, truncated or corrupt: .*\. Rebuild"
    ):
        read_npz(tmp_path / "cut.npz", "thing", ". Rebuild it")
    np.save(tmp_path / "one.npy", np.arange(3))
    with pytest.raises(ValueError, match=r"single \.npy array"):
        read_npz(tmp_path / "one.npy", "thing")
