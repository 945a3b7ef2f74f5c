"""Atomic file writes: whole file or old file, no leftovers, the permissions open() would give."""
from __future__ import annotations

import os
import stat

import pytest

from cliport import io


def test_atomic_write_has_the_mode_of_a_plain_write_and_leaves_no_temp_file(tmp_path):
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    target = tmp_path / "sub" / "atomic.json"
    io.atomic_write_json(target, {"a": 1})
    assert io.read_json(target) == {"a": 1}
    assert stat.S_IMODE(target.stat().st_mode) == stat.S_IMODE(plain.stat().st_mode)
    assert [p.name for p in target.parent.iterdir()] == ["atomic.json"]


def test_a_failed_write_keeps_the_old_file(tmp_path, monkeypatch):
    target = tmp_path / "f.bin"
    io.atomic_write_bytes(target, b"old")

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", broken)
    with pytest.raises(OSError, match="disk full"):
        io.atomic_write_bytes(target, b"new")
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["f.bin"]
