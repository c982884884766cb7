"""pcap writing and reading: real-capture round trips, an independent reader, link types."""

from __future__ import annotations

import struct
import subprocess
import sys
from decimal import Decimal
from pathlib import Path

import dpkt
import dpkt.pcapng as ng
import numpy as np
import pytest

from drivers.pcap import PcapWriter, UdpDatagram, read_udp

CAPTURES = [
    "ML30S_A1_Default",
    "ML30SPlus_Default",
    "ML30S_A1_downsample_1_2",
    "ML30S_A1_downsample_1_4",
]


@pytest.mark.parametrize("name", CAPTURES)
def test_real_capture_round_trip_is_identical(shared_data: Path, tmp_path: Path, name: str) -> None:
    src = shared_data / "ml30s" / f"{name}.pcap"
    first = list(read_udp(src))
    out = tmp_path / "copy.pcap"
    with PcapWriter(out) as w:
        for d in first:
            w.write_udp(d.payload, d.t_ns, src=d.src, dst=d.dst)
    second = list(read_udp(out))
    assert second == first
    # The originals are µs files: every timestamp must come back as whole microseconds.
    assert all(d.t_ns % 1000 == 0 for d in first)


def test_real_capture_skips_non_udp_and_filters_port(shared_data: Path) -> None:
    src = shared_data / "ml30s" / "ML30SPlus_Default.pcap"
    # SOURCE: 1529 point packets to 2368, one 512-byte heartbeat to 55000, one gPTP L2 frame.
    everything = list(read_udp(src))
    assert len(everything) == 1530
    data = list(read_udp(src, port=2368))
    assert len(data) == 1529 and {len(d.payload) for d in data} == {1304}
    beats = list(read_udp(src, port=55000))
    assert len(beats) == 1 and beats[0].payload.startswith(b"zvision")


def test_written_file_reads_in_dpkt_with_exact_nanoseconds(tmp_path: Path, rng) -> None:
    out = tmp_path / "ns.pcap"
    t0 = 1_700_000_000_123_456_789
    sent = []
    with PcapWriter(out) as w:
        for i in range(50):
            payload = rng.integers(0, 256, int(rng.integers(0, 1500)), dtype="u1").tobytes()
            t_ns = t0 + i * 250_001
            w.write_udp(payload, t_ns, src=("10.1.2.3", 40000 + i), dst=("239.1.2.3", 2368))
            sent.append((t_ns, payload, 40000 + i))
    with open(out, "rb") as f:
        reader = dpkt.pcap.Reader(f)
        assert reader.datalink() == dpkt.pcap.DLT_EN10MB
        got = list(reader)
    assert len(got) == len(sent)
    for (ts, buf), (t_ns, payload, sport) in zip(got, sent, strict=True):
        # dpkt gives a Decimal for nanosecond files: exact, so compare exactly.
        assert ts == Decimal(t_ns) / Decimal(10**9)
        eth = dpkt.ethernet.Ethernet(buf)
        ip = eth.data
        assert isinstance(ip, dpkt.ip.IP) and isinstance(ip.data, dpkt.udp.UDP)
        assert ip.data.data == payload and ip.data.sport == sport and ip.data.dport == 2368
        assert eth.dst == bytes.fromhex("01005e010203")  # IPv4 multicast MAC of 239.1.2.3
        # A valid header checksum sums (ones' complement) to 0xFFFF.
        words = struct.unpack("!10H", buf[14:34])
        total = sum(words)
        total = (total & 0xFFFF) + (total >> 16)
        assert total == 0xFFFF


def test_writer_leaves_every_written_packet_readable_after_a_crash(tmp_path: Path) -> None:
    out = tmp_path / "crash.pcap"
    code = (
        "import os, sys\n"
        "from drivers.pcap import PcapWriter\n"
        f"w = PcapWriter({str(out)!r})\n"
        "for i in range(300):\n"
        "    w.write_udp(i.to_bytes(4, 'big') * 326, 1_000_000_000 * i + 7)\n"
        "os._exit(9)  # no close, no flush, no interpreter shutdown\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).parents[2], check=False)
    assert proc.returncode == 9
    got = list(read_udp(out))
    assert [d.payload[:4] for d in got] == [i.to_bytes(4, "big") for i in range(300)]
    assert [d.t_ns for d in got] == [1_000_000_000 * i + 7 for i in range(300)]


def test_torn_last_record_stops_cleanly(tmp_path: Path) -> None:
    out = tmp_path / "torn.pcap"
    with PcapWriter(out) as w:
        for i in range(10):
            w.write_udp(bytes([i]) * 1304, i)
    data = out.read_bytes()
    out.write_bytes(data[:-500])  # cut into the last record
    assert [d.t_ns for d in read_udp(out)] == list(range(9))


def _ip_udp(payload: bytes, sport: int, dport: int, *, frag: int = 0) -> bytes:
    """IPv4 + UDP built independently of the writer (checksum left 0: readers must not care)."""
    ip = struct.pack(
        "!BBHHHBBH4s4s", 0x45, 0, 28 + len(payload), 1, frag, 64, 17, 0,
        bytes([192, 168, 1, 2]), bytes([192, 168, 1, 255]),
    )  # fmt: skip
    return ip + struct.pack("!HHHH", sport, dport, 8 + len(payload), 0) + payload


def _classic_us(
    path: Path, linktype: int, frames: list[bytes], *, big_endian: bool = False
) -> None:
    e = ">" if big_endian else "<"
    with open(path, "wb") as f:
        f.write(struct.pack(e + "IHHiIII", 0xA1B2C3D4, 2, 4, 0, 0, 65535, linktype))
        for i, fr in enumerate(frames):
            f.write(struct.pack(e + "IIII", 1000 + i, 999_999, len(fr), len(fr)) + fr)


ETH = b"\xff" * 6 + b"\x02\x00\x00\x00\x00\x01"


@pytest.mark.parametrize("big_endian", [False, True])
def test_vlan_tags_and_non_udp_frames(tmp_path: Path, big_endian: bool) -> None:
    frames = [
        ETH + b"\x08\x00" + _ip_udp(b"plain", 2368, 2368),
        ETH + b"\x81\x00\x00\x05\x08\x00" + _ip_udp(b"one tag", 2368, 2368),
        ETH + b"\x88\xa8\x00\x07\x81\x00\x00\x05\x08\x00" + _ip_udp(b"two tags", 2368, 2368),
        ETH + b"\x08\x06" + b"\x00" * 28,  # ARP
        ETH + b"\x88\xf7" + b"\x00" * 44,  # gPTP
        ETH + b"\x86\xdd" + b"\x00" * 48,  # IPv6
        ETH + b"\x08\x00" + _ip_udp(b"other port", 5000, 55000),
        ETH + b"\x08\x00" + _ip_udp(b"fragment", 2368, 2368, frag=0x2000),
        ETH + b"\x08\x00" + _ip_udp(b"x" * 46, 2368, 2368)[:-30],  # cut by snaplen
    ]
    path = tmp_path / "mixed.pcap"
    _classic_us(path, 1, frames, big_endian=big_endian)
    got = list(read_udp(path, port=2368))
    assert [d.payload for d in got] == [b"plain", b"one tag", b"two tags", b"x" * 16]
    assert got[1].t_ns == 1001_999_999_000
    assert got[0].src == ("192.168.1.2", 2368) and got[0].dst == ("192.168.1.255", 2368)
    assert [d.payload for d in read_udp(path)][3] == b"other port"


@pytest.mark.parametrize(
    ("linktype", "prefix"),
    [
        (113, b"\x00\x01\x00\x01\x00\x06" + b"\x00" * 8 + b"\x08\x00"),  # Linux cooked (SLL)
        (276, b"\x08\x00\x00\x00" + b"\x00" * 16),  # SLL2
        (101, b""),  # raw IPv4
        (0, b"\x02\x00\x00\x00"),  # BSD loopback, AF_INET little-endian
    ],
)
def test_other_link_types(tmp_path: Path, linktype: int, prefix: bytes) -> None:
    path = tmp_path / "l.pcap"
    _classic_us(path, linktype, [prefix + _ip_udp(b"payload", 1, 2368)])
    assert [d.payload for d in read_udp(path)] == [b"payload"]


def test_pcapng_with_nanosecond_interface_and_two_interfaces(tmp_path: Path) -> None:
    path = tmp_path / "two.pcapng"
    ns_opt = ng.PcapngOptionLE(code=ng.PCAPNG_OPT_IF_TSRESOL, data=b"\x09")
    idb_us = ng.InterfaceDescriptionBlockLE(snaplen=65535, linktype=1)
    idb_ns = ng.InterfaceDescriptionBlockLE(
        snaplen=65535, linktype=1, opts=[ns_opt, ng.PcapngOptionLE(code=0)]
    )
    t_ns = 1_700_000_000_987_654_321
    with open(path, "wb") as f:
        w = ng.Writer(f, idb=[idb_us, idb_ns])
        frame = ETH + b"\x08\x00" + _ip_udp(b"ns", 9, 2368)
        w.writepkt(
            ng.EnhancedPacketBlockLE(
                iface_id=1, ts_high=t_ns >> 32, ts_low=t_ns & 0xFFFFFFFF, pkt_data=frame
            )
        )
        w.writepkt(ETH + b"\x08\x06" + b"\x00" * 28, ts=1.0)  # ARP, skipped
        w.writepkt(ETH + b"\x81\x00\x00\x05\x08\x00" + _ip_udp(b"us", 9, 2368), ts=1_700_000_001.25)
    got = list(read_udp(path))
    assert got == [
        UdpDatagram(t_ns, ("192.168.1.2", 9), ("192.168.1.255", 2368), b"ns"),
        UdpDatagram(1_700_000_001_250_000_000, ("192.168.1.2", 9), ("192.168.1.255", 2368), b"us"),
    ]


def test_not_a_capture_names_the_file(tmp_path: Path) -> None:
    path = tmp_path / "notes.txt"
    path.write_text("hello world\n")
    with pytest.raises(ValueError, match=r"notes\.txt"):
        list(read_udp(path))


def test_writer_rejects_bad_endpoint(tmp_path: Path) -> None:
    with PcapWriter(tmp_path / "x.pcap") as w, pytest.raises(ValueError, match="dst"):
        w.write_udp(b"", 0, dst=("256.1.1.1", 2368))


@pytest.mark.slow
def test_chunked_reading_gives_every_record_across_chunk_edges(shared_data: Path) -> None:
    from drivers.pcap import read_udp_batches

    src = shared_data / "ml30s" / "ML30SPlus_Default.pcap"  # point packets, a heartbeat, gPTP
    whole = [b.datagram(i) for b in read_udp_batches(src) for i in range(len(b))]
    # Chunks smaller than a record and not a multiple of any record size.
    for chunk in (1000, 70001):
        for reuse in (False, True):  # one buffer for the file, each batch read before the next
            got = [
                b.datagram(i)
                for b in read_udp_batches(src, chunk_bytes=chunk, reuse=reuse)
                for i in range(len(b))
            ]
            assert got == whole, (chunk, reuse)
    assert len(whole) == 1529 + 1  # every point packet and the heartbeat (spec §5)


def test_reused_buffer_batches_hold_until_the_next(a1, tmp_path: Path) -> None:
    """With ``reuse`` a batch's payload views stay what they were until the next batch is read,
    and a torn last record is still cut off."""
    from drivers.pcap import read_udp_batches

    torn = tmp_path / "torn.pcap"
    torn.write_bytes(a1.pcap.read_bytes()[:300_001])
    fresh = [b.stack(np.arange(len(b)), 1304).copy() for b in read_udp_batches(torn,
                                                                             chunk_bytes=65536)]
    reused = []
    for b in read_udp_batches(torn, chunk_bytes=65536, reuse=True):
        reused.append(b.stack(np.arange(len(b)), 1304).copy())
    assert len(reused) == len(fresh) > 2
    for a, b in zip(fresh, reused, strict=True):
        np.testing.assert_array_equal(a, b)
    assert sum(len(a) for a in fresh) == (300_001 - 24) // (16 + 1346)


def test_replay_in_bulk_equals_one_push_per_datagram(a1, tmp_path: Path, rng) -> None:
    """A recording with another device, heartbeats, a CAL packet, a marker and garbage on the
    data port, and a packet of another port: ``PcapSource`` gives the frames, counts and
    heartbeats that the one-datagram-at-a-time batcher (``frames_from``) does."""
    from drivers.ml30s import FrameAssembler, PcapSource, load_calibration
    from drivers.ml30s.datagrams import PacketFilter, frames_from
    from drivers.ml30s.frames import MARK_TAG
    from drivers.ml30s.heartbeat import parse_heartbeat

    from .test_frames import _assert_same_frames, _faulty

    beat_src = Path(a1.pcap).parent / "ML30S_A1_downsample_1_4.pcap"
    beat = next(d for d in read_udp(beat_src) if d.dst[1] == 55000)
    arrivals = _faulty(a1.payloads(), rng)[0]
    dev, other = ("192.168.1.200", 2368), ("192.168.1.201", 2368)
    dst = ("255.255.255.255", 2368)
    path = tmp_path / "mixed.pcap"
    expected_beats = 0
    with PcapWriter(path) as w:
        for k, (t, p) in enumerate(arrivals):
            w.write_udp(p, t, src=dev, dst=dst)
            if k % 400 == 7:
                w.write_udp(beat.payload, t, src=dev, dst=("192.168.1.255", 55000))
                expected_beats += 1
            if k % 300 == 11:
                w.write_udp(arrivals[k - 5][1], t, src=other, dst=dst)  # another device
                w.write_udp(p, t, src=dev, dst=(dst[0], 2369))  # another port
            if k == 500:
                w.write_udp(MARK_TAG + b"x" * 50, t, src=dev, dst=dst)
                w.write_udp(b"CAL30S_A1" + bytes(1031), t, src=dev, dst=dst)
    cal = load_calibration(a1.cal)
    ref, ref_keep = FrameAssembler(cal), PacketFilter(port=2368, device_ip=dev[0])
    want = list(frames_from(read_udp(path), ref_keep, ref))
    with PcapSource(path, cal=cal, port=2368, device_ip=dev[0]) as src:
        got = list(src)
        asm = src.assembler
        beats = src.heartbeats
        counters = src.counters()
    _assert_same_frames(got, want)
    assert asm.totals == ref.totals and asm.markers == ref.markers == 1
    assert counters["foreign"] == ref_keep.foreign > 0 and beats == ref_keep.heartbeats
    assert asm.totals.malformed >= 1 and asm.totals.duplicated >= 1
    assert len(beats) == expected_beats
    assert beats[0] == parse_heartbeat(beat.payload, source=dev, t_ns=beats[0].t_ns)
