"""ML-30S heartbeats (UDP 55000, about 1 Hz, broadcast) for device discovery (spec §7.3).

Two layouts are known: the 138-byte ``ZVSHEARTBEAT`` of the ML30S A1/B1/B2 (documented by the
vendor) and the 512-byte ``zvision`` of the ML30S+ A1 (observed: serial at 25, IP at 59, data
port at 63). Other tags are reported with their model and address only.
"""

from __future__ import annotations

import ipaddress
import logging
import time
from dataclasses import asdict, dataclass
from typing import Any

from drivers.ml30s.live import open_udp_socket

log = logging.getLogger(__name__)

HEARTBEAT_PORT = 55000
HEARTBEAT_RCVBUF_BYTES = 1 << 16
MIN_LEN = 48  # the vendor SDK accepts any heartbeat of at least this length

_TAGS = (  # longest first, so "ZVSML30S+" is not taken for a shorter tag
    (b"ZVSHEARTBEAT", "ML30S"),
    (b"ZVSML30S+", "ML30S+ B1"),
    (b"ZVSMLXS", "MLXS"),
    (b"zvision", "ML30S+"),
)
_ECHO_MODES = {
    1: "single first", 2: "single strongest", 4: "single last",
    3: "dual first+strongest", 5: "dual first+last", 6: "dual strongest+last",
}  # fmt: skip


@dataclass(frozen=True)
class Heartbeat:
    """What one heartbeat says about its device.

    model : from the tag. serial : the device serial ("" when the layout is unknown).
    ip : the device's own address as it reports it (else the datagram's source).
    data_port : where it sends point packets (None when unknown).
    dest_ip, time_sync, echo_mode, downsample : from the ML30S layout, else None.
    source : (ip, port) the datagram came from. t_ns : host time it arrived.
    """

    model: str
    serial: str
    ip: str
    data_port: int | None
    source: tuple[str, int]
    t_ns: int
    dest_ip: str | None = None
    time_sync: str | None = None
    echo_mode: str | None = None
    downsample: int | None = None

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _ascii(b: bytes) -> str:
    return b.split(b"\x00", 1)[0].decode("ascii", "replace").strip()


def _ip(b: bytes) -> str:
    return str(ipaddress.IPv4Address(b))


def parse_heartbeat(payload: bytes, *, source: tuple[str, int] = ("", 0), t_ns: int = 0):
    """A :class:`Heartbeat` from a UDP-55000 payload, or None when it is not one."""
    if len(payload) < MIN_LEN:
        return None
    model = next((m for tag, m in _TAGS if payload.startswith(tag)), None)
    if model is None:
        return None
    if model == "ML30S" and len(payload) >= 138:
        sync = {1: "PTP", 2: "GPS"}.get(payload[72], f"0x{payload[72]:02x}")
        return Heartbeat(
            model=model, serial=_ascii(payload[14:32]), ip=_ip(payload[64:68]),
            data_port=int.from_bytes(payload[68:72], "big"), source=source, t_ns=t_ns,
            dest_ip=_ip(payload[73:77]), time_sync=sync,
            echo_mode=_ECHO_MODES.get(payload[92], f"0x{payload[92]:02x}"),
            downsample={0: 1, 1: 2, 2: 4}.get(payload[97]),
        )  # fmt: skip
    if model == "ML30S+" and len(payload) >= 67:
        return Heartbeat(
            model=model, serial=_ascii(payload[25:43]), ip=_ip(payload[59:63]),
            data_port=int.from_bytes(payload[63:67], "big"), source=source, t_ns=t_ns,
        )  # fmt: skip
    return Heartbeat(model=model, serial="", ip=source[0], data_port=None, source=source, t_ns=t_ns)


def discover(
    *, timeout_s: float = 2.5, port: int = HEARTBEAT_PORT, host: str = ""
) -> list[Heartbeat]:
    """Devices heard on the heartbeat port within ``timeout_s`` (one entry per serial and IP).

    Heartbeats come about once a second, so the default listens long enough for two of them.

    Raises
    ------
    ValueError : ``timeout_s`` is not positive.
    LinkLost : the port cannot be bound (the message names it).
    """
    if not timeout_s > 0:
        raise ValueError(f"timeout_s={timeout_s!r}: must be > 0")
    heard: dict[tuple[str, str], Heartbeat] = {}
    # The data port's socket setup, which names the port in LinkLost when it cannot be bound
    # (another program holding it); a beat a second needs no more than a small buffer.
    with open_udp_socket(port, host=host, rcvbuf_bytes=HEARTBEAT_RCVBUF_BYTES) as sock:
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            sock.settimeout(left)
            try:
                data, src = sock.recvfrom(2048)
            except TimeoutError:
                break
            hb = parse_heartbeat(data, source=src, t_ns=time.time_ns())
            if hb is None:
                log.debug("%s: %d-byte datagram on the heartbeat port is not one", src, len(data))
                continue
            heard.setdefault((hb.serial, hb.ip), hb)
    return sorted(heard.values(), key=lambda h: (h.ip, h.serial))
