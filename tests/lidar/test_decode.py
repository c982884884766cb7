"""Decoding real ML-30S captures: the spec's worked example, frame counts, XYZ against float64."""

from __future__ import annotations

import calendar
import math

import numpy as np
import pytest

from drivers.ml30s import (
    FrameAssembler,
    check_packet,
    decode_packet,
    layout_of,
    load_calibration,
    slot_tables,
)
from drivers.ml30s.calibration import VENDOR_PI
from drivers.pcap import read_udp

from .conftest import Capture


def _frames(cap: Capture, **kw):
    asm = FrameAssembler(load_calibration(cap.cal), **kw)
    out = []
    for d in read_udp(cap.pcap, port=2368):
        out += asm.push(d.payload, d.t_ns)
    return out + asm.finish(), asm


def test_worked_example_of_the_spec(a1: Capture) -> None:
    payloads = a1.payloads()
    cal = load_calibration(a1.cal)
    p0 = decode_packet(payloads[0][1])
    assert (p0.flag, p0.seq, p0.echo, p0.ptp) == (0xAAAA, 0, 1, True)
    assert p0.t_ns == 36_059_016_000  # tail 00 00 00 00 00 24 | 00 3b | 00 10
    layout = p0.layout
    assert (layout.model, layout.packets, layout.n_slots) == ("ML30S", 160, 51200)
    tables = slot_tables(layout)
    dirs = cal.directions(layout)
    # slot: (word, raw19, low13, FOV, x, y, z) from spec §3.2, 4 decimals.
    rows = {
        0: (0x008C7C00, 1123, 0x1C00, 0, -0.7431, 0.9071, -1.2093),
        1: (0x0141DC00, 2574, 0x1C00, 6, 2.2445, 2.9838, -0.9832),
        2: (0x00819C00, 1036, 0x1C00, 1, 0.0556, 0.9578, -1.2225),
        7: (0x016C3C00, 2913, 0x1C00, 5, 0.1070, 4.1849, -1.2520),
    }
    for slot, (word, raw, low13, fov, *xyz) in rows.items():
        assert p0.words[slot] == word and p0.flags[slot] == low13
        assert round(p0.distance_m[slot] / 0.0015) == raw
        assert tables.fov[slot] == fov and tables.row[slot] == 0
        # The spec prints 4 decimals: half a unit of the last digit.
        np.testing.assert_allclose(p0.distance_m[slot] * dirs[slot], xyz, atol=0.5e-4)
    p1 = decode_packet(payloads[1][1])
    i = 320 + 5 * 8 + 3  # second packet, group 5, slot 3
    assert p1.words[i - 320] == 0x016AEC08
    assert tables.fov[i] == 7 and tables.row[i] == 45
    np.testing.assert_allclose(p1.distance_m[i - 320], 4.3545, atol=1e-9)
    np.testing.assert_allclose(
        p1.distance_m[i - 320] * dirs[i], (3.2323, 2.7629, -0.9383), atol=0.5e-4
    )
    # Point time: packet time 36.059391 s + trunc(43 × 0.78125 µs).
    assert p1.t_ns == 36_059_391_000
    assert tables.time_offset_ns[i] == 33_593


def test_frame_counts_and_slots(capture: Capture) -> None:
    frames, asm = _frames(capture)
    assert len(frames) == capture.frames
    assert sum(f.complete for f in frames) == capture.complete == asm.complete_frames
    assert {f.n_slots for f in frames} == {capture.slots}
    assert asm.totals.missing == asm.totals.duplicated == asm.totals.malformed == 0
    assert asm.totals.out_of_order == 0
    assert asm.totals.received == len(capture.payloads())
    # Every frame's ranges are the raw 19-bit words × 1.5 mm, and flags the low 13 bits kept raw.
    assert all(f.distance.dtype == np.float32 and f.flags.dtype == np.uint16 for f in frames)


def _reference_xyz(cap: Capture) -> tuple[np.ndarray, np.ndarray]:
    """float64 XYZ of every received slot, from the spec's tables written out again here."""
    table = cap.table()
    azi_t, ele_t = table[:, 1::2], table[:, 2::2]
    out, keys = [], []
    frame = -1
    prev_seq = 10**9
    for _t, buf in cap.payloads():
        seq = ((buf[2] & 0x0F) << 8) | buf[3]
        if seq <= prev_seq:
            frame += 1
        prev_seq = seq
        words = np.frombuffer(buf, dtype=">u4", count=320, offset=4).astype(np.int64)
        d = (words >> 13) * 0.0015
        n = np.arange(320)
        if buf[1303] == 0x0B:  # ML30S+: 80 groups of 4, halves of the frame per FOV band
            g, k = n // 4, n % 4
            row = (seq % 80) * 80 + g
            fov = k + (4 if seq >= 80 else 0)
        else:  # ML30S: 40 groups of 8, FOVs interleaved
            g, k = n // 8, n % 8
            row = seq * 40 + g
            fov = np.array([0, 6, 1, 7, 2, 4, 3, 5])[k]
        a = azi_t[row, fov] * VENDOR_PI / 180
        e = ele_t[row, fov] * VENDOR_PI / 180
        out.append(
            np.stack([d * np.cos(e) * np.sin(a), d * np.cos(e) * np.cos(a), d * np.sin(e)], 1)
        )
        keys.append(np.stack([np.full(320, frame), seq * 320 + n], 1))
    return np.concatenate(out), np.concatenate(keys)


@pytest.mark.slow
def test_xyz_matches_float64_formula_to_10_um(capture: Capture) -> None:
    frames, _ = _frames(capture)
    ref, keys = _reference_xyz(capture)
    got = np.stack([frames[f].xyz[i] for f, i in keys])
    # float32 storage costs at most half an ulp (1.9 µm at 55 m, the farthest return here);
    # 10 µm is the contract, so anything beyond it is a decoding error, not rounding.
    err = np.abs(got.astype(np.float64) - ref).max()
    assert err < 10e-6, err
    dist = np.linalg.norm(ref, axis=1)
    assert dist.max() > 20.0  # the check covers far points too


def test_no_return_words_keep_their_flag_bits(a1: Capture) -> None:
    frames, _ = _frames(a1)
    f = frames[0]
    no_return = f.distance == 0
    assert no_return.sum() > 1000
    # Spec §9: in this 2020 capture every no-return word is exactly 0x1800.
    assert set(np.unique(f.flags[no_return]).tolist()) == {0x1800}
    assert not f.valid[no_return].any() and f.valid[~no_return].all()
    np.testing.assert_array_equal(f.reflectivity, f.flags & 0xFF)
    np.testing.assert_array_equal(f.xyz[no_return], 0)


def test_gps_time_format(a1: Capture) -> None:
    buf = bytearray(a1.payloads()[0][1])
    buf[2] &= ~0x20  # GPS calendar format
    # 2026-12-13 15:30:59, 999 ms, 999 µs; the year byte counts from 2000 (ROS reading).
    buf[1284:1294] = bytes([26, 12, 13, 15, 30, 59, 0x03, 0xE7, 0x03, 0xE7])
    p = decode_packet(bytes(buf))
    want = calendar.timegm((2026, 12, 13, 15, 30, 59)) * 10**9 + 999 * 10**6 + 999 * 10**3
    assert p.t_ns == want
    assert decode_packet(bytes(buf), gps_year_base=1900).t_ns < want


@pytest.mark.parametrize(
    ("type_byte", "mode", "echo", "ep1"),
    [(0x04, 0xFF, 1, False), (0x80, 1, 1, False), (0x80, 2, 1, False), (0x04, 0, 2, False),
     (0x0B, 1, 1, False), (0x0B, 1, 2, False), (0x0C, 0, 1, True), (0x0C, 0, 2, True),
     (0x09, 0, 1, False)],
)  # fmt: skip
def test_every_layout_maps_slots_onto_rows_and_fovs_once(
    type_byte: int, mode: int, echo: int, ep1: bool
) -> None:
    layout = layout_of(type_byte, mode, echo, ep1=ep1)
    t = slot_tables(layout)
    assert len(t.row) == layout.n_slots == layout.rows * 8 * echo
    key = (t.row.astype(np.int64) * 8 + t.fov) * 2 + t.return_index
    # Each (row, FOV, return) is fired exactly once per frame.
    assert np.unique(key).size == layout.n_slots
    assert t.row.max() == layout.rows - 1 and set(t.fov.tolist()) == set(range(8))
    # Both returns of a fire share its time.
    if echo == 2:
        fire = t.row.astype(np.int64) * 8 + t.fov
        order = np.lexsort((t.return_index, fire))
        np.testing.assert_array_equal(
            t.time_offset_ns[order][0::2] // 1, t.time_offset_ns[order][1::2] // 1
        )


def test_dual_echo_slot_order_of_the_spec() -> None:
    t = slot_tables(layout_of(0x04, 0, 2))
    # Spec §2.7: slot → (fire-in-group, return): 0→(0,1st) 1→(1,1st) 2→(0,2nd) 3→(1,2nd) 4→(2,1st)
    fire_in_group = t.fire_in_packet[:8] % 8
    assert fire_in_group.tolist() == [0, 1, 0, 1, 2, 3, 2, 3]
    assert t.return_index[:8].tolist() == [0, 0, 1, 1, 0, 0, 1, 1]
    assert t.fov[:4].tolist() == [0, 6, 0, 6]
    plus = slot_tables(layout_of(0x0B, 1, 2))
    assert plus.return_index[:4].tolist() == [0, 1, 0, 1]
    assert plus.fov[:4].tolist() == [0, 0, 1, 1] and plus.fov[160 * 320] == 4


def test_malformed_packets_say_why(a1: Capture) -> None:
    good = a1.payloads()[1][1]
    assert check_packet(good)[0] is None
    assert "length" in check_packet(good[:-1])[0]
    assert "flag" in check_packet(b"\x12\x34" + good[2:])[0]
    assert "seq 1" in check_packet(b"\xaa\xaa" + good[2:])[0]
    first = a1.payloads()[0][1]
    assert "seq 0" in check_packet(b"\xcc\xcc" + first[2:])[0]
    assert check_packet(b"\xbb\xbb" + good[2:])[0] is None  # undocumented, accepted as the SDK does
    assert "type byte" in check_packet(good[:-1] + b"\x05")[0]
    with pytest.raises(ValueError, match="not an ML-30S"):
        decode_packet(good[:100])


@pytest.mark.slow
def test_plus_far_correction_is_off_by_default_and_bounded(shared_data) -> None:
    from .conftest import CAPTURES

    cap = Capture(
        "ML30SPlus_Default", shared_data / "ml30s/ML30SPlus_Default.pcap",
        shared_data / "ml30s/ML30SPlus_Default.cal", *CAPTURES["ML30SPlus_Default"],
    )  # fmt: skip
    plain, _ = _frames(cap)
    corr, _ = _frames(cap, plus_correction=True)
    f0, f1 = plain[0], corr[0]
    d = f0.distance.astype(np.float64)
    near = (d > 0) & (d < 3.0)
    far = d >= 3.0
    assert near.sum() > 1000 and far.sum() > 1000
    np.testing.assert_array_equal(f0.xyz[near], f1.xyz[near])
    shift = np.linalg.norm(f1.xyz[far].astype(float) - f0.xyz[far], axis=1)
    # Spec §3.3: the SDK differs from the plain decode by up to 0.23 m, median 2 cm, beyond 3 m.
    assert shift.max() < 0.25
    assert 0.01 < np.median(shift) < 0.04, np.median(shift)
    # The correction moves the angle only, never the range.
    np.testing.assert_allclose(np.linalg.norm(f1.xyz[far], axis=1), d[far], rtol=1e-6)
    assert not math.isnan(float(np.median(shift)))


@pytest.mark.slow
def test_plus_correction_runs_in_ep1_mode_too(shared_data) -> None:
    # No EP1 capture exists; the ML30S+ capture read as EP1 still has real ranges, and the
    # correction's bounds hold whatever the geometry: nothing moves below 3 m, and beyond it a
    # point turns by at most |R|·(1/2 − 1/d) rad (spec §3.3), so it moves at most d times that.
    from .conftest import CAPTURES

    cap = Capture(
        "ML30SPlus_Default", shared_data / "ml30s/ML30SPlus_Default.pcap",
        shared_data / "ml30s/ML30SPlus_Default.cal", *CAPTURES["ML30SPlus_Default"],
    )  # fmt: skip
    plain, _ = _frames(cap, ep1=True)
    corr, _ = _frames(cap, ep1=True, plus_correction=True)
    assert plain[0].meta["layout"].model == "ML30S+ EP1"
    d = plain[0].distance
    near, far = (d > 0) & (d < 3), d >= 3
    np.testing.assert_array_equal(plain[0].xyz[near], corr[0].xyz[near])
    shift = np.linalg.norm(corr[0].xyz[far].astype(float) - plain[0].xyz[far], axis=1)
    r_max = 0.0487  # |R0| = |R3|, the larger offset vectors of spec §3.3, metres
    bound = d[far] * r_max * (0.5 - 1 / d[far].astype(float))
    assert shift.max() > 0 and np.all(shift <= bound * 1.01 + 1e-5)
