"""UDP datagrams to and from capture files: classic pcap written and read by hand, pcapng read.

Why by hand (``shared/specs/host-stack.md`` §2): a hand reader is 4–5× faster than dpkt and keeps
nanosecond timestamps exact as integers; dpkt's and scapy's writers lose nanoseconds with float
timestamps or misplace the header. pcapng (Wireshark's default save format) is read block by block
with dpkt's block parsers, keeping the interface's ``if_tsresol`` exact as well.

Files written here are classic nanosecond pcap (magic ``0xA1B23C4D``), LINKTYPE_ETHERNET, snaplen
262144, each record a synthesised Ethernet + IPv4 + UDP frame around the payload, so Wireshark,
tcpdump and the vendor's viewer open them. Each record goes to the OS in one ``write`` call, so a
crash leaves every packet already written readable; a reader meeting a torn last record stops there.

Reading understands Ethernet (with any number of 802.1Q/802.1ad VLAN tags), Linux cooked capture
(SLL and SLL2), raw IPv4 and BSD loopback link types. Frames that are not IPv4/UDP, later IP
fragments and other ports are skipped.
"""

from __future__ import annotations

import contextlib
import io
import ipaddress
import itertools
import logging
import os
import socket
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np

from drivers.fileio import OutputError

log = logging.getLogger(__name__)

# Device defaults (shared/specs/ml30s.md §1): the ML-30S sends from 192.168.10.108 to the limited
# broadcast address on port 2368; its source port is not fixed, 2368 is the one old firmware used.
DEFAULT_SRC: tuple[str, int] = ("192.168.10.108", 2368)
DEFAULT_DST: tuple[str, int] = ("255.255.255.255", 2368)

MAGIC_US = 0xA1B2C3D4
MAGIC_NS = 0xA1B23C4D
PCAPNG_SHB = 0x0A0D0D0A
SNAPLEN = 262144
# How much of a capture one batch of records covers. 1 MiB (~5 ML-30S frames) rather than
# 4 MiB: the buffer, the frames decoded from it and their tables then share a core's L2
# instead of the buffer evicting them every chunk; replay 0.46 -> 0.41 ms a frame (CPU
# time, alternating in one process), while 512 kiB pays its per-chunk work too often.
CHUNK_BYTES = 1 << 20
_RECORD_ROOM = 16 + 65536  # a record header and a jumbo frame: what a chunk's torn end can be

LINKTYPE_NULL = 0
LINKTYPE_ETHERNET = 1
LINKTYPE_RAW = 101
LINKTYPE_LINUX_SLL = 113
LINKTYPE_IPV4 = 228
LINKTYPE_LINUX_SLL2 = 276
# DLT_RAW is 12 or 14 on some BSDs; libpcap maps both to raw IP in files from those systems.
_RAW_LINKTYPES = {LINKTYPE_RAW, LINKTYPE_IPV4, 12, 14}

ETHERTYPE_IPV4 = 0x0800
_VLAN_ETHERTYPES = {0x8100, 0x88A8, 0x9100}
IPPROTO_UDP = 17

_ETH_HDR = 14
_IP_HDR = 20
_UDP_HDR = 8
_MAX_UDP_PAYLOAD = 65535 - _IP_HDR - _UDP_HDR


@dataclass(frozen=True)
class UdpDatagram:
    """One UDP datagram as captured.

    t_ns : capture time, host wall clock, ns.
    src, dst : (IPv4 dotted quad, port).
    payload : the UDP payload, as many bytes as the capture holds.
    """

    t_ns: int
    src: tuple[str, int]
    dst: tuple[str, int]
    payload: bytes


# --------------------------------------------------------------------------------------- writing


def _mac_for(ip: ipaddress.IPv4Address, *, is_dst: bool) -> bytes:
    """A plausible MAC: broadcast and multicast as the wire would carry them, else derived."""
    if is_dst and (ip.is_multicast):
        return bytes((0x01, 0x00, 0x5E, ip.packed[1] & 0x7F, ip.packed[2], ip.packed[3]))
    if is_dst and (ip == ipaddress.IPv4Address("255.255.255.255") or ip.packed[3] == 255):
        return b"\xff" * 6
    # Locally administered unicast address carrying the IPv4 address, so hosts stay apart.
    return b"\x02\x00" + ip.packed


def _ip_checksum(header: bytes) -> int:
    words = struct.unpack("!10H", header)
    total = sum(words)
    while total >> 16:
        total = (total & 0xFFFF) + (total >> 16)
    return (~total) & 0xFFFF


def _endpoint(value: tuple[str, int], name: str) -> tuple[ipaddress.IPv4Address, int]:
    try:
        ip = ipaddress.IPv4Address(value[0])
        port = int(value[1])
    except (ValueError, TypeError, IndexError) as exc:
        raise ValueError(f"{name}={value!r}: expected (IPv4 dotted quad, port)") from exc
    if not 0 <= port <= 0xFFFF:
        raise ValueError(f"{name}={value!r}: port must be 0..65535")
    return ip, port


class PcapWriter:
    """Classic nanosecond pcap of UDP datagrams, written incrementally.

    Parameters
    ----------
    path : file to create (truncated if it exists: the caller decides whether it may,
        :func:`drivers.fileio.check_output`).

    Each :meth:`write_udp` hands one complete record to the OS, so everything written survives
    the process dying; :meth:`flush` is therefore cheap, and :meth:`sync` also asks the OS to put
    it on the disk (``fsync``, against power loss). Use as a context manager or call
    :meth:`close`.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        try:
            self._f: BinaryIO | None = open(self.path, "wb", buffering=0)  # noqa: SIM115
        except OSError as exc:
            raise OutputError(f"{self.path}: cannot write: {exc.strerror or exc}") from exc
        self._ip_id = 0
        self.packets = 0
        self._size = 0
        # The last (src, dst) and its link header, addresses and ports: a receiver writes every
        # datagram of its stream with the same pair, and parsing them again for each took half
        # the call.
        self._pair: tuple[object, object] | None = None
        self._link_header = (b"", b"", b"", 0, 0)
        self._write(struct.pack("<IHHiIII", MAGIC_NS, 2, 4, 0, 0, SNAPLEN, LINKTYPE_ETHERNET))

    def _write(self, data: bytes) -> None:
        f = self._f
        if f is None:
            raise ValueError(f"{self.path}: pcap writer is closed")
        view = memoryview(data)
        try:
            while view:
                # An unbuffered write may be partial (signals, full pipes); finish the record.
                n = f.write(view)
                view = view[n or 0 :]
        except OSError as exc:
            # A full disk (or a file size limit) mid-record: cut the file back to its last
            # whole record, so what was recorded stays a readable capture, and say so.
            with contextlib.suppress(OSError):
                f.truncate(self._size)
            self.close()
            raise OutputError(
                f"{self.path}: cannot write: {exc.strerror or exc} "
                f"(the {self.packets} packets before it are kept)"
            ) from exc
        self._size += len(data)

    def write_udp(
        self,
        payload: bytes,
        t_ns: int,
        *,
        src: tuple[str, int] = DEFAULT_SRC,
        dst: tuple[str, int] = DEFAULT_DST,
    ) -> None:
        """Append one datagram captured at host time ``t_ns`` (ns since the Unix epoch)."""
        if len(payload) > _MAX_UDP_PAYLOAD:
            raise ValueError(f"payload of {len(payload)} B exceeds the UDP maximum")
        if t_ns < 0:
            raise ValueError(f"t_ns={t_ns}: must be >= 0")
        eth, src_packed, dst_packed, src_port, dst_port = self._link(src, dst)
        udp_len = _UDP_HDR + len(payload)
        ip_len = _IP_HDR + udp_len
        self._ip_id = (self._ip_id + 1) & 0xFFFF
        ip = bytearray(
            struct.pack(
                "!BBHHHBBH4s4s",
                0x45, 0, ip_len, self._ip_id, 0x4000, 64, IPPROTO_UDP, 0,
                src_packed, dst_packed,
            )
        )  # fmt: skip
        struct.pack_into("!H", ip, 10, _ip_checksum(bytes(ip)))
        # UDP checksum 0 = "not computed", allowed over IPv4; Wireshark shows it as absent.
        udp = struct.pack("!HHHH", src_port, dst_port, udp_len, 0)
        frame_len = _ETH_HDR + ip_len
        sec, nsec = divmod(int(t_ns), 1_000_000_000)
        rec = struct.pack("<IIII", sec, nsec, frame_len, frame_len)
        self._write(b"".join((rec, eth, ip, udp, payload)))
        self.packets += 1

    def _link(self, src: tuple[str, int], dst: tuple[str, int]
              ) -> tuple[bytes, bytes, bytes, int, int]:
        if (src, dst) != self._pair:
            src_ip, src_port = _endpoint(src, "src")
            dst_ip, dst_port = _endpoint(dst, "dst")
            eth = (_mac_for(dst_ip, is_dst=True) + _mac_for(src_ip, is_dst=False)
                   + struct.pack("!H", ETHERTYPE_IPV4))
            self._pair = (src, dst)
            self._link_header = (eth, src_ip.packed, dst_ip.packed, src_port, dst_port)
        return self._link_header

    def flush(self) -> None:
        """Hand anything buffered to the OS (records already go out whole, one write each)."""
        if self._f is not None:
            self._f.flush()

    def sync(self) -> None:
        """Ask the OS to commit what was written to the disk (``fsync``)."""
        if self._f is not None:
            self._f.flush()
            os.fsync(self._f.fileno())

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None

    def __enter__(self) -> PcapWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------------------- reading


def _ip_offset(linktype: int, frame: bytes) -> int | None:
    """Offset of the IPv4 header in a link-layer frame, or None when it carries no IPv4."""
    if linktype == LINKTYPE_ETHERNET and frame[12:14] == b"\x08\x00":
        return _ETH_HDR  # the common case first: untagged IPv4
    if linktype == LINKTYPE_ETHERNET:
        off, etype = 12, -1
        while len(frame) >= off + 2:
            etype = int.from_bytes(frame[off : off + 2], "big")
            if etype not in _VLAN_ETHERTYPES:
                break
            off += 4  # a VLAN tag: TPID already read, 2 bytes TCI, then the next EtherType
        return off + 2 if etype == ETHERTYPE_IPV4 else None
    if linktype == LINKTYPE_LINUX_SLL:
        if len(frame) < 16:
            return None
        return 16 if int.from_bytes(frame[14:16], "big") == ETHERTYPE_IPV4 else None
    if linktype == LINKTYPE_LINUX_SLL2:
        if len(frame) < 20:
            return None
        return 20 if int.from_bytes(frame[0:2], "big") == ETHERTYPE_IPV4 else None
    if linktype in _RAW_LINKTYPES:
        return 0
    if linktype == LINKTYPE_NULL:
        if len(frame) < 4:
            return None
        # The address family is in the writer's byte order; AF_INET is 2 everywhere.
        family = int.from_bytes(frame[0:4], "little")
        family = family if family < 0x10000 else int.from_bytes(frame[0:4], "big")
        return 4 if family == 2 else None
    return None


# What a reader found torn, so a file read twice (its data port found first, then its frames)
# warns once: (path, size, mtime) of each file already warned about.
_TORN_WARNED: set[tuple[str, int, int]] = set()


def _warn_torn(key: tuple[str, int, int], msg: str, *args: object) -> None:
    if key in _TORN_WARNED:
        log.debug(msg, *args)
    else:
        _TORN_WARNED.add(key)
        log.warning(msg, *args)


@dataclass(frozen=True)
class _Records:
    """A run of capture records: their bytes and where each lies (arrays of n records).

    data : the records' link-layer frames, back to back with whatever lies between them (for
        a pcap, a view of the buffer the chunk was read into).
    off, incl : int64 offset and captured length of each frame in ``data``.
    t_ns : int64 capture time; linktype : int64 link type of each record.
    """

    data: bytes | memoryview
    off: np.ndarray
    incl: np.ndarray
    t_ns: np.ndarray
    linktype: np.ndarray


def _read_into(f: BinaryIO, view: memoryview) -> int:
    """Fill ``view`` from ``f`` as far as the file goes; the bytes read."""
    got = 0
    while got < len(view):
        k = f.readinto(view[got:])  # type: ignore[attr-defined]
        if not k:
            break
        got += k
    return got


def _classic_chunks(
    f: BinaryIO, head: bytes, name: str, key: tuple[str, int, int], chunk_bytes: int,
    reuse: bool,
) -> Iterator[_Records]:
    magic_le = int.from_bytes(head[:4], "little")
    if magic_le in (MAGIC_US, MAGIC_NS):
        endian = "<"
        magic = magic_le
    else:
        endian = ">"
        magic = int.from_bytes(head[:4], "big")
    scale = 1 if magic == MAGIC_NS else 1000
    rest = f.read(20)
    if len(rest) < 20:
        raise ValueError(f"{name}: truncated pcap header")
    _vmaj, _vmin, _zone, _sig, _snap, network = struct.unpack(endian + "HHiIII", rest)
    # The top bits of the link type field carry FCS information (pcap-linktype(7)).
    linktype = network & 0x0FFFFFFF
    unpack = struct.Struct(endian + "IIII").unpack_from
    words = np.dtype(endian + "u4")
    n = 0
    tail = b""
    store: bytearray | None = None
    while True:
        # The last chunk's torn record first, then the file read straight in behind it: one
        # buffer a chunk (read() then tail + block was two), or with ``reuse`` one for the
        # whole file: a fresh buffer costs its page faults every chunk (4 MiB ones: 0.1 ms a frame
        # of replay in system time).
        need = len(tail) + chunk_bytes
        if store is not None and len(store) >= need:
            buf = store
        else:
            # Room for a torn record on top of the chunk, so the next chunk (the chunk plus
            # this one's torn tail) still fits: sized at ``need`` alone it was made afresh for
            # most chunks, zeroed and faulted in.
            buf = bytearray(need + (_RECORD_ROOM if reuse else 0))
            store = buf if reuse else None
        buf[: len(tail)] = tail
        got = _read_into(f, memoryview(buf)[len(tail) : need])
        end = len(tail) + got
        data = memoryview(buf)[:end]
        arr = np.frombuffer(data, dtype=np.uint8)
        heads: list[np.ndarray] = []  # (k, 4) sec, frac, incl, orig and the record's offset
        starts: list[np.ndarray] = []
        pos = 0
        while pos + 16 <= end:
            incl = unpack(buf, pos)[2]
            if incl > SNAPLEN * 4:
                raise ValueError(
                    f"{name}: record {n + sum(map(len, starts))} claims {incl} bytes; "
                    "file is corrupt"
                )
            if pos + 16 + incl > end:
                break
            # A capture is mostly records of one size: take the run of them in one go, read
            # at a fixed stride, up to the first record of another size.
            stride = 16 + incl
            m = (end - pos) // stride
            hdr = np.lib.stride_tricks.as_strided(arr[pos:], shape=(m, 16), strides=(stride, 1))
            h = np.ascontiguousarray(hdr).view(words)
            other = np.flatnonzero(h[:, 2] != incl)
            k = int(other[0]) if len(other) else m
            heads.append(h[:k])
            starts.append(pos + stride * np.arange(k, dtype=np.int64))
            pos += k * stride
        if starts:
            h = np.concatenate(heads).astype(np.int64)
            off = np.concatenate(starts) + 16
            yield _Records(
                data, off, h[:, 2], h[:, 0] * 1_000_000_000 + h[:, 1] * scale,
                np.full(len(off), linktype, dtype=np.int64),
            )  # fmt: skip
            n += len(off)
        tail = bytes(buf[pos:end])
        if not got:
            break
    if len(tail) >= 16:
        incl = unpack(tail, 0)[2]
        _warn_torn(key, "%s: torn record %d (%d of %d bytes); stopping there",
                   name, n, len(tail) - 16, incl)  # fmt: skip
    elif tail:
        _warn_torn(key, "%s: torn record header after %d packets; stopping there", name, n)


def _read_pcapng(
    f: BinaryIO, name: str, key: tuple[str, int, int]
) -> Iterator[tuple[int, int, bytes]]:
    import dpkt.pcapng as ng

    # Interfaces are numbered per section; each has its own link type and tick length.
    ifaces: list[tuple[int, int, int]] = []  # (linktype, ticks per second, offset s)
    le = True
    while True:
        head = f.read(8)
        if len(head) < 8:
            return
        btype_le = int.from_bytes(head[:4], "little")
        if btype_le == PCAPNG_SHB:
            bom = f.read(4)
            le = bom == b"\x4d\x3c\x2b\x1a"
            blen = int.from_bytes(head[4:8], "little" if le else "big")
            f.read(blen - 12)  # the rest of the section header: options only
            ifaces = []
            continue
        btype, blen = struct.unpack(("<" if le else ">") + "II", head)
        if blen < 12:
            raise ValueError(f"{name}: pcapng block of length {blen} is corrupt")
        body = f.read(blen - 8)
        if len(body) < blen - 8:
            _warn_torn(key, "%s: torn pcapng block; stopping there", name)
            return
        buf = head + body
        if btype == ng.PCAPNG_BT_IDB:
            idb = ng.InterfaceDescriptionBlockLE(buf) if le else ng.InterfaceDescriptionBlock(buf)
            tps, tsoff = 1_000_000, 0
            for opt in idb.opts:
                if opt.code == ng.PCAPNG_OPT_IF_TSRESOL:
                    v = opt.data[0]
                    tps = 2 ** (v & 0x7F) if v & 0x80 else 10 ** (v & 0x7F)
                elif opt.code == ng.PCAPNG_OPT_IF_TSOFFSET:
                    tsoff = struct.unpack(("<" if le else ">") + "q", opt.data[:8])[0]
            ifaces.append((idb.linktype, tps, tsoff))
        elif btype == ng.PCAPNG_BT_EPB:
            epb = ng.EnhancedPacketBlockLE(buf) if le else ng.EnhancedPacketBlock(buf)
            if epb.iface_id >= len(ifaces):
                raise ValueError(f"{name}: packet on undeclared interface {epb.iface_id}")
            linktype, tps, tsoff = ifaces[epb.iface_id]
            ticks = (epb.ts_high << 32) | epb.ts_low
            t_ns = tsoff * 1_000_000_000 + ticks * 1_000_000_000 // tps
            yield linktype, t_ns, bytes(epb.pkt_data)
        elif btype == ng.PCAPNG_BT_SPB and ifaces:
            # Simple packet blocks carry no timestamp; the first interface applies.
            plen = struct.unpack(("<" if le else ">") + "I", body[:4])[0]
            yield ifaces[0][0], 0, bytes(body[4 : 4 + plen])


def _pcapng_chunks(
    f: BinaryIO, name: str, key: tuple[str, int, int], per_chunk: int = 2048
) -> Iterator[_Records]:
    records = _read_pcapng(f, name, key)
    while True:
        got = list(itertools.islice(records, per_chunk))
        if not got:
            return
        incl = np.array([len(r[2]) for r in got], dtype=np.int64)
        off = np.concatenate([[0], np.cumsum(incl)[:-1]]).astype(np.int64)
        yield _Records(
            b"".join(r[2] for r in got), off, incl,
            np.array([r[1] for r in got], dtype=np.int64),
            np.array([r[0] for r in got], dtype=np.int64),
        )  # fmt: skip


def _record_chunks(
    path: str | os.PathLike[str], *, chunk_bytes: int, reuse: bool = False
) -> Iterator[_Records]:
    name = str(path)
    with open(path, "rb", buffering=0) as f:
        st = os.fstat(f.fileno())
        key = (os.path.realpath(name), st.st_size, st.st_mtime_ns)
        head = f.read(4)
        if len(head) < 4:
            raise ValueError(f"{name}: empty or truncated capture file")
        magic = int.from_bytes(head, "little")
        if magic in (MAGIC_US, MAGIC_NS) or int.from_bytes(head, "big") in (MAGIC_US, MAGIC_NS):
            yield from _classic_chunks(f, head, name, key, chunk_bytes, reuse)
        elif magic == PCAPNG_SHB:
            f.seek(0)
            yield from _pcapng_chunks(io.BufferedReader(f, 1 << 20), name, key)
        else:
            raise ValueError(f"{name}: not a pcap or pcapng file (magic 0x{magic:08x})")


def read_frames(path: str | os.PathLike[str]) -> Iterator[tuple[int, int, bytes]]:
    """Every link-layer record of a pcap or pcapng file.

    Yields
    ------
    (linktype, t_ns, frame) : the record's link type, capture time in ns, and its bytes.

    Raises
    ------
    ValueError : the file is neither pcap nor pcapng (the message names it).
    FileNotFoundError : no such file.
    """
    for rec in _record_chunks(path, chunk_bytes=CHUNK_BYTES):
        view = memoryview(rec.data)
        for lt, t, o, n in zip(rec.linktype.tolist(), rec.t_ns.tolist(), rec.off.tolist(),
                               rec.incl.tolist(), strict=True):  # fmt: skip
            yield lt, t, bytes(view[o : o + n])


@dataclass(frozen=True)
class UdpBatch:
    """The IPv4 UDP datagrams of a run of capture records, as arrays (n datagrams, file order).

    t_ns : int64 capture time, ns; src_ip, dst_ip : uint32 addresses (``int(IPv4Address)``);
    src_port, dst_port : int64; start, length : int64 where each payload lies in ``data``
    (as many bytes as the capture holds).
    """

    t_ns: np.ndarray
    src_ip: np.ndarray
    src_port: np.ndarray
    dst_ip: np.ndarray
    dst_port: np.ndarray
    start: np.ndarray
    length: np.ndarray
    data: bytes | memoryview

    def __len__(self) -> int:
        return len(self.t_ns)

    def payload(self, i: int) -> bytes:
        s = int(self.start[i])
        return bytes(memoryview(self.data)[s : s + int(self.length[i])])

    def datagram(self, i: int) -> UdpDatagram:
        """Datagram ``i`` as a :class:`UdpDatagram`."""
        return UdpDatagram(
            int(self.t_ns[i]),
            (socket.inet_ntoa(int(self.src_ip[i]).to_bytes(4, "big")), int(self.src_port[i])),
            (socket.inet_ntoa(int(self.dst_ip[i]).to_bytes(4, "big")), int(self.dst_port[i])),
            self.payload(i),
        )

    def stack(self, rows: np.ndarray, length: int) -> np.ndarray:
        """The payloads of ``rows`` (each ``length`` bytes long) as one (len(rows), length)
        uint8 array: a read-only view of ``data`` where they lie evenly spaced, else a copy."""
        starts = self.start[rows]
        if len(starts) > 1:
            stride = int(starts[1] - starts[0])
            if stride >= length and (np.diff(starts) == stride).all():
                arr = np.frombuffer(self.data, dtype=np.uint8)[int(starts[0]) :]
                return np.lib.stride_tricks.as_strided(
                    arr, shape=(len(starts), length), strides=(stride, 1), writeable=False
                )
        view = memoryview(self.data)
        parts = [view[s : s + length] for s in starts.tolist()]
        return np.frombuffer(b"".join(parts), dtype=np.uint8).reshape(len(parts), length)


def _udp_batch(rec: _Records) -> UdpBatch:
    """The IPv4 UDP datagrams among ``rec``, parsed for all records at once.

    Frames that are not IPv4/UDP and later fragments are dropped (ML-30S datagrams are never
    fragmented, and reassembly is not worth its weight here).
    """
    arr = np.frombuffer(rec.data, dtype=np.uint8)
    last = len(arr) - 1
    off, incl = rec.off, rec.incl

    def byte(rel: np.ndarray) -> np.ndarray:
        return arr[np.minimum(off + rel, last)].astype(np.int64)

    def be16(rel: np.ndarray) -> np.ndarray:
        return (byte(rel) << 8) | byte(rel + 1)

    zero = np.zeros(len(off), dtype=np.int64)
    # The common case, untagged IPv4 on Ethernet, in bulk; any other link layer one by one.
    ip = np.where(
        (rec.linktype == LINKTYPE_ETHERNET) & (incl >= _ETH_HDR) & (be16(zero + 12) == 0x0800),
        _ETH_HDR, -1,
    )  # fmt: skip
    for i in np.flatnonzero(ip < 0).tolist():
        o, n = int(off[i]), int(incl[i])
        got = _ip_offset(int(rec.linktype[i]), bytes(rec.data[o : o + n]))
        ip[i] = -1 if got is None else got
    ok = (ip >= 0) & (incl >= ip + _IP_HDR)
    ip = np.where(ok, ip, 0)
    vihl = byte(ip)
    ihl = (vihl & 0x0F) * 4
    ok &= (vihl >> 4 == 4) & (ihl >= _IP_HDR) & (byte(ip + 9) == IPPROTO_UDP)
    ok &= ((byte(ip + 6) & 0x3F) == 0) & (byte(ip + 7) == 0)  # not a fragment
    u = ip + ihl
    ok &= incl >= u + _UDP_HDR
    keep = np.flatnonzero(ok)
    off, incl, ip, u = off[keep], incl[keep], ip[keep], u[keep]

    def be32(rel: np.ndarray) -> np.ndarray:
        return (be16(rel) << 16) | be16(rel + 2)

    ulen = be16(u + 4)
    # Keep only what the capture holds (snaplen may have cut it); Ethernet padding is dropped.
    end = np.where(ulen >= _UDP_HDR, np.minimum(u + ulen, incl), incl)
    return UdpBatch(
        t_ns=rec.t_ns[keep], src_ip=be32(ip + 12).astype(np.uint32), src_port=be16(u),
        dst_ip=be32(ip + 16).astype(np.uint32), dst_port=be16(u + 2),
        start=off + u + _UDP_HDR, length=end - u - _UDP_HDR, data=rec.data,
    )  # fmt: skip


def read_udp_batches(
    path: str | os.PathLike[str], *, chunk_bytes: int | None = None, reuse: bool = False
) -> Iterator[UdpBatch]:
    """The IPv4 UDP datagrams of a pcap (µs or ns) or pcapng file, a chunk of the file at a time.

    Parameters
    ----------
    path : the capture file.
    chunk_bytes : how much of the file one batch covers (default :data:`CHUNK_BYTES`).
    reuse : read every chunk of a pcap into one buffer: a batch's ``data`` (and what
        :meth:`UdpBatch.stack` returns) is then valid only until the next batch is asked for,
        so a caller that keeps nothing of a batch (it copies what it keeps) saves the page
        faults of a fresh buffer per chunk.

    Raises
    ------
    ValueError : the file is neither pcap nor pcapng, or corrupt (the message names it).
    FileNotFoundError : no such file.
    """
    records = skipped = 0
    for rec in _record_chunks(path, chunk_bytes=chunk_bytes or CHUNK_BYTES, reuse=reuse):
        batch = _udp_batch(rec)
        records += len(rec.off)
        skipped += len(rec.off) - len(batch)
        if len(batch):
            yield batch
    log.debug("%s: %d records, %d skipped (not IPv4 UDP)", path, records, skipped)


def read_udp(path: str | os.PathLike[str], *, port: int | None = None) -> Iterator[UdpDatagram]:
    """The IPv4 UDP datagrams of a pcap (µs or ns) or pcapng file, in file order.

    Parameters
    ----------
    path : the capture file.
    port : keep only datagrams to this destination port (None keeps all).

    Frames that are not IPv4 UDP (ARP, IGMP, gPTP, IPv6, later fragments) are skipped.
    """
    for batch in read_udp_batches(path):
        rows = np.arange(len(batch)) if port is None else np.flatnonzero(batch.dst_port == port)
        for i in rows.tolist():
            yield batch.datagram(i)
