"""Properties over generated inputs: pcap round trips, decoders that never crash on junk."""

from __future__ import annotations

import ipaddress
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.ml30s import FrameAssembler, check_packet
from drivers.pcap import PcapWriter, UdpDatagram, read_udp

# Derandomised so a failure reproduces; 2-core machines: keep the example counts small.
PROPS = settings(
    max_examples=60, derandomize=True, deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)  # fmt: skip

ipv4 = st.integers(0, 2**32 - 1).map(lambda n: str(ipaddress.IPv4Address(n)))
endpoint = st.tuples(ipv4, st.integers(0, 65535))
datagram = st.builds(
    UdpDatagram,
    t_ns=st.integers(0, 2**32 * 10**9 - 1),  # the classic pcap's 32-bit seconds
    src=endpoint,
    dst=endpoint,
    payload=st.binary(max_size=1600),
)


@pytest.mark.slow
@PROPS
@given(st.lists(datagram, max_size=20))
def test_pcap_round_trip_of_any_datagrams(tmp_path: Path, dgrams: list[UdpDatagram]) -> None:
    path = tmp_path / "p.pcap"
    with PcapWriter(path) as w:
        for d in dgrams:
            w.write_udp(d.payload, d.t_ns, src=d.src, dst=d.dst)
    assert list(read_udp(path)) == dgrams


@pytest.mark.slow
@PROPS
@given(st.lists(st.binary(max_size=1400), max_size=40))
def test_assembler_never_raises_on_junk(junk: list[bytes]) -> None:
    asm = FrameAssembler(None)
    for i, b in enumerate(junk):
        asm.push(b, i)
    asm.finish()
    assert asm.totals.malformed + asm.totals.received + asm.totals.duplicated <= len(junk)


@pytest.mark.slow
@PROPS
@given(st.binary(min_size=1304, max_size=1304))
def test_check_packet_answers_any_1304_bytes(buf: bytes) -> None:
    why, layout = check_packet(buf)
    assert (why is None) == (layout is not None)


def test_writer_refuses_timestamps_before_the_epoch(tmp_path: Path) -> None:
    with PcapWriter(tmp_path / "x.pcap") as w, pytest.raises(ValueError, match="t_ns"):
        w.write_udp(b"", -1)


@st.composite
def ml30s_packet(draw: st.DrawFn) -> bytes:
    """A well-formed ML30S packet header over random points and a random (PTP) time."""
    seq = draw(st.integers(0, 159))
    body = bytearray(draw(st.binary(min_size=1304, max_size=1304)))
    body[0:2] = b"\xaa\xaa" if seq == 0 else b"\xcc\xcc"
    body[2] = 0x60 | (seq >> 8)
    body[3] = seq & 0xFF
    body[1284:1290] = draw(st.integers(36, 38)).to_bytes(6, "big")
    body[1290:1294] = draw(st.integers(0, 999)).to_bytes(2, "big") + b"\x00\x00"
    body[1302:1304] = b"\xff\x04"
    return bytes(body)


@pytest.mark.slow
@PROPS
@given(st.lists(ml30s_packet(), min_size=1, max_size=60))
def test_assembler_accounts_for_every_valid_packet(packets: list[bytes]) -> None:
    asm = FrameAssembler(None)
    frames = []
    for i, p in enumerate(packets):
        frames += asm.push(p, i)
    frames += asm.finish()
    t = asm.totals
    # Every packet is placed, recognised as a repeat, or (late) counted out of order.
    assert t.received + t.duplicated <= len(packets) <= t.received + t.duplicated + t.out_of_order
    assert sum(f.stats.received for f in frames) == t.received
    assert all(f.n_slots == 51200 for f in frames)
