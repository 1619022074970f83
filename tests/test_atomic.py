"""The one atomic write: unique temporary names beside the target, nothing left on failure."""

from __future__ import annotations

import errno

import pytest

from offbench.atomic import atomic_write, atomic_write_json, atomic_write_text


def test_writes_replace_the_target_and_leave_no_temporary(tmp_path):
    path = tmp_path / "sub" / "run.json"
    atomic_write_json(path, {"a": 1})
    atomic_write_json(path, {"a": 2})
    assert path.read_text() == '{\n  "a": 2\n}\n'
    assert sorted(p.name for p in path.parent.iterdir()) == ["run.json"]


def test_a_failed_write_keeps_the_old_file_and_removes_its_temporary(tmp_path):
    path = tmp_path / "table.parquet"
    atomic_write_text(path, "old")

    def full_disk(tmp):
        tmp.write_text("partial")
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(OSError, match="No space left"):
        atomic_write(path, full_disk)
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["table.parquet"]


def test_a_directory_is_not_overwritten(tmp_path):
    with pytest.raises(IsADirectoryError, match="is a directory"):
        atomic_write_text(tmp_path, "x")


def test_temporary_names_are_unique(tmp_path):
    names = set()

    def record(tmp):
        names.add(tmp.name)
        tmp.write_text("x")

    for _ in range(5):
        atomic_write(tmp_path / "f", record)
    assert len(names) == 5 and all(n.startswith(".f.") and n.endswith(".tmp") for n in names)
