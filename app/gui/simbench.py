"""The simulated bench as a child process: ``polarfuse sim serve`` started, read, and stopped.

``sim serve`` prints one JSON line with the endpoints of its three devices (the polarizer's pty,
the LiDAR's UDP destination, the camera's frame-stream URL) and runs until it gets SIGTERM. The
app starts it, reads that line, connects to the endpoints as it would to hardware, and stops it
on exit, so nothing of the bench runs inside the GUI's interpreter (its GIL stays free).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import selectors
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from typing import Any

from drivers.errors import DeviceTimeout, LinkLost

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())

START_TIMEOUT_S = 30.0  # the bench builds its scene and LiDAR tables before it prints


@dataclass(frozen=True)
class Endpoints:
    """Where the devices are: what ``polarfuse gui --polarizer --camera --lidar`` also takes.

    polarizer : serial port path (a pty for the sim); camera : frame-source URL;
    lidar : a UDP port number, ``udp://host:port`` or a pcap path; None: that device is absent.
    """

    polarizer: str | None = None
    camera: str | None = None
    lidar: str | None = None

    @classmethod
    def from_serve_line(cls, line: str) -> Endpoints:
        """Parse the line ``sim serve`` prints; raises ``ValueError`` naming what is wrong."""
        try:
            d: dict[str, Any] = json.loads(line)
            lidar = d["lidar"]
            return cls(polarizer=str(d["polarizer"]), camera=str(d["camera"]),
                       lidar=f"udp://{lidar['host']}:{int(lidar['port'])}")
        except (ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"sim serve: unexpected first line {line[:200]!r}") from exc


class SimBench:
    """``polarfuse sim serve ARGS`` in a child process.

    Parameters
    ----------
    scene : scene name or .json file. seed : the bench's seed. extra : more ``sim serve`` options.
    python : the interpreter to run the command line with (default: this one).
    """

    def __init__(self, *, scene: str = "glass-cart", seed: int = 0,
                 extra: tuple[str, ...] = (), python: str = sys.executable) -> None:
        self.argv = [python, "-m", "app.cli", "sim", "serve", "--scene", scene,
                     "--seed", str(seed), *extra]
        self.proc: subprocess.Popen[str] | None = None
        self._stderr: Any = None
        self.endpoints: Endpoints | None = None

    def start(self, *, timeout_s: float = START_TIMEOUT_S) -> Endpoints:
        """Start the bench and return its endpoints once it has printed them.

        Raises ``DeviceTimeout`` when no line comes within ``timeout_s`` and ``LinkLost`` when
        the bench exits first (its last stderr line in the message).
        """
        # stderr goes to a file, not a pipe nobody drains: a chatty bench must never block.
        self._stderr = tempfile.TemporaryFile(mode="w+")  # noqa: SIM115 (closed in stop)
        self.proc = subprocess.Popen(self.argv, stdout=subprocess.PIPE, stderr=self._stderr,
                                     text=True, start_new_session=True)
        assert self.proc.stdout is not None
        sel = selectors.DefaultSelector()
        sel.register(self.proc.stdout, selectors.EVENT_READ)
        deadline = time.monotonic() + timeout_s
        try:
            while not sel.select(timeout=0.1):
                if self.proc.poll() is not None:
                    err = self.stderr_text().strip()
                    raise LinkLost(f"sim serve exited with {self.proc.returncode}: "
                                   f"{err.splitlines()[-1] if err else 'no message'}")
                if time.monotonic() > deadline:
                    self.stop()
                    raise DeviceTimeout(f"sim serve: no endpoints within {timeout_s} s")
            line = self.proc.stdout.readline()
        finally:
            sel.close()
        if not line:
            code = self.proc.wait(timeout=5)
            raise LinkLost(f"sim serve exited with {code} before printing its endpoints")
        self.endpoints = Endpoints.from_serve_line(line)
        log.info("sim bench %d: %s", self.proc.pid, self.endpoints)
        return self.endpoints

    def stderr_text(self) -> str:
        """What the bench wrote on stderr so far ("" before start and after stop)."""
        if self._stderr is None or self._stderr.closed:
            return ""
        self._stderr.seek(0)
        return self._stderr.read()

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, *, timeout_s: float = 10.0) -> int | None:
        """SIGTERM, then SIGKILL after ``timeout_s``; returns the exit code (None: never ran)."""
        proc, self.proc = self.proc, None
        if proc is None:
            return None
        if proc.poll() is None:
            # The bench itself only: it stops the camera process it forked (which shares its
            # group and its SIGTERM handler) through that process's pipe.
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                log.warning("sim bench %d ignored SIGTERM; killing it", proc.pid)
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=timeout_s)
        if proc.stdout is not None:
            proc.stdout.close()
        self._stderr.close()
        return proc.returncode

    def __enter__(self) -> SimBench:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
