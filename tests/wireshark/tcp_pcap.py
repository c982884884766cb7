"""A TCP conversation written as a classic pcap (raw IPv4 link type), from the bytes each side sent.

The sim's table server runs on loopback; what its client sent and received is replayed here as
one TCP connection (handshake, data cut into MSS-sized segments, close), so tshark reassembles the
stream as it would from a capture of the wire. Timestamps are synthetic, 100 µs apart.
"""

from __future__ import annotations

import struct
from pathlib import Path

from drivers.pcap import _ip_checksum

LINKTYPE_RAW = 101
SYN, FIN, PSH, ACK = 0x02, 0x01, 0x08, 0x10


class _Side:
    def __init__(self, ip: bytes, port: int, isn: int) -> None:
        self.ip, self.port, self.seq = ip, port, isn


def _segment(src: _Side, dst: _Side, flags: int, data: bytes = b"") -> bytes:
    tcp = struct.pack("!HHIIBBHHH", src.port, dst.port, src.seq, dst.seq, 5 << 4, flags, 65535,
                      0, 0)
    total = 20 + len(tcp) + len(data)
    ip = bytearray(struct.pack("!BBHHHBBH4s4s", 0x45, 0, total, 0, 0x4000, 64, 6, 0, src.ip,
                               dst.ip))
    struct.pack_into("!H", ip, 10, _ip_checksum(bytes(ip)))
    src.seq = (src.seq + len(data) + (1 if flags & (SYN | FIN) else 0)) & 0xFFFFFFFF
    return bytes(ip) + tcp + data


def write_tcp_conversation(path: Path, *, request: bytes, response: bytes, server_port: int,
                           mss: int = 1448) -> int:
    """Write client → server ``request`` and server → client ``response``; returns records."""
    client = _Side(bytes([127, 0, 0, 1]), 40000, 1000)
    server = _Side(bytes([127, 0, 0, 1]), server_port, 500000)
    packets = [_segment(client, server, SYN), _segment(server, client, SYN | ACK),
               _segment(client, server, ACK), _segment(client, server, PSH | ACK, request)]
    packets += [_segment(server, client, PSH | ACK, response[i:i + mss])
                for i in range(0, len(response), mss)]
    packets += [_segment(server, client, FIN | ACK), _segment(client, server, FIN | ACK),
                _segment(server, client, ACK)]
    with open(path, "wb") as f:
        f.write(struct.pack("<IHHiIII", 0xA1B2C3D4, 2, 4, 0, 0, 65535, LINKTYPE_RAW))
        for i, pkt in enumerate(packets):
            f.write(struct.pack("<IIII", 1_700_000_000, 100 * i, len(pkt), len(pkt)) + pkt)
    return len(packets)
