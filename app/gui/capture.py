"""A capture from the GUI: ``app.acquire.CaptureController`` on a thread, its events passed on.

No Qt. The capture needs the devices to itself (the polarizer's port is opened exclusively and
one UDP port has one reader), so :func:`run_capture` first stops the GUI's own controllers, runs
the capture on the same wires the CLI's ``polarfuse capture`` uses (``app.cmd_capture.wire_bench``),
and starts the controllers again whatever happened. Along the way it emits:

* every :class:`app.acquire.CaptureEvent` as it comes;
* an :class:`ExposureMean` when an angle's average lands in the session (``capture/Innn.tiff``);
* a :class:`PolarImages` (S0, DoP, AoP) once the four are there, from ``fusion.polarization``.

Everything here runs on job threads (``app.gui.jobs``), never on the GUI thread.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.acquire import (
    NOMINAL_ANGLES_DEG,
    CaptureController,
    CaptureEvent,
    CaptureSettings,
    Stopped,
)
from app.cmd_capture import wire_bench
from app.gui.controllers import DeviceSet
from app.gui.imaging import colour_levels, stretch_u8
from drivers.session import open_session
from fusion import polarization

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())

Emit = Callable[[object], None]
IMAGE_WAIT_S = 10.0  # an angle's mean is written while the next move runs


@dataclass(frozen=True)
class ExposureMean:
    """The average of one angle's kept frames, as written: (H, W) float32 DN; ``display`` is
    it contrast-stretched to uint8 for the screen, made here, on the thread that read it (a
    whole-image percentile is no work for the GUI thread)."""

    angle_deg: float
    image: np.ndarray
    display: np.ndarray

    @classmethod
    def of(cls, angle_deg: float, image: np.ndarray) -> ExposureMean:
        mean = np.asarray(image, np.float32)  # a fresh array from its file: no copy needed
        return cls(angle_deg, mean, stretch_u8(mean))


@dataclass(frozen=True)
class PolarImages:
    """S0 (DN above black), DoP in [0, 1] and AoP in degrees [0, 180), each (H, W) float32;
    what the screen shows of them made beside (see ``ExposureMean``): S0 stretched to uint8,
    and the DoP's colour levels."""

    s0: np.ndarray
    dop: np.ndarray
    aop_deg: np.ndarray
    s0_display: np.ndarray
    dop_levels: tuple[float, float]


def image_rel(angle_deg: float) -> str:
    return f"capture/I{round(angle_deg):03d}.tiff"


def polar_images(session_dir: Path, angles_deg: tuple[float, ...]) -> PolarImages:
    """Stokes → DoP/AoP of a session's per-angle means at the angles the polarizer reached."""
    s = open_session(session_dir)
    reached = s.manifest.get("angles_reached_deg") or {}
    black = float(s.manifest.get("black_level_dn") or 0.0)
    stack = [s.read_image(image_rel(a)).astype(np.float32) - np.float32(black)
             for a in angles_deg]
    at = [float(reached.get(f"{a:g}", a)) for a in angles_deg]
    st, dop, aop = polarization.stokes_dop_aop(stack, at, s0_floor=1.0)
    return PolarImages(st[0], dop, aop, stretch_u8(np.nan_to_num(st[0])), colour_levels(dop))


def load_session_images(session_dir: Path, emit: Emit,
                        angles_deg: tuple[float, ...] = NOMINAL_ANGLES_DEG) -> int:
    """Emit the ExposureMean of each angle a session holds and, with all four, its PolarImages
    (what the Capture page shows of a session opened afterwards); returns the means found."""
    s = open_session(session_dir)
    found = [a for a in angles_deg if image_rel(a) in s.files]
    for a in found:
        emit(ExposureMean.of(a, s.read_image(image_rel(a))))
    if len(found) == len(angles_deg):
        emit(polar_images(session_dir, angles_deg))
    return len(found)


class CaptureRun:
    """One capture into ``out`` with ``settings``, from the GUI; ``cancel()`` from any thread."""

    def __init__(self, out: Path, devices: DeviceSet, *, settings: CaptureSettings,
                 cal: Path | None, emit: Emit, overwrite: bool = False) -> None:
        self.out = Path(out)
        self.devices = devices
        self.settings = settings
        self.cal = cal
        self.emit = emit
        self.overwrite = overwrite
        self.controller: CaptureController | None = None
        self._cancel = threading.Event()
        self._loaders: list[threading.Thread] = []

    def cancel(self) -> None:
        self._cancel.set()
        if self.controller is not None:
            self.controller.stop()

    def _on_event(self, ev: CaptureEvent) -> None:
        self.emit(ev)
        if (ev.kind == "frame" and ev.verdict == "kept" and ev.needed and ev.kept == ev.needed
                and ev.angle_deg is not None):
            t = threading.Thread(target=self._load_mean, args=(ev.angle_deg,), daemon=True)
            t.start()
            self._loaders.append(t)

    def _load_mean(self, angle_deg: float) -> None:
        path = self.out / image_rel(angle_deg)
        deadline = time.monotonic() + IMAGE_WAIT_S
        while not path.is_file():  # written atomically: once there, it is whole
            if time.monotonic() > deadline or self._cancel.is_set():
                return
            time.sleep(0.05)
        try:
            image = open_session(self.out).read_image(image_rel(angle_deg))
        except (OSError, ValueError) as exc:
            log.warning("capture: %s: %s", path, exc)
            return
        self.emit(ExposureMean.of(angle_deg, image))

    def __call__(self) -> dict[str, Any]:
        """Run it (on a job thread): returns the capture's summary, ``aborted`` when cancelled."""
        ep = self.devices.endpoints
        self.devices.close()  # release the ports: the capture opens them itself
        try:
            table = self.devices.cal if isinstance(self.devices.cal, str) else None
            bench = wire_bench(polarizer=ep.polarizer, camera=ep.camera, lidar=ep.lidar,
                               cal=Path(table) if table else self.cal)
            self.controller = CaptureController(self.out, bench, settings=self.settings,
                                                on_event=self._on_event,
                                                overwrite=self.overwrite)
            if self._cancel.is_set():
                self.controller.stop()
            try:
                summary = dict(self.controller.run())
            except Stopped:
                summary = dict(self.controller.summary, aborted=True)
                return summary
            for t in self._loaders:
                t.join(IMAGE_WAIT_S)
            self.emit(polar_images(self.out, self.settings.angles_deg))
            return summary
        finally:
            self.devices.connect_all()
