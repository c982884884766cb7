"""The compiled frame decoder: what it reads, what it assumes of the tables, one specialisation."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.ml30s import decode_frame, layout_of, load_calibration, slot_tables
from drivers.ml30s.packet import POINTS_PER_PACKET, decode_headers

from .conftest import Capture

_LAYOUTS = [(0x04, 0xFF, 1, False), (0x80, 1, 1, False), (0x80, 2, 1, False), (0x04, 0, 2, False),
            (0x0B, 1, 1, False), (0x0B, 1, 2, False), (0x0C, 0, 1, True), (0x0C, 0, 2, True),
            (0x09, 0, 1, False)]  # fmt: skip


@pytest.mark.parametrize(("type_byte", "mode", "echo", "ep1"), _LAYOUTS)
def test_every_packet_of_a_layout_fires_its_slots_at_the_same_offsets(
    type_byte: int, mode: int, echo: int, ep1: bool
) -> None:
    # The decoder reads one packet's 320 offsets for every packet of the frame.
    layout = layout_of(type_byte, mode, echo, ep1=ep1)
    off = slot_tables(layout).time_offset_ns.reshape(layout.packets, POINTS_PER_PACKET)
    np.testing.assert_array_equal(off, np.broadcast_to(off[0], off.shape))
    assert off[0, -1] > off[0, 0]  # not a table of zeros


def _a1_frame(a1: Capture) -> tuple[np.ndarray, object, object]:
    payloads = [p for _, p in a1.payloads()][:160]
    packets = np.frombuffer(b"".join(payloads), dtype=np.uint8).reshape(160, -1)
    return packets, layout_of(0x04, 0xFF, 1), load_calibration(a1.cal)


@pytest.mark.parametrize("with_table", [True, False])
def test_rows_of_absent_packets_are_never_read(a1: Capture, with_table: bool) -> None:
    packets, layout, cal = _a1_frame(a1)
    table = cal if with_table else None
    t_ns = decode_headers(packets).t_ns
    filled = np.ones(160, dtype=bool)
    filled[[0, 7, 8, 159]] = False
    clean = packets.copy()
    clean[~filled] = 0
    junk = packets.copy()
    junk[~filled] = np.random.default_rng(1).integers(0, 256, (4, packets.shape[1]), np.uint8)
    want = decode_frame(clean, filled, t_ns, layout, table)
    got = decode_frame(junk, filled, t_ns, layout, table)
    for name in ("xyz", "distance", "reflectivity", "flags", "missing", "valid", "t_ns"):
        w, g = getattr(want, name), getattr(got, name)
        assert w.dtype == g.dtype and w.shape == g.shape, name
        assert w.tobytes() == g.tobytes(), name  # bit for bit, NaN xyz included
    absent = np.repeat(~filled, POINTS_PER_PACKET)
    assert got.missing[absent].all() and not got.valid[absent].any()
    assert (got.distance[absent] == 0).all() and (got.t_ns[absent] == 0).all()
    assert (got.flags[absent] == 0).all()
    assert np.isnan(got.xyz[absent]).all() != with_table  # xyz 0 with a table, NaN without


def test_one_compiled_specialisation_serves_every_caller(a1: Capture) -> None:
    from drivers.ml30s import PcapSource
    from drivers.ml30s.fastdecode import _decode, ready

    ready()  # what app.warmup runs
    before = list(_decode.signatures)
    packets, layout, cal = _a1_frame(a1)
    t_ns = decode_headers(packets).t_ns
    filled = np.ones(160, dtype=bool)
    decode_frame(packets, filled, t_ns, layout, cal)  # read-only packets (np.frombuffer)
    decode_frame(packets.copy(), filled, np.repeat(t_ns, 2)[::2], layout, None)  # writable, strided
    with PcapSource(a1.pcap, cal=cal) as src:  # the assembler's own buffers
        assert sum(1 for _ in src) == a1.frames
    assert list(_decode.signatures) == before and len(before) == 1
