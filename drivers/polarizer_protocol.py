"""The polarizer controller's wire format, protocol version 1 (``firmware/PROTOCOL.md``).

Pure functions and records, no I/O: formatting host → device lines, parsing device → host lines,
and putting ``err:N`` into words from ``firmware/errors.csv``. The driver (``drivers.polarizer``)
and its transport (``drivers.polarizer_link``) are separate.

Device lines come in four kinds, told apart by their first character: replies (``ok``/``err``),
status frames (``<…>``), events (``[EV:…]``) and the banner (``POLCTL …``).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

PROTOCOL_VERSION = 1
USB_VID = 0x1209  # pid.codes; PROTOCOL.md §6
USB_PID = 0x0001
# The mount's stepper: 1.8° full steps, 64 microsteps each (PROTOCOL.md §5). The device counts and
# reports in these microsteps; the host and the simulated shaft take them from here.
FULL_STEPS_PER_REV = 200
MICROSTEPS_PER_STEP = 64
USTEPS_PER_REV = FULL_STEPS_PER_REV * MICROSTEPS_PER_STEP  # 12 800
DEG_PER_USTEP = 360.0 / USTEPS_PER_REV  # 0.028125
# The polarizer angles a capture takes, in order (physics.md: Stokes from 0/45/90/135°).
NOMINAL_ANGLES_DEG: tuple[float, ...] = (0.0, 45.0, 90.0, 135.0)
MAX_LINE_BYTES = 64  # host → device, before the line end
MAX_DEVICE_LINE_BYTES = 160
MAX_CAL_ENTRIES = 8  # correction table size (PROTOCOL.md §4, err:12 beyond)
ERRORS_CSV = Path(__file__).resolve().parent.parent / "firmware" / "errors.csv"
# Real-time bytes (status, stop, Ctrl-X abort): acted on wherever they appear, even inside a line.
REALTIME_CHARS = frozenset("?!\x18")


@dataclass(frozen=True)
class ErrorCode:
    """One row of ``errors.csv``: the number, its name and what it means."""

    code: int
    name: str
    meaning: str

    @property
    def text(self) -> str:
        """The text the device prints after the code: the name, lower case, with spaces."""
        return self.name.lower().replace("_", " ")


def load_errors(path: str | Path = ERRORS_CSV) -> dict[int, ErrorCode]:
    """The device's error codes from ``errors.csv`` (columns ``code,name,meaning``).

    Raises
    ------
    ValueError : a row is malformed or a code repeats (the message names file and line).
    FileNotFoundError : no such file.
    """
    table: dict[int, ErrorCode] = {}
    with open(path, newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        if reader.fieldnames is None or set(reader.fieldnames) != {"code", "name", "meaning"}:
            raise ValueError(f"{path}:1: header must be code,name,meaning")
        for row in reader:
            where = f"{path}:{reader.line_num}"
            try:
                code = int(row["code"])
            except (TypeError, ValueError) as exc:
                raise ValueError(f"{where}: code {row['code']!r} is not an integer") from exc
            if code in table:
                raise ValueError(f"{where}: code {code} appears twice")
            if not row["name"] or row["meaning"] is None:
                raise ValueError(f"{where}: name and meaning are required")
            table[code] = ErrorCode(code, row["name"].strip(), row["meaning"].strip())
    return table


def format_angle(deg: float, *, name: str = "deg") -> str:
    """An angle in [0, 360) as the protocol writes it: three decimals (millidegrees).

    Raises ``ValueError`` naming ``name`` when ``deg`` is not finite or not in [0, 360).
    """
    if not (isinstance(deg, int | float) and math.isfinite(deg) and 0.0 <= deg < 360.0):
        raise ValueError(f"{name}: {deg!r} is not an angle in [0, 360) degrees")
    mdeg = round(deg * 1000.0) % 360_000  # 359.9996 is 0.000, not an out-of-range 360.000
    return f"{mdeg // 1000}.{mdeg % 1000:03d}"


def move_duration_s(distance_usteps: int, *, vmax: float, amax: float) -> float:
    """How long a move of ``distance_usteps`` takes by the trapezoid of PROTOCOL.md §5, seconds.

    vmax : cruise speed, µsteps/s; amax : acceleration and deceleration, µsteps/s².
    A move that cannot reach ``vmax`` is a triangle: T = 2·√(D/A); else T = D/V + V/A.
    """
    if not (vmax > 0 and amax > 0):
        raise ValueError(f"vmax, amax: {vmax!r}, {amax!r} must be > 0")
    d = abs(distance_usteps)
    if d * amax >= vmax * vmax:
        return d / vmax + vmax / amax
    return 2.0 * math.sqrt(d / amax)


def checksum(body: bytes) -> int:
    """XOR of every byte (the ``*HH`` suffix)."""
    value = 0
    for b in body:
        value ^= b
    return value


def format_command(command: str, *, tag: int | None = None, with_checksum: bool = False) -> bytes:
    """One host → device line: ``[@TAG ]COMMAND[*HH]\\n``.

    Raises ``ValueError`` when the line would be longer than 64 bytes, holds a byte the device
    refuses (outside printable ASCII and tab), or holds a real-time byte (``?``, ``!``): the
    device acts on those wherever they appear and takes them out of the line (PROTOCOL.md §2).
    """
    body = command if tag is None else f"@{tag} {command}"
    if tag is not None and not 0 <= tag <= 999_999_999:
        raise ValueError(f"tag: {tag!r} is not in 0..999999999")
    if REALTIME_CHARS & set(command):
        raise ValueError(f"command: {command!r} holds a real-time byte (? or !)")
    try:
        raw = body.encode("ascii")
    except UnicodeEncodeError:
        # Not "replace": its "?" is a real-time byte, so "MOVE 45°" would go out as "MOVE 45?".
        raise ValueError(f"command: {command!r} holds a byte outside printable ASCII") from None
    if with_checksum:
        raw += f"*{checksum(raw):02X}".encode()
    if len(raw) > MAX_LINE_BYTES:
        raise ValueError(f"command: {command!r} is longer than {MAX_LINE_BYTES} bytes on the wire")
    if any(not (0x20 <= b <= 0x7E or b == 0x09) for b in raw):
        raise ValueError(f"command: {command!r} holds a byte outside printable ASCII")
    return raw + b"\n"


@dataclass(frozen=True)
class StatusFrame:
    """``<STATE|deg=…|tgt=…|pos=…|moving=…|homed=…|err=…|flags=0x…|t=…>``.

    deg, target_deg : calibrated angles in [0, 360), degrees; None while not homed ("?").
    pos_usteps : microsteps from the home index (homed) or since reset (not homed).
    error_code : the last fault, 0 for none.
    flags : the bitmask of PROTOCOL.md §3.
    device_ms : device time since its reset, ms.
    """

    state: str
    deg: float | None
    target_deg: float | None
    pos_usteps: int
    moving: bool
    homed: bool
    error_code: int
    flags: int
    device_ms: int


@dataclass(frozen=True)
class Reply:
    """``ok[@TAG][ key=value…]`` or ``err[@TAG]:CODE TEXT``; a STATUS reply carries its frame."""

    tag: int | None
    ok: bool
    code: int = 0
    text: str = ""
    fields: dict[str, str] = field(default_factory=dict)
    words: tuple[str, ...] = ()
    frame: StatusFrame | None = None


@dataclass(frozen=True)
class Event:
    """``[EV:KIND key=value…]``: DONE, STOPPED, HOMED or FAULT."""

    kind: str
    fields: dict[str, str]

    def angle(self, key: str = "deg") -> float | None:
        value = self.fields.get(key)
        return None if value in (None, "?") else float(value)

    @property
    def device_ms(self) -> int | None:
        value = self.fields.get("t")
        return None if value is None else int(value)


@dataclass(frozen=True)
class Banner:
    """``POLCTL fw=X.Y.Z proto=N serial=HEX24 boot=N up=MS``."""

    firmware: str
    protocol: int
    serial: str
    boot_count: int
    up_ms: int


Message = Reply | StatusFrame | Event | Banner


def _angle_or_none(text: str) -> float | None:
    return None if text == "?" else float(text)


def parse_frame(text: str) -> StatusFrame:
    """A status frame, ``<`` … ``>`` included. Raises ``ValueError`` when malformed."""
    if not (text.startswith("<") and text.endswith(">")):
        raise ValueError(f"status frame {text!r}: not in <…>")
    state, *parts = text[1:-1].split("|")
    kv = dict(p.split("=", 1) for p in parts if "=" in p)
    try:
        return StatusFrame(
            state=state,
            deg=_angle_or_none(kv["deg"]),
            target_deg=_angle_or_none(kv["tgt"]),
            pos_usteps=int(kv["pos"]),
            moving=kv["moving"] == "1",
            homed=kv["homed"] == "1",
            error_code=int(kv["err"]),
            flags=int(kv["flags"], 16),
            device_ms=int(kv["t"]),
        )
    except (KeyError, ValueError) as exc:
        raise ValueError(f"status frame {text!r}: {exc!r}") from exc


def _key_values(words: list[str]) -> dict[str, str]:
    return dict(w.split("=", 1) for w in words if "=" in w)


def _parse_reply(text: str) -> Reply:
    head, _, rest = text.partition(" ")
    if head.startswith("ok"):
        tag = int(head[3:]) if head.startswith("ok@") else None
        if head not in ("ok", f"ok@{tag}"):
            raise ValueError(f"reply {text!r}: bad head {head!r}")
        frame = parse_frame(rest) if rest.startswith("<") else None
        words = rest.split() if frame is None else []
        return Reply(tag, True, fields=_key_values(words), words=tuple(words), frame=frame)
    if head.startswith("err"):
        prefix, sep, code = head.partition(":")
        tag = int(prefix[4:]) if prefix.startswith("err@") else None
        if not sep or prefix not in ("err", f"err@{tag}"):
            raise ValueError(f"reply {text!r}: bad head {head!r}")
        return Reply(tag, False, code=int(code), text=rest)
    raise ValueError(f"reply {text!r}: neither ok nor err")


def parse_line(line: bytes | str) -> Message:
    """One device → host line (its line end stripped or not) as a record.

    Raises
    ------
    ValueError : the line is none of the four kinds, or malformed (the message quotes it).
    """
    text = line.decode("ascii", errors="replace") if isinstance(line, bytes) else line
    text = text.strip("\r\n")
    try:
        if text.startswith("<"):
            return parse_frame(text)
        if text.startswith("[EV:") and text.endswith("]"):
            kind, *words = text[4:-1].split()
            return Event(kind, _key_values(words))
        if text.startswith("POLCTL "):
            kv = _key_values(text.split()[1:])
            return Banner(kv["fw"], int(kv["proto"]), kv["serial"], int(kv["boot"]), int(kv["up"]))
        if text.startswith(("ok", "err")):
            return _parse_reply(text)
    except (KeyError, ValueError) as exc:
        raise ValueError(f"device line {text!r}: {exc}") from exc
    raise ValueError(f"device line {text!r}: not a reply, frame, event or banner")


class LineSplitter:
    """Bytes in, complete lines out (line ends stripped), with a bounded partial line.

    A run of more than ``max_bytes`` without a line end is garbage, not a device line: it is
    dropped whole, and counted in ``overflows``.
    """

    def __init__(self, *, max_bytes: int = 4 * MAX_DEVICE_LINE_BYTES) -> None:
        self.max_bytes = max_bytes
        self._partial = b""
        self.overflows = 0

    def feed(self, data: bytes) -> list[bytes]:
        buf = self._partial + data
        *lines, self._partial = buf.replace(b"\r", b"\n").split(b"\n")
        if len(self._partial) > self.max_bytes:
            self._partial = b""
            self.overflows += 1
        return [ln for ln in lines if ln]

    def reset(self) -> None:
        self._partial = b""
