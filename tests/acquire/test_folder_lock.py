"""Two captures into one session folder: the second is refused and the first's files stay."""

from __future__ import annotations

import fcntl
import os
from pathlib import Path
from typing import NoReturn

import pytest

from app.acquire import BenchDevices, CaptureController, CaptureSettings
from drivers.clock import SYSTEM_CLOCK


def _never() -> NoReturn:
    raise AssertionError("a refused capture must not open a device")


def test_a_capture_into_a_folder_another_capture_holds_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "S"
    out.mkdir()
    (out / "session.json").write_text('{"kept": "the first capture\'s"}')
    fd = os.open(out, os.O_RDONLY | os.O_DIRECTORY)  # what a running capture holds
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    try:
        ctl = CaptureController(out, BenchDevices(clock=SYSTEM_CLOCK, polarizer_link=_never,
                                                  camera=_never),
                                settings=CaptureSettings(), overwrite=True)
        with pytest.raises(ValueError, match="another capture is writing"):
            ctl.run()
    finally:
        os.close(fd)
    assert (out / "session.json").read_text() == '{"kept": "the first capture\'s"}'
    assert sorted(p.name for p in out.iterdir()) == ["session.json"]
