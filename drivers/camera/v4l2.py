"""A V4L2 analog capture card (EasyCap class: stk1160, usbtv) as a frame source.

Through linuxpy's V4L2 layer (``linuxpy.video``; ``shared/specs/host-stack.md`` §1), in the order
both card drivers need: ``S_INPUT`` → ``S_STD`` → ``S_FMT`` → ``REQBUFS``/``QBUF`` → ``STREAMON``.
The standard goes in as a ``ctypes.c_uint64``: linuxpy's ``set_std`` with a plain int fails with
EFAULT (upstream issue #84), and usbtv starts every plug in NTSC, so it is set on every open.
stk1160 refuses ``S_STD`` while buffers exist (EBUSY); :meth:`V4l2Source.restart` takes the stream
down, changes the standard and brings it back.

Frames: the camera is monochrome, so only luma is kept, ``(H, W)`` uint8 — byte 1 of each pixel
pair for UYVY (stk1160), byte 0 for YUYV (usbtv). The kernel stamps each buffer on
CLOCK_MONOTONIC; ``Frame.t_ns`` is that stamp plus ``offset_ns`` = wall − monotonic read on the
source's clock at stream start, so camera frames and LiDAR packets (wall clock) share one time
line; ``meta`` keeps ``t_kernel_ns`` and ``offset_ns`` so the conversion can be checked or redone.
``Frame.seq`` is the buffer's ``sequence``; numbers skipped are counted in ``seq_gaps``.

Kernel seams (what the tests fake, as host-stack.md §1.2 measured): ``linuxpy.io.open`` (the
device file), ``fcntl.ioctl`` (through ``linuxpy.ioctl``), ``mmap.mmap`` (through
``linuxpy.video.device.mem_map``) and ``linuxpy.io.IO.select``.
"""

from __future__ import annotations

import ctypes
import errno
import logging
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from linuxpy import io as lio
from linuxpy.ioctl import ioctl
from linuxpy.video import device as vdev
from linuxpy.video import raw

from drivers.camera.stream import SeqGaps
from drivers.clock import SYSTEM_CLOCK, Clock
from drivers.errors import DeviceError, DriverError, LinkLost
from drivers.reader import POLL_S, BoundedReader
from drivers.types import Frame, SourceBase

log = logging.getLogger(__name__)

DEV_DIR = Path("/dev")
CAPTURE = vdev.BufferType.VIDEO_CAPTURE
MMAP = vdev.Memory.MMAP


@dataclass(frozen=True)
class Standard:
    """An analog standard: its V4L2 id (``v4l2_std_id``), frame size and rate."""

    name: str
    std_id: int
    width: int
    height: int
    fps: float


STANDARDS = {
    "pal": Standard("PAL", 0x0000_00FF, 720, 576, 25.0),  # V4L2_STD_PAL
    "ntsc": Standard("NTSC", 0x0000_B000, 720, 480, 30000 / 1001),  # V4L2_STD_NTSC
}
LUMA_BYTE = {"UYVY": 1, "YUYV": 0}  # where Y sits in each 2-byte pixel


@dataclass(frozen=True)
class Control:
    """One control of the card (``VIDIOC_QUERYCTRL``): its range, default and current value."""

    name: str
    id: int
    minimum: int
    maximum: int
    step: int
    default: int
    value: int


@dataclass(frozen=True)
class CardInfo:
    """What a card says about itself: ``camera info``."""

    path: str
    driver: str
    card: str
    bus_info: str
    inputs: list[str]
    standards: list[str]
    formats: list[str]
    input: int
    standard: str
    controls: list[Control]

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _control_key(name: str) -> str:
    """``"Brightness"`` → ``"brightness"``, ``"White Balance"`` → ``"white_balance"``."""
    return "_".join(name.lower().replace(",", " ").split())


def _std_name(std_id: int) -> str:
    for key, s in STANDARDS.items():
        if std_id and std_id & ~s.std_id == 0:
            return key
    return f"0x{std_id:x}"


class _Card:
    """An open card file and the ioctls this module uses (each error names the path)."""

    def __init__(self, path: str) -> None:
        self.path = path
        try:
            self._f = lio.fopen(path, rw=True, blocking=False)
        except OSError as exc:
            raise LinkLost(f"{path}: cannot open: {exc.strerror or exc}") from exc
        self.fd: int = self._f.fileno()

    def call(self, what: str, fn: Callable[..., Any], *args: Any) -> Any:
        try:
            return fn(self.fd, *args)
        except OSError as exc:
            if exc.errno in (errno.ENODEV, errno.EIO, errno.ENXIO):
                raise LinkLost(f"{self.path}: {what}: device gone ({exc.strerror})") from exc
            raise DeviceError(exc.errno or 0, f"{what} refused ({exc.strerror or exc})",
                              where=self.path) from exc  # fmt: skip

    def controls(self) -> list[Control]:
        out = []
        q = raw.v4l2_queryctrl()
        q.id = raw.ControlFlag.NEXT_CTRL
        while True:
            try:
                ioctl(self.fd, raw.IOC.QUERYCTRL, q)
            except OSError as exc:
                if exc.errno == errno.EINVAL:
                    break
                raise
            c = raw.v4l2_control()
            c.id = q.id
            self.call("G_CTRL", ioctl, raw.IOC.G_CTRL, c)
            out.append(Control(_control_key(q.name.decode()), q.id, q.minimum, q.maximum,
                               q.step, q.default_value, c.value))  # fmt: skip
            q.id |= raw.ControlFlag.NEXT_CTRL
        return out

    def set_control(self, name: str, value: int) -> int:
        """Set control ``name`` and return the value read back. ``ValueError`` names the
        control and its range when there is no such control or the value is outside it."""
        known = {c.name: c for c in self.controls()}
        ctl = known.get(name)
        if ctl is None:
            raise ValueError(f"{self.path}: no control {name!r}; the card has "
                             f"{', '.join(sorted(known)) or 'none'}")  # fmt: skip
        if not ctl.minimum <= value <= ctl.maximum:
            raise ValueError(f"{self.path}: {name}={value}: must be in "
                             f"{ctl.minimum}..{ctl.maximum}")  # fmt: skip
        c = raw.v4l2_control()
        c.id, c.value = ctl.id, int(value)
        self.call(f"S_CTRL {name}", ioctl, raw.IOC.S_CTRL, c)
        self.call(f"G_CTRL {name}", ioctl, raw.IOC.G_CTRL, c)
        return int(c.value)

    def info(self) -> CardInfo:
        caps = self.call("QUERYCAP", vdev.read_capabilities)
        std = ctypes.c_uint64()
        self.call("G_STD", ioctl, raw.IOC.G_STD, std)
        return CardInfo(
            path=self.path, driver=caps.driver.decode(), card=caps.card.decode(),
            bus_info=caps.bus_info.decode(),
            inputs=[i.name for i in self.call("ENUMINPUT", _listed, vdev.iter_read_inputs)],
            standards=[s.name for s in self.call("ENUMSTD", _listed,
                                                 vdev.iter_read_video_standards)],
            formats=[f.pixel_format.name
                     for f in self.call("ENUM_FMT", _listed, vdev.iter_read_formats, CAPTURE)],
            input=self.call("G_INPUT", vdev.get_input), standard=_std_name(std.value),
            controls=self.controls(),
        )  # fmt: skip

    def close(self) -> None:
        self._f.close()


def _listed(fd: int, it: Callable[..., Any], *args: Any) -> list[Any]:
    return list(it(fd, *args))


def card_info(path: str) -> CardInfo:
    """Inputs, standards, formats, controls of the card at ``path`` (``/dev/videoN``)."""
    card = _Card(path)
    try:
        return card.info()
    finally:
        card.close()


def list_cards() -> list[CardInfo]:
    """Every V4L2 capture device under ``DEV_DIR`` that opens and answers ``QUERYCAP``."""
    out = []
    for path in sorted(DEV_DIR.glob("video*"), key=lambda p: (len(p.name), p.name)):
        try:
            info = card_info(str(path))
        except DriverError as exc:
            log.info("%s: skipped: %s", path, exc)
            continue
        if "UYVY" in info.formats or "YUYV" in info.formats:
            out.append(info)
    return out


def find_card(name_or_path: str) -> str:
    """``/dev/videoN`` as given, or the card whose name (``QUERYCAP`` card) contains it.

    Raises ``LinkLost`` when no card matches and ``ValueError`` when several do (naming them).
    """
    if name_or_path.startswith("/"):
        return name_or_path
    want = name_or_path.lower()
    hits = [c for c in list_cards() if want in c.card.lower() or want == c.driver.lower()]
    if not hits:
        raise LinkLost(f"no capture card named {name_or_path!r} under {DEV_DIR}")
    if len(hits) > 1:
        raise ValueError(f"card name {name_or_path!r} matches "
                         f"{', '.join(c.path for c in hits)}; give the /dev/videoN path")
    return hits[0].path


class V4l2Source(SourceBase):
    """Luma frames from a capture card (see the module docstring).

    Parameters
    ----------
    device : ``/dev/videoN``, or a card name (``find_card``).
    input_index : which input (0: the first composite input).
    standard : ``"pal"`` or ``"ntsc"`` (the camera's; usbtv starts in NTSC and is set each open).
    pixel_format : ``"UYVY"`` or ``"YUYV"``; None takes the one the card lists.
    controls : control values to set before streaming (``{"brightness": 128}``).
    buffers : kernel buffers to stream with.
    max_frames : frames the queue holds; the oldest is dropped when the consumer lags.
    timeout_s : ``read``'s wait when given none.
    clock : wall and monotonic time for ``offset_ns``; waits.
    """

    is_live = True

    def __init__(
        self,
        device: str,
        *,
        input_index: int = 0,
        standard: str = "pal",
        pixel_format: str | None = None,
        controls: Mapping[str, int] | None = None,
        buffers: int = 4,
        max_frames: int = 8,
        timeout_s: float = 2.0,
        clock: Clock = SYSTEM_CLOCK,
    ) -> None:
        if standard not in STANDARDS:
            raise ValueError(f"standard={standard!r}: must be one of {', '.join(STANDARDS)}")
        if pixel_format is not None and pixel_format not in LUMA_BYTE:
            raise ValueError(f"pixel_format={pixel_format!r}: must be UYVY or YUYV")
        if not 1 <= buffers <= 32:
            raise ValueError(f"buffers={buffers!r}: must be in 1..32")
        if not timeout_s > 0:
            raise ValueError(f"timeout_s={timeout_s!r}: must be > 0")
        self.path = find_card(device)
        self.url = f"v4l2://{self.path}"
        self.clock = clock
        self.timeout_s = timeout_s
        self.input_index = input_index
        self.standard = STANDARDS[standard]
        self._want_format = pixel_format
        self._n_buffers = buffers
        self._max_frames = max_frames
        self.gaps = SeqGaps()
        self.offset_ns = 0
        self._maps: list[Any] = []
        self._streaming = False
        self._reader: BoundedReader[Frame] | None = None
        self._closed = False
        self._card = _Card(self.path)
        try:
            self.info = self._card.info()
            for name, value in (controls or {}).items():
                self._card.set_control(name, value)
            self._start()
        except BaseException:
            self._teardown()
            self._card.close()
            raise

    # ------------------------------------------------------------------ configuration
    def _configure(self) -> None:
        card, s = self._card, self.standard
        if not 0 <= self.input_index < len(self.info.inputs):
            raise ValueError(f"{self.path}: input {self.input_index}: the card has "
                             f"{len(self.info.inputs)} ({', '.join(self.info.inputs)})")
        card.call("S_INPUT", vdev.set_input, self.input_index)
        card.call("S_STD", ioctl, raw.IOC.S_STD, ctypes.c_uint64(s.std_id))  # not an int: #84
        fourcc = self._want_format or next(
            (f for f in ("UYVY", "YUYV") if f in self.info.formats), None
        )
        if fourcc is None:
            raise DriverError(f"{self.path}: no UYVY or YUYV format (card lists "
                              f"{', '.join(self.info.formats) or 'none'})")
        fmt = raw.v4l2_format()
        fmt.type = CAPTURE
        pix = fmt.fmt.pix
        pix.width, pix.height = s.width, s.height
        pix.pixelformat = raw.v4l2_fourcc(*fourcc)
        pix.field = raw.Field.INTERLACED
        card.call("S_FMT", vdev.set_raw_format, fmt)
        got = card.call("G_FMT", vdev.get_raw_format, CAPTURE).fmt.pix
        name = vdev.human_pixel_format(got.pixelformat)
        if name not in LUMA_BYTE or (got.width, got.height) != (s.width, s.height):
            raise DriverError(f"{self.path}: asked {s.width}x{s.height} {fourcc}, the card set "
                              f"{got.width}x{got.height} {name}")
        self.pixel_format, self.bytes_per_line = name, int(got.bytesperline or 2 * got.width)

    def _start(self) -> None:
        card = self._card
        self._configure()
        req = card.call("REQBUFS", vdev.request_buffers, CAPTURE, MMAP, self._n_buffers)
        for i in range(req.count):
            buf = card.call("QUERYBUF", vdev.query_buffer, CAPTURE, MMAP, i)
            self._maps.append(card.call("mmap", vdev.mem_map, buf.length, buf.m.offset))
            card.call("QBUF", vdev.enqueue_buffer, CAPTURE, MMAP, buf.length, i)
        # Wall minus monotonic, read back to back: kernel buffer stamps are CLOCK_MONOTONIC.
        self.offset_ns = self.clock.time_ns() - self.clock.monotonic_ns()
        card.call("STREAMON", vdev.stream_on, CAPTURE)
        self._streaming = True
        log.info("%s: streaming %s %dx%d %s, offset %d ns", self.path, self.standard.name,
                 self.standard.width, self.standard.height, self.pixel_format, self.offset_ns)
        self._reader = BoundedReader(self._produce, url=self.url, max_items=self._max_frames)
        self._reader.start()

    def _teardown(self) -> None:
        if self._reader is not None:
            self._reader.stop()
        if self._streaming:
            try:
                self._card.call("STREAMOFF", vdev.stream_off, CAPTURE)
            except DriverError as exc:
                log.info("%s: %s", self.path, exc)
            self._streaming = False
        for m in self._maps:
            m.close()
        if self._maps:
            self._maps = []
            try:
                self._card.call("REQBUFS 0", vdev.free_buffers, CAPTURE, MMAP)
            except DriverError as exc:
                log.info("%s: %s", self.path, exc)

    def restart(self, *, standard: str | None = None, input_index: int | None = None) -> None:
        """Stop streaming, free the buffers, set the standard/input, and stream again.

        The only way to change the standard: stk1160 and usbtv refuse ``S_STD`` (EBUSY) while
        buffers exist. Frames queued before are dropped; the sequence restarts with the card's.
        """
        if standard is not None and standard not in STANDARDS:
            raise ValueError(f"standard={standard!r}: must be one of {', '.join(STANDARDS)}")
        self._teardown()
        if standard is not None:
            self.standard = STANDARDS[standard]
        if input_index is not None:
            self.input_index = input_index
        self.gaps.last = None
        self._start()

    # ------------------------------------------------------------------ capture thread
    def _produce(self, put: Callable[[Frame], None], stopping: Callable[[], bool]) -> None:
        card, s = self._card, self.standard
        off = LUMA_BYTE[self.pixel_format]
        while not stopping():
            ready, _, _ = lio.IO.select.select([card.fd], [], [], POLL_S)
            if not ready:
                continue
            try:
                buf = vdev.dequeue_buffer(card.fd, CAPTURE, MMAP)
            except OSError as exc:
                if exc.errno == errno.EAGAIN:
                    continue
                raise LinkLost(f"{self.path}: DQBUF: {exc.strerror or exc}") from exc
            data = np.frombuffer(bytes(self._maps[buf.index][: buf.bytesused]), np.uint8)
            card.call("QBUF", vdev.enqueue_buffer, CAPTURE, MMAP, buf.length, buf.index)
            rows = data[: s.height * self.bytes_per_line].reshape(s.height, self.bytes_per_line)
            luma = np.ascontiguousarray(rows[:, off : 2 * s.width : 2])
            stamp = buf.flags & raw.BufferFlag.TIMESTAMP_MASK
            t_kernel_ns = buf.timestamp.secs * 1_000_000_000 + buf.timestamp.usecs * 1000
            if stamp == raw.BufferFlag.TIMESTAMP_MONOTONIC:
                t_ns = t_kernel_ns + self.offset_ns
            else:  # a card that does not stamp: the time it was taken off the queue
                t_ns = self.clock.time_ns()
            gap = self.gaps.add(int(buf.sequence))
            put(Frame(luma, t_ns, int(buf.sequence), {
                "t_kernel_ns": t_kernel_ns, "offset_ns": self.offset_ns,
                "kernel_stamp": stamp == raw.BufferFlag.TIMESTAMP_MONOTONIC,
                "seq_gap": gap, "field": int(buf.field), "standard": s.name,
                "pixel_format": self.pixel_format,
            }))  # fmt: skip

    # ------------------------------------------------------------------ source interface
    def read(self, timeout_s: float | None = None) -> Frame:
        """The next frame (``DeviceTimeout``, ``LinkLost`` on unplug, ``EndOfStream`` closed)."""
        assert self._reader is not None
        return self._reader.get(self.timeout_s if timeout_s is None else timeout_s)

    def controls(self) -> list[Control]:
        return self._card.controls()

    def set_control(self, name: str, value: int) -> int:
        """Set ``name`` (``brightness``, ``contrast``, …) and return the value now in force."""
        return self._card.set_control(name, value)

    def counters(self) -> dict[str, Any]:
        out: dict[str, Any] = dict(self._reader.counters()) if self._reader else {}
        out.update(seq_gaps=self.gaps.missing, offset_ns=self.offset_ns)
        return out

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._teardown()
            self._card.close()
