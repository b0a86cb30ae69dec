"""Durable writes: complete new content or the old file, never a half-written one."""

from __future__ import annotations

from pathlib import Path
from typing import BinaryIO

import pytest

from pbhw.durable_file import write_durably, write_text_durably


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path: Path) -> None:
    path = write_text_durably(tmp_path / "sub" / "f.json", "old\n")
    assert path.read_text() == "old\n"

    def half(f: BinaryIO) -> None:
        f.write(b"half of the new")
        raise RuntimeError("killed mid-write")

    with pytest.raises(RuntimeError):
        write_durably(path, half)
    assert path.read_text() == "old\n"
    assert [p.name for p in path.parent.iterdir()] == ["f.json"]
    write_text_durably(path, "new\n")
    assert path.read_text() == "new\n" and [p.name for p in path.parent.iterdir()] == ["f.json"]
