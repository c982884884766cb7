"""A stand-in for the ML-30S's TCP control port that serves a real angle table (spec §4.2).

The device answers ``BA 07 00 00`` (ML30S A1/B1) or ``BA 0D 0A 00`` (ML30S+ A1) with a 4-byte
acknowledgement, then the table as back-to-back 1040-byte ``CAL`` packets (400, 200 or 100 for a
full, 1/2 or 1/4 table), then a final acknowledgement. Written from the spec: the table text is
parsed and the packets built here, never through the driver that reads them.

``fault`` makes the server misbehave the ways a device can: ``"nack"`` refuses the command,
``"hangup"`` closes the connection halfway through the table, ``"silent"`` never answers.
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
FAULTS = (None, "nack", "hangup", "silent")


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

    def _answer(self, conn: socket.socket) -> None:
        conn.settimeout(2.0)
        cmd = b""
        while len(cmd) < 4:
            chunk = conn.recv(4 - len(cmd))
            if not chunk:
                return
            cmd += chunk
        self.requests += 1
        if self.fault == "silent":
            self._stop.wait(3.0)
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

    def close(self) -> None:
        self._stop.set()
        self._listener.close()
        self._thread.join(timeout=5)

    def __enter__(self) -> CalServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
