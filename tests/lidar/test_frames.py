"""Frame assembly under loss, repeats, reordering and garbage, against the clean decode."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.ml30s import FrameAssembler, load_calibration
from drivers.types import LidarFrame

from .conftest import Capture


def _run(
    cal, arrivals: list[tuple[int, bytes]], *, batch: int = 0, **kw
) -> tuple[list[LidarFrame], FrameAssembler]:
    """Frames of ``arrivals``, one ``push`` each, or with ``batch`` runs of up to that many
    point-packet-sized datagrams through ``push_batch`` (the rest by ``push``, as a replay does)."""
    asm = FrameAssembler(cal, **kw)
    out: list[LidarFrame] = []
    i = 0
    while i < len(arrivals):
        j = i
        while batch and j < len(arrivals) and j - i < batch and len(arrivals[j][1]) == 1304:
            j += 1
        if j > i:
            pk = np.frombuffer(b"".join(p for _, p in arrivals[i:j]), np.uint8).reshape(-1, 1304)
            out += asm.push_batch(pk, np.array([t for t, _ in arrivals[i:j]], dtype=np.int64))
            i = j
        else:
            out += asm.push(arrivals[i][1], arrivals[i][0])
            i += 1
    return out + asm.finish(), asm


def _assert_same_frames(got: list[LidarFrame], ref: list[LidarFrame]) -> None:
    assert len(got) == len(ref)
    for g, r in zip(got, ref, strict=True):
        assert g.frame_id == r.frame_id and g.stats == r.stats
        assert {k: v for k, v in g.meta.items()} == r.meta
        for name in ("xyz", "distance", "flags", "reflectivity", "point_index", "t_ns", "valid",
                     "missing"):  # fmt: skip
            np.testing.assert_array_equal(getattr(g, name), getattr(r, name), name)


def _frame_of(payloads: list[tuple[int, bytes]]) -> tuple[np.ndarray, np.ndarray]:
    """Frame number and seq of each packet of a clean capture: a frame starts where seq drops."""
    seq = np.array([((p[2] & 0x0F) << 8) | p[3] for _, p in payloads])
    frame = np.concatenate([[0], np.cumsum(np.diff(seq) <= 0)])
    return frame, seq


def _faulty(clean: list[tuple[int, bytes]], rng) -> tuple[list, set, set, dict, list]:
    """``clean`` with 5 % dropped, 1 % repeated, 1 % moved 1–5 places later and 2 % garbage.

    Returns (arrivals, drops, dups, moved, garbage).
    """
    n = len(clean)
    # Choose disjoint sets, keeping the first and last packet (so every drop is interior) and
    # spacing the moved packets so that no two reorder windows overlap.
    candidates = rng.permutation(np.arange(1, n - 8))
    drops = set(candidates[: n // 20].tolist())  # 5 %
    rest = candidates[n // 20 :]
    dups = set(rest[: n // 100].tolist())  # 1 %
    moved: dict[int, int] = {}
    for i in rest[n // 100 :].tolist():
        if len(moved) == n // 100:
            break
        if all(abs(i - j) > 6 for j in moved):
            moved[i] = int(rng.integers(1, 6))  # delivered 1–5 places later
    jumped = {j for i, k in moved.items() for j in range(i + 1, i + k + 1)}
    moved = {i: k for i, k in moved.items() if i not in jumped}

    order: list[int] = [i for i in range(n) if i not in moved]
    for i, k in moved.items():
        order.insert(order.index(i + 1) + k, i)
    arrivals: list[tuple[int, bytes]] = []
    for i in order:
        if i in drops:
            continue
        arrivals.append(clean[i])
    # Repeats arrive 1–10 places after their original.
    for i in sorted(dups, reverse=True):
        pos = next(p for p, a in enumerate(arrivals) if a is clean[i])
        arrivals.insert(pos + 1 + int(rng.integers(0, 10)), clean[i])
    # Garbage: random lengths, 1304 random bytes with a bad flag, truncated and re-typed packets.
    garbage: list[bytes] = []
    for _ in range(n // 50):
        kind = int(rng.integers(4))
        real = clean[int(rng.integers(n))][1]
        if kind == 0:
            size = int(rng.choice([1, 60, 1303, 1305, 1500]))
            garbage.append(rng.integers(0, 256, size, dtype=np.uint8).tobytes())
        elif kind == 1:
            garbage.append(b"\x00\x00" + rng.integers(0, 256, 1302, dtype=np.uint8).tobytes())
        elif kind == 2:
            garbage.append(real[: int(rng.integers(1, 1304))])
        else:
            garbage.append(real[:-1] + b"\x05")  # an MLX packet: not this family
    for g in garbage:
        arrivals.insert(int(rng.integers(0, len(arrivals) + 1)), (0, g))

    return arrivals, drops, dups, moved, garbage


@pytest.mark.slow
@pytest.mark.parametrize("batch", [0, 1000], ids=["push", "push_batch"])
def test_faults_are_counted_exactly_and_good_points_unchanged(
    capture: Capture, rng, batch: int
) -> None:
    cal = load_calibration(capture.cal)
    clean = capture.payloads()
    ref, ref_asm = _run(cal, clean)
    frame_no, seq = _frame_of(clean)
    n = len(clean)
    ppf = capture.slots // 320

    arrivals, drops, dups, moved, garbage = _faulty(clean, rng)
    # The expected out-of-order count: a moved packet is late only if something it jumped over
    # was actually delivered.
    late = sum(any(j not in drops for j in range(i + 1, i + k + 1)) for i, k in moved.items())

    got, asm = _run(cal, arrivals, batch=batch)
    assert len(got) == len(ref) == capture.frames
    dropped_in = np.bincount(frame_no[sorted(drops)], minlength=len(ref))
    assert asm.totals.as_dict() == {
        "received": n - len(drops),
        "missing": len(drops),
        "duplicated": len(dups),
        "out_of_order": late,
        "malformed": len(garbage),
    }
    assert late >= n // 200  # the check exercised reordering at all
    assert [f.stats.missing for f in got] == dropped_in.tolist()
    assert asm.complete_frames == sum(f.complete and dropped_in[k] == 0 for k, f in enumerate(ref))
    for k, (g, r) in enumerate(zip(got, ref, strict=True)):
        lost = np.zeros(ppf, dtype=bool)
        lost[seq[[i for i in drops if frame_no[i] == k]]] = True
        np.testing.assert_array_equal(g.missing, r.missing | np.repeat(lost, 320))
        keep = ~g.missing
        for name in ("xyz", "distance", "flags", "reflectivity", "t_ns", "valid"):
            np.testing.assert_array_equal(getattr(g, name)[keep], getattr(r, name)[keep], name)
        assert not g.valid[g.missing].any() and (g.distance[g.missing] == 0).all()
    assert ref_asm.totals.missing == 0


@pytest.mark.slow
@pytest.mark.parametrize("hold", [1, 32])
def test_batches_give_the_frames_and_counts_of_single_pushes(capture: Capture, rng, hold) -> None:
    clean = capture.payloads()
    arrivals = _faulty(clean, rng)[0]
    # Also a reordering across the boundary of frames 0 and 1, and repeats of a delivered frame.
    arrivals[150:170] = arrivals[160:170] + arrivals[150:160]
    arrivals[400:400] = arrivals[100:110]
    ref, ref_asm = _run(None, arrivals, hold_packets=hold)
    for batch in (7, 100_000):
        got, asm = _run(None, arrivals, batch=batch, hold_packets=hold)
        _assert_same_frames(got, ref)
        assert asm.totals == ref_asm.totals and asm.frames_lost == ref_asm.frames_lost
        assert asm.complete_frames == ref_asm.complete_frames
    assert ref_asm.totals.duplicated >= 5 and ref_asm.totals.out_of_order >= 5  # exercised


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(6))
def test_batches_equal_single_pushes_with_late_packets_past_the_held_frame(a1: Capture, seed):
    """Packets delayed by up to 70 places (into the next frame, before and after the point where
    the held frame is delivered), repeats up to 200 places later and drops: ``push_batch`` in
    uneven batches gives what one ``push`` per datagram gives."""
    rng = np.random.default_rng(seed)
    arrivals = list(a1.payloads())
    for _ in range(25):
        i = int(rng.integers(0, len(arrivals) - 70))
        arrivals.insert(i + int(rng.integers(1, 70)), arrivals.pop(i))
    for _ in range(8):
        i = int(rng.integers(0, len(arrivals)))
        arrivals.insert(int(rng.integers(i, min(len(arrivals), i + 200))), arrivals[i])
    for _ in range(15):
        del arrivals[int(rng.integers(0, len(arrivals)))]
    hold = int(rng.choice([1, 8, 32, 100]))
    cal = load_calibration(a1.cal)
    ref, ref_asm = _run(cal, arrivals, hold_packets=hold)
    got, asm = _run(cal, arrivals, batch=int(rng.integers(50, 700)), hold_packets=hold)
    _assert_same_frames(got, ref)
    assert asm.totals == ref_asm.totals and asm.frames_lost == ref_asm.frames_lost
    assert ref_asm.totals.out_of_order > 0 and ref_asm.totals.duplicated > 0  # exercised


def test_duplicate_packet_counted_once(a1: Capture) -> None:
    clean = a1.payloads()[:320]
    arrivals = [*clean[:10], clean[5], *clean[10:]]
    frames, asm = _run(None, arrivals)
    assert asm.totals.duplicated == 1 and asm.totals.received == 320
    assert [f.stats.duplicated for f in frames] == [1, 0]


def test_packet_reordered_across_the_frame_boundary_lands_in_its_frame(a1: Capture) -> None:
    clean = a1.payloads()[:480]
    cal = load_calibration(a1.cal)
    ref, _ = _run(cal, clean)
    # seq 159 of frame 0 comes after seq 0 and 1 of frame 1.
    arrivals = clean[:159] + clean[160:162] + [clean[159]] + clean[162:]
    got, asm = _run(cal, arrivals)
    assert [f.complete for f in got] == [True, True, True]
    assert asm.totals.out_of_order == 1 and asm.totals.missing == 0
    np.testing.assert_array_equal(got[0].xyz, ref[0].xyz)


def test_lost_frame_start_still_splits_frames(a1: Capture) -> None:
    clean = a1.payloads()[:480]
    arrivals = clean[:160] + clean[161:]  # seq 0 (0xAAAA) of frame 1 lost
    frames, _asm = _run(None, arrivals)
    assert len(frames) == 3 and [f.stats.missing for f in frames] == [0, 1, 0]
    assert frames[1].missing[:320].all() and not frames[1].missing[320:].any()


def test_tail_and_head_lost_across_a_boundary_still_two_frames(a1: Capture) -> None:
    clean = a1.payloads()[:480]
    # Frame 0 loses seq 100–159 and frame 1 loses seq 0–50: seq still rises (99 → 51), so only
    # the device time (more than a frame period apart) can split them.
    arrivals = clean[:100] + clean[211:]
    frames, asm = _run(None, arrivals)
    assert len(frames) == 3
    assert [f.stats.missing for f in frames] == [60, 51, 0]
    assert asm.totals.missing == 111


def test_capture_starting_and_ending_mid_frame_is_partial_not_missing(a1: Capture) -> None:
    clean = a1.payloads()[11:330]  # seq 11 of frame 0 … seq 9 of frame 2
    frames, asm = _run(None, clean)
    assert len(frames) == 3 and asm.totals.missing == 0
    assert [f.complete for f in frames] == [False, True, False]
    assert frames[0].meta["partial"] and frames[2].meta["partial"]
    assert frames[0].missing[: 11 * 320].all() and not frames[0].missing[11 * 320 :].any()


def test_empty_and_garbage_only_streams_do_not_crash(rng) -> None:
    frames, asm = _run(None, [])
    assert frames == [] and asm.totals.received == 0
    junk = [(0, rng.integers(0, 256, int(rng.integers(0, 2000)), dtype=np.uint8).tobytes())
            for _ in range(200)]  # fmt: skip
    frames, asm = _run(None, junk)
    assert frames == [] and asm.totals.malformed == 200


def test_hold_packets_must_be_positive() -> None:
    with pytest.raises(ValueError, match="hold_packets"):
        FrameAssembler(None, hold_packets=0)


@pytest.mark.parametrize("name", ["ML30S_A1_Default", "ML30SPlus_Default"])
def test_frames_lost_whole_count_as_missing(shared_data, name: str) -> None:
    from .conftest import CAPTURES

    cap = Capture(
        name, shared_data / f"ml30s/{name}.pcap", shared_data / f"ml30s/{name}.cal", *CAPTURES[name]
    )
    clean = cap.payloads()
    # Frame 2 loses its last 10 packets, frames 3 and 4 vanish, frame 5 loses its first 21.
    arrivals = clean[:470] + clean[821:]
    frames, asm = _run(None, arrivals)
    assert len(frames) == cap.frames - 2
    assert asm.frames_lost == 2
    assert asm.totals.missing == 10 + 2 * 160 + 21
    assert [f.stats.missing for f in frames[1:4]] == [0, 10, 21]


def test_device_clock_jump_is_not_loss(a1: Capture, caplog: pytest.LogCaptureFixture) -> None:
    clean = a1.payloads()[:480]
    later = []
    for t, p in clean[320:]:
        b = bytearray(p)
        sec = int.from_bytes(b[1284:1290], "big") + 3600  # the PTP clock stepped an hour ahead
        b[1284:1290] = sec.to_bytes(6, "big")
        later.append((t, bytes(b)))
    frames, asm = _run(None, clean[:320] + later)
    assert len(frames) == 3 and asm.frames_lost == 0 and asm.totals.missing == 0
    assert "clock step" in caplog.text


@pytest.mark.slow
def test_table_broadcast_on_the_data_port_gives_xyz(a1: Capture, tmp_path) -> None:
    from drivers.ml30s import open_source
    from drivers.pcap import PcapWriter
    from sim.ml30s_calserver import cal_packets, cal_pairs

    cal = load_calibration(a1.cal)
    clean = a1.payloads()
    ref, _ = _run(cal, clean)
    cal_pk = cal_packets(cal_pairs(a1.cal), code=b"30S_A1", mode=0)
    # The table arrives in reverse order, spread over the first three frames; a repeat too.
    arrivals = list(clean)
    for k, p in enumerate(reversed(cal_pk)):
        arrivals.insert(1 + k, (0, p))
    arrivals.insert(450, (0, cal_pk[7]))
    got, asm = _run(None, arrivals)
    assert asm.totals.malformed == 0 and asm.cal is not None
    assert len(got) == 10
    # Frame 0 completed after the table had arrived, so every frame has XYZ. The table crosses
    # the wire as float32 (at most 2e-6° per angle: 2 µm at the farthest return, 55 m), and each
    # side rounds its output to float32 (one ulp, 4 µm at 55 m): 10 µm covers both.
    for g, r in zip(got, ref, strict=True):
        np.testing.assert_allclose(g.xyz, r.xyz, atol=1e-5)
    # A recording holding the table needs no .cal either.
    path = tmp_path / "with_table.pcap"
    with PcapWriter(path) as w:
        for i, p in enumerate(cal_pk):
            w.write_udp(p, i, dst=("255.255.255.255", 2368))
        for t, p in clean[:160]:
            w.write_udp(p, t)
    (frame,) = list(open_source(path))
    np.testing.assert_allclose(frame.xyz, ref[0].xyz, atol=1e-5)


def test_repeat_arriving_after_its_frame_was_delivered_is_a_duplicate_not_late(a1: Capture):
    clean = a1.payloads()[:480]
    # A repeat of frame 0's seq 150 comes 40 packets into frame 1: frame 0 is delivered by then
    # (32 packets held). It used to be counted as a late packet.
    arrivals = [*clean[:200], clean[150], *clean[200:]]
    frames, asm = _run(None, arrivals)
    assert asm.totals.as_dict() == {
        "received": 480, "missing": 0, "duplicated": 1, "out_of_order": 0, "malformed": 0,
    }  # fmt: skip
    assert [f.stats.duplicated for f in frames] == [0, 1, 0]
    # A packet that really is late, with bytes the delivered frame does not hold, stays late.
    late = bytearray(clean[150][1])
    late[100] ^= 0xFF
    frames, asm = _run(None, [*clean[:150], *clean[151:200], (0, bytes(late)), *clean[200:]])
    assert (asm.totals.out_of_order, asm.totals.duplicated, asm.totals.missing) == (1, 0, 1)


@pytest.mark.parametrize("batch", [0, 100_000])
def test_a_late_repeat_still_finds_the_frame_delivered_last_when_buffers_are_reused(
    a1: Capture, batch: int
) -> None:
    # A frame's arrays are reused two deliveries later; the frame delivered last must keep
    # its packets, or a late repeat of one of them reads as a late packet instead.
    clean = a1.payloads()
    cal = load_calibration(a1.cal)
    ref, _ = _run(cal, clean)
    # Frame 5 delivered (frame 6 held 32 packets), frame 6 still held, frame 7 open on the
    # arrays of frame 4: a repeat of frame 5 now is too late to place, and is a duplicate.
    at = 7 * 160 + 10
    arrivals = [*clean[:at], clean[5 * 160 + 20], *clean[at:]]
    got, asm = _run(cal, arrivals, batch=batch)
    assert asm.totals.duplicated == 1 and asm.totals.out_of_order == 0
    assert [f.stats.duplicated for f in got] == [int(i == 7) for i in range(len(got))]
    for g, r in zip(got, ref, strict=True):
        for name in ("xyz", "distance", "flags", "t_ns", "valid", "missing"):
            np.testing.assert_array_equal(getattr(g, name), getattr(r, name), name)


def test_a_clean_stream_goes_by_push_only_for_its_first_packet(a1: Capture) -> None:
    # Every later frame opens in bulk (push_batch's own path, checked above to give push's
    # frames and counts), not one push per frame.
    calls = []

    class Counting(FrameAssembler):
        def push(self, payload: bytes, t_host_ns: int) -> list[LidarFrame]:
            calls.append(t_host_ns)
            return super().push(payload, t_host_ns)

    clean = a1.payloads()
    asm = Counting(load_calibration(a1.cal))
    pk = np.frombuffer(b"".join(p for _, p in clean), np.uint8).reshape(-1, 1304)
    frames = asm.push_batch(pk, np.array([t for t, _ in clean], dtype=np.int64)) + asm.finish()
    assert len(frames) == a1.frames and asm.totals.received == len(clean)
    assert calls == [clean[0][0]]
