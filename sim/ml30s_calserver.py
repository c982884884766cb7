"""A stand-in for the ML-30S's TCP control port that serves a real angle table (spec §4.2).

The device answers ``BA 07 00 00`` (ML30S A1/B1) or ``BA 0D 0A 00`` (ML30S+ A1) with a 4-byte
acknowledgement, then the table as back-to-back 1040-byte ``CAL`` packets (400, 200 or 100 for a
full, 1/2 or 1/4 table), then a final acknowledgement. The ML30S+ B1 command is a 9-byte frame
``BA 00 01 00 02 0B 02`` + 16-bit byte-sum; it is answered by a checksummed reply with the byte
count, then the float stream in checksummed chunks behind 30-byte headers. Written from the spec:
the table text is parsed and the frames built here, never through the driver that reads them.

``fault`` makes the server misbehave the ways a device can: ``"nack"`` refuses the command,
``"hangup"`` closes the connection halfway through the table, ``"silent"`` never answers,
``"badsum"`` corrupts a checksum (ML30S+ B1).
"""

from __future__ import annotations

import logging
import os
import socket
import struct
import threading
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

CMD_ML30S = b"\xba\x07\x00\x00"
CMD_ML30S_PLUS = b"\xba\x0d\x0a\x00"
PAIRS_PER_PACKET = 128
CMD_B1_HEAD = b"\xba\x00\x01\x00"  # first 4 of the 9-byte ML30S+ B1 frame
B1_BODY = b"\xba\x00\x01\x00\x02\x0b\x02"
B1_CHUNK_BYTES = 1024
FAULTS = (None, "nack", "hangup", "silent", "badsum")


def _sum16(data: bytes) -> int:
    return sum(data) & 0xFFFF


def b1_frames(pairs: np.ndarray, *, mode: int, fault: str | None = None) -> list[bytes]:
    """The ML30S+ B1 answer: reply header + body, then each chunk (30-byte header + data + sum)."""
    stream = np.asarray(pairs, dtype=">f4").tobytes()
    head = b"\xba\x00" + (6).to_bytes(2, "big") + (1 if fault == "nack" else 0).to_bytes(1, "big")
    body = len(stream).to_bytes(4, "big")
    out = [head + body + _sum16(head + body).to_bytes(2, "big")]
    for i in range(0, len(stream), B1_CHUNK_BYTES):
        data = stream[i : i + B1_CHUNK_BYTES]
        hdr = bytearray(30)
        hdr[0:2] = b"\xba\x00"
        hdr[2:4] = (i // B1_CHUNK_BYTES).to_bytes(2, "big")
        hdr[25] = mode
        hdr[28:30] = (len(data) + 2).to_bytes(2, "big")
        total = _sum16(bytes(hdr) + data) ^ (1 if fault == "badsum" and i else 0)
        out.append(bytes(hdr) + data + total.to_bytes(2, "big"))
    return out


def cal_pairs(path: str | os.PathLike[str]) -> np.ndarray:
    """(rows × 8, 2) float64 (azimuth, elevation) pairs of a ``.cal`` file, in file order."""
    lines = [
        ln for ln in Path(path).read_text(encoding="ascii").splitlines()
        if ln.strip() and not ln.lstrip().startswith(("#", "VERSION", "Mode"))
    ]  # fmt: skip
    table = np.array([ln.split() for ln in lines], dtype=np.float64)
    if table.ndim != 2 or table.shape[1] != 17:
        raise ValueError(f"{path}: expected rows of 17 columns")
    return table[:, 1:].reshape(-1, 2)


def cal_packets(pairs: np.ndarray, *, code: bytes, mode: int) -> list[bytes]:
    """The 1040-byte CAL packets of a table: 'CAL', 6-byte code, BE seq, mode at 13, floats."""
    if len(code) != 6:
        raise ValueError(f"code={code!r}: must be 6 bytes")
    floats = np.asarray(pairs, dtype=">f4").reshape(-1, 2 * PAIRS_PER_PACKET)
    return [
        b"CAL" + code + struct.pack(">HBBBBB", seq, 0, 0, mode, 0, 0) + body.tobytes()
        for seq, body in enumerate(floats)
    ]


class CalServer:
    """Serve one ``.cal`` table over TCP on loopback, in a thread; a context manager.

    Parameters
    ----------
    cal_path : the table to serve.
    host, port : where to listen (port 0 picks a free one; see ``address``).
    fault : one of ``FAULTS``.
    """

    def __init__(
        self,
        cal_path: str | os.PathLike[str],
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        fault: str | None = None,
    ) -> None:
        if fault not in FAULTS:
            raise ValueError(f"fault={fault!r}: expected one of {FAULTS}")
        self.pairs = cal_pairs(cal_path)
        rows = len(self.pairs) // 8
        modes = {6400: 0, 3200: 1, 1600: 2}
        if rows not in modes:
            raise ValueError(f"{cal_path}: {rows} rows; the device serves 6400, 3200 or 1600")
        self.mode = modes[rows]
        self.fault = fault
        self.requests = 0
        self._listener = socket.create_server((host, port))
        self._listener.settimeout(0.2)
        self.address: tuple[str, int] = self._listener.getsockname()[:2]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="ml30s-calserver", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            with conn:
                try:
                    self._answer(conn)
                except OSError as exc:
                    log.info("calserver: client went away: %s", exc)

    @staticmethod
    def _recv(conn: socket.socket, n: int) -> bytes | None:
        """Exactly ``n`` bytes, or None when the client hangs up first."""
        buf = b""
        while len(buf) < n:
            chunk = conn.recv(n - len(buf))
            if not chunk:
                return None
            buf += chunk
        return buf

    def _answer(self, conn: socket.socket) -> None:
        conn.settimeout(2.0)
        cmd = self._recv(conn, 4)
        if cmd is None:
            return
        self.requests += 1
        if self.fault == "silent":
            self._stop.wait(3.0)
            return
        if cmd == CMD_B1_HEAD:
            self._answer_b1(conn, cmd)
            return
        if cmd not in (CMD_ML30S, CMD_ML30S_PLUS) or self.fault == "nack":
            conn.sendall(cmd[:2] + b"\xff\xff")
            return
        plus = cmd == CMD_ML30S_PLUS
        code = b"30S+A1" if plus else b"30S_A1"
        packets = cal_packets(self.pairs, code=code, mode=0 if plus else self.mode)
        conn.sendall(cmd[:2] + b"\x00\x00")
        if self.fault == "hangup":
            conn.sendall(b"".join(packets[: len(packets) // 2]))
            return
        conn.sendall(b"".join(packets))
        conn.sendall(cmd[:2] + b"\x00\x00")

    def _answer_b1(self, conn: socket.socket, first4: bytes) -> None:
        rest = self._recv(conn, 5)
        if rest is None:
            return
        frame = first4 + rest
        if frame[:7] != B1_BODY or int.from_bytes(frame[7:9], "big") != _sum16(B1_BODY):
            log.info("calserver: bad ML30S+ B1 command %s", frame.hex())
            return
        frames = b1_frames(self.pairs, mode=self.mode, fault=self.fault)
        if self.fault == "nack":
            conn.sendall(frames[0])
            return
        if self.fault == "hangup":
            frames = frames[: len(frames) // 2]
        conn.sendall(b"".join(frames))

    def close(self) -> None:
        self._stop.set()
        self._listener.close()
        self._thread.join(timeout=5)

    def __enter__(self) -> CalServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
