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


def test_append_stream_grows_by_whole_records_with_the_umask_mode(tmp_path: Path) -> None:
    from drivers.fileio import AppendStream, umask_mode

    path = tmp_path / "streams" / "log.jsonl"
    s = AppendStream(path)
    s.write(b'{"a": 1}\n')
    assert path.read_bytes() == b'{"a": 1}\n'  # on disk before close: a crash keeps it
    s.close()
    s = AppendStream(path)  # reopening appends
    s.write(b'{"b": 2}\n')
    s.sync()
    s.close()
    assert path.read_bytes() == b'{"a": 1}\n{"b": 2}\n' and s.bytes == 18
    assert path.stat().st_mode & 0o777 == umask_mode()
    with pytest.raises(ValueError, match="closed"):
        s.write(b"x")


def test_append_stream_on_a_full_disk_names_the_file() -> None:
    from drivers.fileio import AppendStream

    s = AppendStream("/dev/full")  # every write: ENOSPC
    with pytest.raises(OutputError, match="/dev/full: cannot write: No space left on device"):
        s.write(b"record\n")
    s.close()


@pytest.mark.parametrize("path", ["/proc/x.ply", "/proc/self/x.ply"])
def test_a_folder_that_refuses_new_files_is_named_not_the_temporary(path: str) -> None:
    # Under /proc mkstemp fails with ENOENT: the message named the temporary '.x.ply.….tmp'.
    with pytest.raises(OutputError, match=rf"^{path}: cannot write") as exc:
        atomic_write_bytes(path, b"x")
    assert ".tmp" not in str(exc.value)


def test_a_device_in_the_final_place_is_refused_not_replaced(tmp_path: Path) -> None:
    # A rename over /dev/full once left a regular file where the device was.
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    with pytest.raises(OutputError, match="is not a regular file"):
        atomic_write_bytes(fifo, b"x")
    assert not fifo.is_file() and fifo.exists()
