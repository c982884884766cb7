"""The simulated bench as a child process, and where the devices are.

``polarfuse sim serve`` prints one JSON line with the endpoints of its three devices (the
polarizer's pty, the LiDAR's UDP destination, the camera's frame-stream URL) and runs until it
gets SIGTERM. The app starts it through the capture command's own :class:`ChildBench` (the same
child ``polarfuse capture --sim`` runs), connects to the endpoints as it would to hardware, and
stops it on exit, so nothing of the bench runs inside the GUI's interpreter (its GIL stays free).
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from app.cmd_capture import ChildBench
from app.gui.jobs import JobStatus, run_reporting

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())

# The app closes its controllers and opens new ones on the replay's wires before the recording's
# first event, so none of it is missed (a rendered session lasts only seconds).
REPLAY_DELAY_S = 5.0
WATCH_S = 0.5  # how often the keeper looks whether its bench is still running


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
    def from_serve_line(cls, line: dict[str, Any]) -> Endpoints:
        """The endpoints in the line ``sim serve`` prints; ``ValueError`` naming what is wrong."""
        try:
            lidar = line["lidar"]
            return cls(polarizer=str(line["polarizer"]), camera=str(line["camera"]),
                       lidar=f"udp://{lidar['host']}:{int(lidar['port'])}")
        except (ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"sim serve: unexpected first line {str(line)[:200]!r}") from exc


class SimBench:
    """``polarfuse sim serve --scene SCENE --seed SEED`` in a child process.

    ``start()`` returns the :class:`Endpoints` (``LinkLost`` naming the cause when the bench
    does not start); ``stop()`` ends it (SIGTERM, then SIGKILL). A context manager.
    """

    def __init__(self, *, scene: str = "glass-cart", seed: int = 0,
                 extra: tuple[str, ...] = (), argv: list[str] | None = None) -> None:
        self.argv = argv or ["sim", "serve", "--scene", scene, "--seed", str(seed), *extra]
        self.child: ChildBench | None = None
        self.endpoints: Endpoints | None = None

    @classmethod
    def replay(cls, session: str | Path, *, speed: float = 1.0,
               start_delay_s: float = REPLAY_DELAY_S) -> SimBench:
        """``polarfuse sim replay SESSION``: a recorded session back on the same three wires,
        its first event ``start_delay_s`` after the endpoints are printed."""
        return cls(argv=["sim", "replay", str(session), "--speed", repr(speed),
                         "--start-delay", repr(start_delay_s)])

    def start(self) -> Endpoints:
        self.child = ChildBench(self.argv, what=" ".join(self.argv[:4]))
        self.endpoints = Endpoints.from_serve_line(self.child.line)
        log.info("sim bench %d: %s", self.child.proc.pid, self.endpoints)
        return self.endpoints

    @property
    def pid(self) -> int | None:
        return None if self.child is None else self.child.proc.pid

    @property
    def running(self) -> bool:
        return self.child is not None and self.child.proc.poll() is None

    @property
    def returncode(self) -> int | None:
        return None if self.child is None else self.child.proc.poll()

    def stop(self) -> None:
        child, self.child = self.child, None
        if child is not None:
            child.stop()

    def __enter__(self) -> SimBench:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


@dataclass(frozen=True)
class BenchEnded:
    """The bench started as ``name`` exited by itself (a replay at the end of its recording)."""

    name: str
    returncode: int | None


class BenchKeeper:
    """Starts and stops sim benches on one thread that lives as long as the app.

    A bench child is made with ``PR_SET_PDEATHSIG`` (``ChildBench``: it must not outlive the
    app), and Linux sends that signal when the *thread* that forked the child ends, not the
    process (prctl(2)). A bench started on a job thread therefore died the moment its job
    returned, its wires gone before any page connected; started here, it lives until
    :meth:`close`. The GUI thread only queues requests (starting takes seconds).
    """

    def __init__(self, *, emit: Callable[[object], None]) -> None:
        self.emit = emit
        self.benches: list[SimBench] = []
        self._q: queue.SimpleQueue[tuple[str, SimBench, Callable[[Endpoints], Any]] | None] = \
            queue.SimpleQueue()
        self._thread = threading.Thread(target=self._loop, name="gui sim benches", daemon=True)
        self._thread.start()

    def start(self, name: str, bench: SimBench, then: Callable[[Endpoints], Any]) -> None:
        """Start ``bench`` (after stopping the ones started before), then call
        ``then(endpoints)``; a ``JobDone(name)`` with its result or the error follows."""
        self._q.put((name, bench, then))

    def _loop(self) -> None:
        watched: tuple[str, SimBench] | None = None
        while True:
            try:
                item = self._q.get(timeout=WATCH_S)
            except queue.Empty:
                if watched is not None and not watched[1].running:
                    self.emit(BenchEnded(watched[0], watched[1].returncode))
                    watched = None
                continue
            if item is None:
                return
            name, bench, then = item
            self._stop_all()
            self.benches.append(bench)
            ok = run_reporting(name, lambda b=bench, f=then: f(b.start()), emit=self.emit)
            watched = (name, bench) if ok is JobStatus.DONE else None

    def _stop_all(self) -> None:
        while self.benches:
            self.benches.pop().stop()

    def close(self, timeout_s: float = 30.0) -> None:
        """Stop every bench started here and end the thread."""
        self._q.put(None)
        self._thread.join(timeout_s)
        self._stop_all()
