"""ML-30S angle tables: ``.cal`` files, the device's TCP table read, and per-slot unit vectors.

A table gives, for every row r (one MEMS mirror position) and field of view f (0–7), the azimuth
and elevation of the fire in degrees (``shared/specs/ml30s.md`` §3–4). A point is then

    x = d · cos(ele) · sin(azi)
    y = d · cos(ele) · cos(azi)
    z = d · sin(ele)

in the LiDAR's own frame: **+Y is the boresight** (azimuth 0, elevation 0), +X to the right
(azimuth grows from +Y toward +X), +Z up (elevation grows from the X–Y plane toward +Z); a
right-handed frame. Any rotation into another frame is extrinsics, not the driver's business.

Degrees become radians with the vendor's π ≈ 3.1416 by default, so points agree with the vendor
SDK and ROS driver (the difference from ``math.pi`` is 2.3 ppm of the angle, up to 16 µm at 10 m);
``exact_pi=True`` uses ``math.pi``.
"""

from __future__ import annotations

import logging
import math
import os
import socket
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drivers.errors import DeviceError, DeviceTimeout, LinkLost
from drivers.fileio import atomic_write_text
from drivers.ml30s.packet import MODEL_ML30S, MODEL_ML30S_PLUS, Layout, slot_tables

log = logging.getLogger(__name__)

VENDOR_PI = 3.1416
N_FOV = 8
CAL_PACKET_LEN = 1040
CAL_PAIRS_PER_PACKET = 128
TCP_PORT = 3000
# The read-calibration command of each model (spec §4.2).
CAL_COMMANDS = {"ML30S": b"\xba\x07\x00\x00", "ML30S+": b"\xba\x0d\x0a\x00"}
# The ML30S+ B1 speaks checksummed frames instead: command, then a 16-bit byte-sum (spec §4.2).
B1_COMMAND_BODY = b"\xba\x00\x01\x00\x02\x0b\x02"
B1_CHUNK_HEADER = 30
MODELS = (*CAL_COMMANDS, "ML30S+ B1")
_B1_BYTES_FOR_MODE = {0: 409600, 1: 204800, 2: 102400}  # 51200 / 25600 / 12800 float pairs
_PACKETS_FOR_MODE = {0: 400, 1: 200, 2: 100}
_ROWS_FOR_MODE = {"": 6400, "1_2": 3200, "1_4": 1600}


@dataclass(frozen=True)
class AngleTable:
    """An ML-30S angle table.

    azimuth_deg, elevation_deg : (rows, 8) float64, degrees, indexed [row, FOV].
    mode : the table's ``Mode`` header (``"ML30S_160_1_2"``), or None for a headerless file.
    source : where it came from (a path or ``tcp://host:port``), for messages.
    """

    azimuth_deg: np.ndarray
    elevation_deg: np.ndarray
    mode: str | None = None
    source: str = "<table>"
    _cache: dict[tuple[str, Layout, bool], np.ndarray] = field(
        default_factory=dict, repr=False, compare=False
    )

    def __post_init__(self) -> None:
        for name in ("azimuth_deg", "elevation_deg"):
            a = getattr(self, name)
            if a.ndim != 2 or a.shape[1] != N_FOV:
                raise ValueError(f"{self.source}: {name} of shape {a.shape}, expected (rows, 8)")
        if self.azimuth_deg.shape != self.elevation_deg.shape:
            raise ValueError(f"{self.source}: azimuth and elevation tables differ in shape")

    @property
    def rows(self) -> int:
        return int(self.azimuth_deg.shape[0])

    @property
    def model(self) -> str | None:
        """The device family the table is for, as far as it says: ``"ML30S+"`` (a ``Mode
        ML30SPlus_…`` header), ``"ML30S"`` (``Mode ML30S_…``, or no header and 6400 rows, which
        the vendor's readers take for an ML30S A1/B1), None when it does not say."""
        if self.mode is not None:
            if self.mode.startswith("ML30SPlus"):
                return MODEL_ML30S_PLUS
            return MODEL_ML30S if self.mode.startswith("ML30S") else None
        return MODEL_ML30S if self.rows == 6400 else None

    def mismatch(self, layout: Layout) -> str | None:
        """Why this table is not the one of ``layout``'s device (None when nothing says so)."""
        mine = self.model
        family = MODEL_ML30S_PLUS if layout.model.startswith(MODEL_ML30S_PLUS) else layout.model
        if mine is None or mine == family:
            return None
        what = f"Mode {self.mode}" if self.mode else f"no Mode header, {self.rows} rows"
        return (
            f"{self.source} is an {mine} angle table ({what}) but the packets are from an "
            f"{layout.name} (type byte 0x{layout.type_byte:02x}); pair the capture with its "
            "device's own table"
        )

    def _check_rows(self, layout: Layout) -> None:
        if self.rows != layout.rows:
            raise ValueError(
                f"{self.source}: table has {self.rows} rows but {layout.name} frames use "
                f"{layout.rows}; pair the capture with its own .cal"
            )

    def angles_rad(
        self, layout: Layout, *, exact_pi: bool = False
    ) -> tuple[np.ndarray, np.ndarray]:
        """(azimuth, elevation) of every slot of a frame of ``layout``, radians, (N,) float64."""
        key_a, key_e = ("azi", layout, exact_pi), ("ele", layout, exact_pi)
        if key_a not in self._cache:
            self._check_rows(layout)
            t = slot_tables(layout)
            rad = (math.pi if exact_pi else VENDOR_PI) / 180.0
            for key, table in ((key_a, self.azimuth_deg), (key_e, self.elevation_deg)):
                a = table[t.row, t.fov] * rad
                a.setflags(write=False)
                self._cache[key] = a
        return self._cache[key_a], self._cache[key_e]

    def directions(self, layout: Layout, *, exact_pi: bool = False) -> np.ndarray:
        """Unit vectors of every slot of a frame of ``layout``, computed once per layout.

        Returns
        -------
        (N, 3) float64, unitless, in packet order; ``xyz = distance[:, None] * directions``.

        Raises
        ------
        ValueError : the table's row count does not fit the layout.
        """
        key = ("dir", layout, exact_pi)
        dirs = self._cache.get(key)
        if dirs is None:
            azi, ele = self.angles_rad(layout, exact_pi=exact_pi)
            dirs = unit_vectors_rad(azi, ele)
            dirs.setflags(write=False)
            self._cache[key] = dirs
        return dirs


    def directions_by_axis(self, layout: Layout, *, exact_pi: bool = False) -> np.ndarray:
        """:meth:`directions` as (3, N) float64, one contiguous row per axis x, y, z."""
        key = ("axes", layout, exact_pi)
        axes = self._cache.get(key)
        if axes is None:
            axes = np.ascontiguousarray(self.directions(layout, exact_pi=exact_pi).T)
            axes.setflags(write=False)
            self._cache[key] = axes
        return axes


def unit_vectors_rad(azimuth_rad: np.ndarray, elevation_rad: np.ndarray) -> np.ndarray:
    """(N, 3) float64 unit vectors of azimuth/elevation pairs in radians (module docstring axes)."""
    ce = np.cos(elevation_rad)
    return np.stack([ce * np.sin(azimuth_rad), ce * np.cos(azimuth_rad), np.sin(elevation_rad)],
                    axis=-1)  # fmt: skip


# ---------------------------------------------------------------------------------- .cal files


def load_calibration(path: str | os.PathLike[str]) -> AngleTable:
    """Read a ``.cal`` text table (headerless or with ``#``/``VERSION``/``Mode`` header lines).

    Each data line is ``index a0 e0 a1 e1 … a7 e7`` (1-based index, degrees). The row count must
    fit the ``Mode`` line when there is one (6400, or 3200 / 1600 for ``_1_2`` / ``_1_4``).

    Raises
    ------
    ValueError : a malformed line (the message names the file and line) or a wrong row count.
    FileNotFoundError : no such file.
    """
    p = Path(path)
    with open(p, encoding="ascii", errors="replace") as f:
        lines = f.read().splitlines()
    mode, first = _header(lines)
    try:
        a = _parse_fast(lines[first:])
    except ValueError:
        # Parsed again line by line only to say which line is wrong, and how.
        a = _parse_checked(lines, first, p)
    if mode is not None:
        suffix = mode.rsplit("_160", 1)[-1].lstrip("_") if "_160" in mode else ""
        want = _ROWS_FOR_MODE.get(suffix)
        if want is not None and want != len(a):
            raise ValueError(f"{p}: {len(a)} rows but its Mode {mode} needs {want}")
    return AngleTable(a[:, 1::2].copy(), a[:, 2::2].copy(), mode=mode, source=str(p))


def _header(lines: list[str]) -> tuple[str | None, int]:
    """The ``Mode`` named before the first row (or None) and the index of the first row."""
    mode = None
    for i, line in enumerate(lines):
        text = line.strip()
        if text.startswith("Mode"):
            mode = text.split()[-1]
        elif text and not text.startswith(("#", "VERSION")):
            return mode, i
    return mode, len(lines)


def _parse_fast(rows: list[str]) -> np.ndarray:
    """The table's rows in one call of numpy's C parser: a 6400-row table in ~6 ms, against
    ~20 ms line by line, the interpreter lock held either way (the app loads one as a capture
    starts). ValueError for anything it does not take whole (a comment among the rows
    included: the checked parse takes those); :func:`_parse_checked` says why."""
    if not rows:
        raise ValueError("no rows")
    a = np.loadtxt(rows, dtype=np.float64, comments=None, ndmin=2)
    if a.shape[0] == 0 or a.shape[1] != 1 + 2 * N_FOV:
        raise ValueError("not a whole table")
    if not np.array_equal(a[:, 0], np.arange(1, a.shape[0] + 1)):
        raise ValueError("row indices out of order")
    return a


def _parse_checked(lines: list[str], first: int, p: Path) -> np.ndarray:
    """The rows from ``lines[first]`` on, line by line, each checked: the first fault raises,
    naming the line."""
    rows: list[list[float]] = []
    for lineno, line in enumerate(lines[first:], first + 1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        parts = text.split()
        if len(parts) != 1 + 2 * N_FOV:
            raise ValueError(f"{p}:{lineno}: {len(parts)} columns, expected {1 + 2 * N_FOV}")
        try:
            values = [float(v) for v in parts]
        except ValueError as exc:
            raise ValueError(f"{p}:{lineno}: not a number in {text[:40]!r}") from exc
        if values[0] != len(rows) + 1:
            raise ValueError(f"{p}:{lineno}: row index {parts[0]}, expected {len(rows) + 1}")
        rows.append(values)
    if not rows:
        raise ValueError(f"{p}: no calibration rows")
    return np.asarray(rows, dtype=np.float64)


def table_from_pairs(
    pairs: np.ndarray, *, mode: str | None = None, source: str = "<table>"
) -> AngleTable:
    """A table from (azimuth, elevation) pairs in file order (row-major: row, FOV 0…7)."""
    pairs = np.asarray(pairs, dtype=np.float64).reshape(-1, N_FOV, 2)
    return AngleTable(pairs[..., 0].copy(), pairs[..., 1].copy(), mode=mode, source=source)


def parse_cal_packets(data: bytes, *, source: str = "<cal packets>") -> AngleTable:
    """A table from back-to-back 1040-byte ``CAL`` packets (spec §4.2).

    Packet s holds pairs 128·s … 128·s + 127 as big-endian float32 at bytes 16–1039; packets
    may come in any order (their seq at bytes 9–10 places them).
    """
    if len(data) % CAL_PACKET_LEN:
        raise ValueError(f"{source}: {len(data)} B is not a whole number of CAL packets")
    pk = np.frombuffer(data, dtype=np.uint8).reshape(-1, CAL_PACKET_LEN)
    bad = np.flatnonzero((pk[:, 0] != ord("C")) | (pk[:, 1] != ord("A")) | (pk[:, 2] != ord("L")))
    if bad.size:
        raise ValueError(f"{source}: packet {bad[0]} does not start with 'CAL'")
    seq = (pk[:, 9].astype(np.int64) << 8) | pk[:, 10]
    n = len(pk)
    if sorted(seq.tolist()) != list(range(n)):
        raise ValueError(f"{source}: CAL packet sequence numbers are not 0…{n - 1}")
    floats = pk[:, 16:].view(">f4").astype(np.float64)
    ordered = np.empty_like(floats)
    ordered[seq] = floats
    code = bytes(pk[0, 3:9]).decode("ascii", "replace")
    ds = {1: "_1_2", 2: "_1_4"}.get(int(pk[0, 13]), "") if code.startswith("30S_") else ""
    if code.startswith("30S+"):
        # An ML30S+ table says so in its header, as the vendor's ML30S+ files do.
        mode: str | None = "ML30SPlus_160"
    else:
        mode = f"ML30S_160{ds}" if ds else None
    return table_from_pairs(ordered, mode=mode, source=source)


class CalCollector:
    """Gathers the 1040-byte CAL packets a device broadcasts when angle sending is on (§4.2).

    :meth:`add` returns the table once every packet of the set has arrived (400, 200 or 100 by
    the first packet's code and mode byte), else None; repeats and strays are ignored.
    """

    def __init__(self, *, source: str = "<cal broadcast>") -> None:
        self.source = source
        self._packets: dict[int, bytes] = {}
        self._expected: int | None = None

    @staticmethod
    def is_cal_packet(buf: bytes) -> bool:
        return len(buf) == CAL_PACKET_LEN and buf[:3] == b"CAL"

    def add(self, buf: bytes) -> AngleTable | None:
        if not self.is_cal_packet(buf):
            return None
        if self._expected is None:
            mode = buf[13] if buf[3:9].startswith(b"30S_") else 0
            self._expected = _PACKETS_FOR_MODE.get(mode, 400)
        seq = int.from_bytes(buf[9:11], "big")
        if seq >= self._expected:
            # A stray from another set (or a corrupt seq): kept, it would hold the count at
            # ``expected`` without ever completing the set.
            log.debug("%s: CAL packet seq %d beyond the %d of the set; ignored",
                      self.source, seq, self._expected)  # fmt: skip
            return None
        self._packets.setdefault(seq, buf)
        if len(self._packets) < self._expected:
            return None
        data = b"".join(self._packets[i] for i in range(self._expected))
        self._packets.clear()
        return parse_cal_packets(data, source=self.source)


def _recv_exact(sock: socket.socket, n: int, where: str) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        try:
            chunk = sock.recv(n - len(buf))
        except TimeoutError as exc:
            raise DeviceTimeout(f"{where}: no answer after {len(buf)} of {n} B") from exc
        except OSError as exc:
            raise LinkLost(f"{where}: {exc}") from exc
        if not chunk:
            raise LinkLost(f"{where}: connection closed after {len(buf)} of {n} B")
        buf += chunk
    return bytes(buf)


def _check_ack(ack: bytes, where: str) -> None:
    # Only bytes 2 and 3 are checked, as the vendor clients do.
    if ack[2] != 0 or ack[3] != 0:
        raise DeviceError(ack[2] << 8 | ack[3], f"calibration read refused (ack {ack.hex()})",
                          where=where)  # fmt: skip


def sum16(data: bytes) -> int:
    """The ML30S+ B1 frame checksum: the plain byte sum, truncated to 16 bits."""
    return sum(data) & 0xFFFF


def _read_cal_packets(sock: socket.socket, model: str, where: str) -> AngleTable:
    sock.sendall(CAL_COMMANDS[model])
    _check_ack(_recv_exact(sock, 4, where), where)
    first = _recv_exact(sock, CAL_PACKET_LEN, where)
    if first[:3] != b"CAL":
        raise DeviceError(0, f"reply is not a CAL packet ({first[:16].hex()})", where=where)
    mode = 0 if model == "ML30S+" else first[13]
    if mode not in _PACKETS_FOR_MODE:
        raise DeviceError(mode, "unknown downsample mode in CAL packet", where=where)
    n = _PACKETS_FOR_MODE[mode]
    rest = _recv_exact(sock, CAL_PACKET_LEN * (n - 1), where)
    _check_ack(_recv_exact(sock, 4, where), where)
    log.info("%s: read %d calibration packets", where, n)
    return parse_cal_packets(first + rest, source=where)


def _read_plus_b1(sock: socket.socket, where: str) -> AngleTable:
    sock.sendall(B1_COMMAND_BODY + sum16(B1_COMMAND_BODY).to_bytes(2, "big"))
    head = _recv_exact(sock, 5, where)
    body = _recv_exact(sock, int.from_bytes(head[2:4], "big"), where)
    if len(body) < 2 or sum16(head + body[:-2]) != int.from_bytes(body[-2:], "big"):
        raise DeviceError(0, f"reply checksum does not match ({(head + body).hex()})", where=where)
    if head[4] != 0:
        raise DeviceError(head[4], "calibration read refused", where=where)
    total = int.from_bytes(body[:4], "big") if len(body) == 6 else None
    payload = bytearray()
    mode = 0
    while total is None or len(payload) < total:
        chunk_head = _recv_exact(sock, B1_CHUNK_HEADER, where)
        data = _recv_exact(sock, int.from_bytes(chunk_head[-2:], "big"), where)
        if len(data) < 2 or sum16(chunk_head + data[:-2]) != int.from_bytes(data[-2:], "big"):
            raise DeviceError(0, f"chunk at byte {len(payload)}: checksum mismatch", where=where)
        payload += data[:-2]
        mode = chunk_head[25]
        if total is None:
            if mode not in _B1_BYTES_FOR_MODE:
                raise DeviceError(mode, "unknown downsample mode in chunk header", where=where)
            total = _B1_BYTES_FOR_MODE[mode]
    pairs = np.frombuffer(bytes(payload[:total]), dtype=">f4").reshape(-1, 2)
    suffix = {1: "_1_2", 2: "_1_4"}.get(mode, "")
    log.info("%s: read %d calibration bytes", where, total)
    return table_from_pairs(pairs, mode=f"ML30SPlus_160{suffix}" if suffix else None, source=where)


def read_calibration_tcp(
    host: str, *, port: int = TCP_PORT, model: str = "ML30S", timeout_s: float = 5.0
) -> AngleTable:
    """Read the angle table from a device over TCP (spec §4.2).

    ``"ML30S"`` (A1/B1) and ``"ML30S+"`` (A1): the model's 4-byte read command, a 4-byte
    acknowledgement, 400 / 200 / 100 CAL packets (full, 1/2, 1/4: the first packet's mode byte
    says which), a final acknowledgement. ``"ML30S+ B1"``: a checksummed command frame, a
    checksummed reply giving the byte count, then checksummed chunks of the float stream.

    Raises
    ------
    ValueError : unknown ``model``.
    DeviceTimeout, LinkLost, DeviceError : the device does not answer, drops the link, refuses
        or sends a frame whose checksum does not match.
    """
    if model not in MODELS:
        raise ValueError(f"model={model!r}: expected one of {', '.join(MODELS)}")
    where = f"tcp://{host}:{port}"
    try:
        sock = socket.create_connection((host, port), timeout=timeout_s)
    except TimeoutError as exc:
        raise DeviceTimeout(f"{where}: connect timed out") from exc
    except OSError as exc:
        raise LinkLost(f"{where}: {exc}") from exc
    with sock:
        if model == "ML30S+ B1":
            return _read_plus_b1(sock, where)
        return _read_cal_packets(sock, model, where)


def save_calibration(cal: AngleTable, path: str | os.PathLike[str]) -> None:
    """Write ``cal`` as a ``.cal`` text file (3 decimals, the vendor's format), atomically."""
    p = Path(path)
    lines: list[str] = []
    if cal.mode is not None:
        lines += ["VERSION 0.1", f"Mode {cal.mode}"]
    inter = np.empty((cal.rows, 2 * N_FOV), dtype=np.float64)
    inter[:, 0::2] = cal.azimuth_deg
    inter[:, 1::2] = cal.elevation_deg
    for i, row in enumerate(inter, 1):
        lines.append(f"{i} " + " ".join(f"{v:.3f}" for v in row))
    atomic_write_text(p, "\n".join(lines) + "\n", encoding="ascii")
