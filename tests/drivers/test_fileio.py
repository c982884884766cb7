"""The one atomic writer: nothing half-written under the final name, the umask mode, paths named."""

from __future__ import annotations

import errno
import os
from pathlib import Path

import pytest

from drivers.fileio import OutputError, atomic_write, atomic_write_bytes, check_output


def test_failure_midway_leaves_old_file_and_no_temporary(tmp_path: Path) -> None:
    out = tmp_path / "o.ply"
    out.write_bytes(b"old")

    def write(f) -> None:
        f.write(b"half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(out, write)
    assert out.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o.ply"]


def test_disk_full_names_the_final_path_and_removes_the_temporary(tmp_path: Path) -> None:
    out = tmp_path / "cloud.ply"

    def write(f) -> None:
        f.write(b"x")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    with pytest.raises(OutputError, match=r"cloud\.ply: cannot write: No space left on device"):
        atomic_write(out, write)
    assert list(tmp_path.iterdir()) == []


def test_new_file_gets_the_umask_mode(tmp_path: Path) -> None:
    old = os.umask(0o022)
    try:
        atomic_write_bytes(tmp_path / "a.bin", b"1")
    finally:
        os.umask(old)
    assert (tmp_path / "a.bin").stat().st_mode & 0o777 == 0o644


def test_existing_output_refused_unless_overwrite(tmp_path: Path) -> None:
    out = tmp_path / "x.pcap"
    out.write_bytes(b"recording")
    with pytest.raises(OutputError, match="already exists"):
        check_output(out, overwrite=False)
    assert check_output(out, overwrite=True) == out
    with pytest.raises(OutputError, match="is a folder"):
        check_output(tmp_path, overwrite=True)
