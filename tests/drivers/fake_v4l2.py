"""A fake kernel side for V4L2 capture cards, as ``shared/specs/host-stack.md`` §1.2 measured it.

No V4L2 device can exist on these machines (no modules, no media support), so the card's driver
is played here from what the kernel sources say the two families do (host-stack.md §1.1):

* ``stk1160``: UYVY only, interlaced, 4 inputs (Composite0..2 and S-Video), ``S_STD`` and
  ``S_FMT`` refused with EBUSY while buffers are allocated, saa711x controls.
* ``usbtv``: YUYV only, interlaced, 2 inputs, starts in NTSC (525/60) at every plug, ``S_STD``
  refused with EBUSY while streaming; brightness, contrast, saturation, hue, sharpness.

Both stamp buffers ``TIMESTAMP_MONOTONIC``. The frames delivered are given as a plan of
``(sequence, t_monotonic_ns)``, so a test sets a sequence gap where it wants one. Each frame's
luma is ``(row + col + sequence) % 256`` and every chroma byte is 0x80, so taking the wrong byte
of the pixel pair shows.

:func:`install` patches the seams ``drivers.camera.v4l2`` goes through: ``linuxpy.io.open``,
``fcntl.ioctl`` (as ``linuxpy.ioctl.fcntl.ioctl``), ``mmap.mmap`` (as
``linuxpy.video.device.mmap.mmap``) and ``linuxpy.io.IO.select``.
"""

from __future__ import annotations

import collections
import ctypes
import errno
import time
from dataclasses import dataclass, field

import numpy as np
import pytest
from linuxpy.video import raw

# Request number -> name; subdevice aliases share numbers with the video ones, so they are left out.
IOC = {int(v): k for k, v in raw.IOC.__members__.items() if not k.startswith("SUBDEV_")}
PAL, NTSC = 0xFF, 0xB000
CID_BASE = 0x00980900

FAMILIES = {
    "stk1160": {
        "format": "UYVY", "inputs": ["Composite0", "Composite1", "Composite2", "S-Video"],
        "std": PAL, "busy_when": "buffers",
        "controls": [("Brightness", 0, 255, 128), ("Contrast", 0, 127, 64),
                     ("Saturation", 0, 127, 64), ("Hue", -128, 127, 0)],
    },
    "usbtv": {
        "format": "YUYV", "inputs": ["Composite", "S-Video"], "std": NTSC,
        "busy_when": "streaming",
        "controls": [("Brightness", 0, 0x3FF, 0x1F4), ("Contrast", 0, 0x3FF, 0x1D0),
                     ("Saturation", 0, 0x3FF, 0x200), ("Hue", -0xDFF, 0xDFF, 0),
                     ("Sharpness", 0, 0xFF, 0x60)],
    },
}  # fmt: skip


def _err(code: int) -> OSError:
    return OSError(code, f"fake kernel: {errno.errorcode[code]}")


class _Map:
    """What ``mmap.mmap`` gives: the kernel buffer's bytes, sliceable, closable."""

    def __init__(self, buf: bytearray) -> None:
        self._buf = buf
        self.closed = False

    def __getitem__(self, key: slice) -> bytes:
        return bytes(self._buf[key])

    def close(self) -> None:
        self.closed = True


class _File:
    def __init__(self, card: FakeCard, name: str) -> None:
        self.card, self.name, self.mode, self.closed = card, name, "rb+", False

    def fileno(self) -> int:
        return self.card.fd

    def close(self) -> None:
        self.closed = True
        self.card.open_files -= 1


@dataclass
class FakeCard:
    """One capture card of ``family`` at ``path``; ``plan`` is the frames it will deliver."""

    family: str
    path: str = "/dev/video0"
    fd: int = 900
    plan: list[tuple[int, int]] = field(default_factory=list)
    unplugged: bool = False

    def __post_init__(self) -> None:
        spec = FAMILIES[self.family]
        self.spec = spec
        self.input = 0
        self.std = spec["std"]
        self.width, self.height = 720, 480 if self.std == NTSC else 576
        self.fourcc = raw.v4l2_fourcc(*spec["format"])
        self.controls = {CID_BASE + i: [name, lo, hi, d, d]
                         for i, (name, lo, hi, d) in enumerate(spec["controls"])}  # fmt: skip
        self.buffers: list[bytearray] = []
        self.queued: collections.deque[int] = collections.deque()
        self.streaming = False
        self.calls: list[str] = []
        self.open_files = 0
        self._plan = collections.deque(self.plan)

    # ------------------------------------------------------------------ seams
    def open(self, path: str, *args: object, **kwargs: object) -> _File:
        if path != self.path:
            raise _err(errno.ENOENT)
        self.open_files += 1
        return _File(self, path)

    def mmap(self, fd: int, length: int, offset: int = 0, **kw: object) -> _Map:
        return _Map(self.buffers[offset // length])

    def select(self, r: list, w: list, x: list, timeout: float | None = None):
        if self.unplugged or (self.streaming and self.queued and self._plan):
            return r, [], []
        time.sleep(min(timeout or 0.0, 0.01))
        return [], [], []

    def ioctl(self, fd: int, request: int, arg: object = None, *rest: object) -> int:
        name = IOC.get(int(request), hex(request))
        self.calls.append(name)
        if fd != self.fd:
            raise _err(errno.EBADF)
        if isinstance(arg, int):  # the kernel reads a pointer: a plain int is a bad address
            raise _err(errno.EFAULT)
        if self.unplugged:
            raise _err(errno.ENODEV)
        handler = getattr(self, f"_{name.lower()}", None)
        if handler is None:
            raise _err(errno.ENOTTY)
        handler(arg)
        return 0

    # ------------------------------------------------------------------ ioctls
    def _querycap(self, c) -> None:
        c.driver = self.family.encode()
        c.card = {"stk1160": b"stk1160", "usbtv": b"usbtv"}[self.family]
        c.bus_info = b"usb-0000:00:14.0-1"
        caps = raw.Capability.VIDEO_CAPTURE | raw.Capability.STREAMING
        c.capabilities = caps | raw.Capability.DEVICE_CAPS
        c.device_caps = caps

    def _enuminput(self, inp) -> None:
        if inp.index >= len(self.spec["inputs"]):
            raise _err(errno.EINVAL)
        inp.name = self.spec["inputs"][inp.index].encode()
        inp.type = raw.InputType.CAMERA
        inp.std = PAL | NTSC

    def _g_input(self, v) -> None:
        v.value = self.input

    def _s_input(self, v) -> None:
        if not 0 <= v.value < len(self.spec["inputs"]):
            raise _err(errno.EINVAL)
        self.input = v.value

    def _enumstd(self, s) -> None:
        table = [(PAL, b"PAL", 625, (1, 25)), (NTSC, b"NTSC", 525, (1001, 30000))]
        if s.index >= len(table):
            raise _err(errno.EINVAL)
        s.id, s.name, s.framelines, (s.frameperiod.numerator, s.frameperiod.denominator) = (
            table[s.index]
        )

    def _g_std(self, v) -> None:
        v.value = self.std

    def _busy(self) -> bool:
        return bool(self.buffers) if self.spec["busy_when"] == "buffers" else self.streaming

    def _s_std(self, v) -> None:
        if not isinstance(v, ctypes.c_uint64):
            raise _err(errno.EFAULT)
        if self._busy():
            raise _err(errno.EBUSY)
        if v.value & PAL:
            self.std, self.height = PAL, 576
        elif v.value & NTSC:
            self.std, self.height = NTSC, 480
        else:
            raise _err(errno.EINVAL)

    def _enum_fmt(self, f) -> None:
        if f.index > 0:
            raise _err(errno.EINVAL)
        f.pixelformat = self.fourcc
        f.description = self.spec["format"].encode()

    def _s_fmt(self, f) -> None:
        if self.buffers:
            raise _err(errno.EBUSY)
        self._g_fmt(f)  # the driver sets its own format, size from the standard

    def _g_fmt(self, f) -> None:
        p = f.fmt.pix
        p.width, p.height, p.pixelformat = self.width, self.height, self.fourcc
        p.field = raw.Field.INTERLACED
        p.bytesperline = 2 * self.width
        p.sizeimage = 2 * self.width * self.height

    def _reqbufs(self, r) -> None:
        if self.streaming:
            raise _err(errno.EBUSY)
        size = 2 * self.width * self.height
        self.buffers = [bytearray(size) for _ in range(r.count)]
        self.queued.clear()

    def _querybuf(self, b) -> None:
        b.length = len(self.buffers[b.index])
        b.m.offset = b.index * b.length
        b.flags = raw.BufferFlag.MAPPED

    def _qbuf(self, b) -> None:
        if b.index >= len(self.buffers) or b.index in self.queued:
            raise _err(errno.EINVAL)
        self.queued.append(b.index)

    def _dqbuf(self, b) -> None:
        if not (self.streaming and self.queued and self._plan):
            raise _err(errno.EAGAIN)
        seq, t_mono_ns = self._plan.popleft()
        i = self.queued.popleft()
        rows, cols = np.mgrid[0 : self.height, 0 : self.width]
        luma = ((rows + cols + seq) % 256).astype(np.uint8)
        pairs = np.full((self.height, self.width, 2), 0x80, np.uint8)
        pairs[..., 1 if self.spec["format"] == "UYVY" else 0] = luma
        self.buffers[i][:] = pairs.tobytes()
        b.index, b.bytesused, b.sequence = i, len(self.buffers[i]), seq
        b.flags = (raw.BufferFlag.MAPPED | raw.BufferFlag.DONE
                   | raw.BufferFlag.TIMESTAMP_MONOTONIC)  # fmt: skip
        b.field = raw.Field.INTERLACED
        b.timestamp.secs, b.timestamp.usecs = divmod(t_mono_ns // 1000, 1_000_000)
        b.length = len(self.buffers[i])

    def _streamon(self, _t) -> None:
        if not self.buffers:
            raise _err(errno.EINVAL)
        self.streaming = True

    def _streamoff(self, _t) -> None:
        self.streaming = False
        self.queued.clear()

    def _queryctrl(self, q) -> None:
        want = q.id & ~raw.ControlFlag.NEXT_CTRL
        nxt = bool(q.id & raw.ControlFlag.NEXT_CTRL)
        ids = sorted(i for i in self.controls if (i > want if nxt else i == want))
        if not ids:
            raise _err(errno.EINVAL)
        cid = ids[0]
        name, lo, hi, default, _ = self.controls[cid]
        q.id, q.name, q.type = cid, name.encode(), raw.CtrlType.INTEGER
        q.minimum, q.maximum, q.step, q.default_value = lo, hi, 1, default

    def _g_ctrl(self, c) -> None:
        if c.id not in self.controls:
            raise _err(errno.EINVAL)
        c.value = self.controls[c.id][4]

    def _s_ctrl(self, c) -> None:
        if c.id not in self.controls:
            raise _err(errno.EINVAL)
        _, lo, hi, _, _ = self.controls[c.id]
        self.controls[c.id][4] = min(max(c.value, lo), hi)  # the control core clamps


def install(monkeypatch: pytest.MonkeyPatch, *cards: FakeCard) -> None:
    """Route the kernel seams to ``cards`` (by path and fd) for the test's duration."""
    import linuxpy.io
    import linuxpy.video.device

    by_path = {c.path: c for c in cards}
    by_fd = {c.fd: c for c in cards}

    def fake_open(path, *args, **kwargs):
        card = by_path.get(str(path))
        if card is None:
            raise _err(errno.ENOENT)
        return card.open(str(path))

    def fake_ioctl(fd, request, arg=None, *rest):
        card = by_fd.get(int(fd))
        if card is None:
            raise _err(errno.EBADF)
        return card.ioctl(fd, request, arg, *rest)

    def fake_mmap(fd, length, offset=0, **kw):
        return by_fd[int(fd)].mmap(fd, length, offset)

    class _Select:
        @staticmethod
        def select(r, w, x, timeout=None):
            return by_fd[int(r[0])].select(r, w, x, timeout)

    monkeypatch.setattr(linuxpy.io, "open", fake_open, raising=False)
    monkeypatch.setattr("linuxpy.ioctl.fcntl.ioctl", fake_ioctl)
    monkeypatch.setattr(linuxpy.video.device.mmap, "mmap", fake_mmap)
    monkeypatch.setattr(linuxpy.io.IO, "select", _Select)
