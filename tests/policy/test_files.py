"""The one atomic-write helper: whole file or none, durable, permissions kept, no litter."""

from __future__ import annotations

import os
import stat
from pathlib import Path
from typing import Any

import pytest

from policy.files import write_atomic


def test_bytes_and_text_are_written_exactly(tmp_path: Path) -> None:
    path = tmp_path / "f.bin"
    write_atomic(path, b"\x00\xffab\r\n")
    assert path.read_bytes() == b"\x00\xffab\r\n"
    write_atomic(path, "é\nline\r\n")  # UTF-8, no newline translation
    assert path.read_bytes() == "é\nline\r\n".encode()
    assert os.listdir(tmp_path) == ["f.bin"]


def test_a_new_file_is_0644_and_a_replaced_one_keeps_its_mode(tmp_path: Path) -> None:
    path = tmp_path / "f.txt"
    write_atomic(path, "one")
    assert stat.S_IMODE(path.stat().st_mode) == 0o644
    path.chmod(0o600)
    write_atomic(path, "two")
    assert stat.S_IMODE(path.stat().st_mode) == 0o600 and path.read_text() == "two"


def test_file_then_directory_are_fsynced(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    kinds: list[str] = []
    real = os.fsync

    def spy(fd: int) -> None:
        kinds.append("dir" if stat.S_ISDIR(os.fstat(fd).st_mode) else "file")
        real(fd)

    monkeypatch.setattr(os, "fsync", spy)
    write_atomic(tmp_path / "f", b"x")
    assert kinds == ["file", "dir"]


@pytest.mark.parametrize("step", ["fsync", "replace"])
def test_a_failure_leaves_the_old_file_and_no_temporary(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, step: str) -> None:
    path = tmp_path / "f.txt"
    write_atomic(path, "old")

    def crash(*_: Any) -> None:
        raise OSError("simulated failure")

    monkeypatch.setattr(os, step, crash)
    with pytest.raises(OSError, match="simulated failure"):
        write_atomic(path, "new")
    monkeypatch.undo()
    assert path.read_text() == "old"
    assert os.listdir(tmp_path) == ["f.txt"]


def test_a_missing_directory_raises_and_creates_nothing(tmp_path: Path) -> None:
    with pytest.raises(OSError):
        write_atomic(tmp_path / "nope" / "f", b"x")
    assert os.listdir(tmp_path) == []
