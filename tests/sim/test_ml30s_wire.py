"""The sim's ML-30S wire side: its table reader and packet encoder, pinned by the real capture and
by the project's decoder (used here only, never by the sim)."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.pcap import PcapWriter, read_udp
from sim.ml30s_wire import (
    N_SLOTS,
    PACKET_BYTES,
    PACKETS_PER_FRAME,
    RANGE_QUANTUM_M,
    directions,
    encode_frame,
    read_angle_table,
    slot_rows_fovs,
)


@pytest.fixture(scope="module")
def real_packets(shared_data):
    data = [d.payload for d in read_udp(shared_data / "ml30s" / "ML30S_A1_Default.pcap")]
    pk = np.frombuffer(b"".join(p for p in data if len(p) == PACKET_BYTES), np.uint8)
    return pk.reshape(-1, PACKET_BYTES)


@pytest.fixture(scope="module")
def table(shared_data):
    return read_angle_table(shared_data / "ml30s" / "ML30S_A1_Default.cal")


def test_table_matches_the_specs_worked_vector(table):
    # ml30s.md §3.2 worked vector: cal row 1, FOVs 0, 6, 1, 5 and row 46 FOV 7.
    assert table.azimuth_deg.shape == (6400, 8)
    np.testing.assert_array_equal(table.azimuth_deg[0, [0, 6, 1, 5]],
                                  np.float32([-39.324, 36.951, 3.321, 1.464]))
    np.testing.assert_array_equal(table.elevation_deg[0, [0, 6, 1, 5]],
                                  np.float32([-45.881, -14.753, -51.875, -16.650]))
    np.testing.assert_array_equal([table.azimuth_deg[45, 7], table.elevation_deg[45, 7]],
                                  np.float32([49.477, -12.443]))


def test_slot_mapping_of_the_worked_vector():
    rows, fovs = slot_rows_fovs()
    # Packet 0 slots 0, 1, 2, 7 → row 0, FOV 0, 6, 1, 5; packet 1 group 5 slot 3 → row 45, FOV 7.
    assert list(fovs[[0, 1, 2, 7]]) == [0, 6, 1, 5] and set(rows[[0, 1, 2, 7]]) == {0}
    f = 1 * 320 + 5 * 8 + 3
    assert (rows[f], fovs[f]) == (45, 7)


def test_default_status_words_are_the_samples_first_packet(real_packets):
    raw = np.zeros(N_SLOTS, np.uint32)
    sim = encode_frame(raw, np.full(N_SLOTS, 0x1800, np.uint32), t0_ns=0)
    np.testing.assert_array_equal(sim[0, 1294:], real_packets[0, 1294:])


def test_encoder_regenerates_the_real_capture_byte_for_byte(real_packets):
    # ml30s.md §9: regenerate the sample's payloads from its own raw words and diff the bytes.
    # The 2020 firmware's packet times are irregular (375/375/0 µs, a jump at seq 16), so the
    # timestamp bytes are compared for each frame's first packet only; all else must be equal.
    n_frames = real_packets.shape[0] // PACKETS_PER_FRAME
    assert n_frames == 10
    for k in range(n_frames):
        real = real_packets[k * PACKETS_PER_FRAME : (k + 1) * PACKETS_PER_FRAME]
        words = real[:, 4:1284].copy().view(">u4").reshape(-1).astype(np.uint32)
        sec = int.from_bytes(real[0, 1284:1290].tobytes(), "big")
        ms = int.from_bytes(real[0, 1290:1292].tobytes(), "big")
        us = int.from_bytes(real[0, 1292:1294].tobytes(), "big")
        t0 = ((sec * 1000 + ms) * 1000 + us) * 1000
        status = real[:, 1294:1302].copy().view(">u2").reshape(-1, 4)  # replayed (§9 item 5)
        sim = encode_frame(words >> 13, words & 0x1FFF, t0_ns=t0, status_words=status)
        np.testing.assert_array_equal(sim[:, :1284], real[:, :1284])
        np.testing.assert_array_equal(sim[:, 1294:], real[:, 1294:])
        np.testing.assert_array_equal(sim[0, 1284:1294], real[0, 1284:1294])


def _sim_pcap(tmp_path, rng, n_frames=2):
    """A pcap of random frames: ranges anywhere in 0.2–60 m, some no-return slots."""
    raws, flags = [], []
    path = tmp_path / "sim.pcap"
    with PcapWriter(path) as w:
        for k in range(n_frames):
            raw = np.round(rng.uniform(0.2, 60.0, N_SLOTS) / RANGE_QUANTUM_M).astype(np.uint32)
            raw[rng.random(N_SLOTS) < 0.2] = 0
            fl = np.where(raw > 0, 0x0C00 | rng.integers(0, 256, N_SLOTS), 0x1800).astype(np.uint32)
            pk = encode_frame(raw, fl, t0_ns=36_000_000_000 + k * 100_000_000)
            for s in range(PACKETS_PER_FRAME):
                t_ns = 1_700_000_000_000_000_000 + k * 100_000_000 + s * 250_000
                w.write_udp(pk[s].tobytes(), t_ns, src=("192.168.1.200", 2368),
                            dst=("255.255.255.255", 2368))
            raws.append(raw)
            flags.append(fl)
    return path, raws, flags


def test_decoder_gives_the_simulated_ranges_back_to_the_quantum(tmp_path, rng, shared_data):
    from drivers.ml30s import open_source

    cal = shared_data / "ml30s" / "ML30S_A1_Default.cal"
    path, raws, flags = _sim_pcap(tmp_path, rng)
    with open_source(path, cal=cal) as src:
        frames = list(src)
    assert len(frames) == 2
    for fr, raw, fl in zip(frames, raws, flags, strict=True):
        assert fr.n_slots == N_SLOTS and fr.complete
        # Exact: the decoder's float32 distance is raw × 1.5 mm, well inside one quantum.
        np.testing.assert_allclose(fr.distance, raw * RANGE_QUANTUM_M, rtol=0, atol=1e-5)
        np.testing.assert_array_equal(fr.valid, raw > 0)
        np.testing.assert_array_equal(fr.flags, fl)
        np.testing.assert_array_equal(fr.reflectivity, (fl & 0xFF) * (raw > 0))


def test_simulated_frames_decode_into_the_real_pattern(tmp_path, rng, shared_data, table):
    # Same slot count, same per-slot angles and the same flags layout as the real capture
    # decoded by the same decoder: a unit vector per slot from both, compared where both return.
    from drivers.ml30s import open_source

    cal = shared_data / "ml30s" / "ML30S_A1_Default.cal"
    path, raws, _ = _sim_pcap(tmp_path, rng, n_frames=1)
    with open_source(path, cal=cal) as src:
        sim = next(iter(src))
    with open_source(shared_data / "ml30s" / "ML30S_A1_Default.pcap", cal=cal) as src:
        real = next(iter(src))
    assert sim.n_slots == real.n_slots == N_SLOTS
    np.testing.assert_array_equal(sim.point_index, real.point_index)
    both = sim.valid & real.valid
    assert both.sum() > 30_000
    u_sim = sim.xyz[both] / np.linalg.norm(sim.xyz[both], axis=1, keepdims=True)
    u_real = real.xyz[both] / np.linalg.norm(real.xyz[both], axis=1, keepdims=True)
    # float32 xyz at up to 60 m: 1e-5 of a unit vector is far below one table step (≈0.02°).
    np.testing.assert_allclose(u_sim, u_real, atol=1e-5)
    # And the sim's own table directions agree with the decoder's (the reader is independent).
    az, el = table.slot_angles_deg()
    np.testing.assert_allclose(directions(az, el)[both], u_sim, atol=1e-4)
    # No-return words carry exactly the real capture's 0x1800 flags.
    assert set(np.unique(real.flags[~real.valid])) == {0x1800}
    assert set(np.unique(sim.flags[~sim.valid])) == {0x1800}
    assert raws[0].size == N_SLOTS


def test_heartbeat_reads_back_with_the_project_parser():
    from drivers.ml30s import parse_heartbeat
    from sim.ml30s_wire import encode_heartbeat

    beat = encode_heartbeat(serial="Z1AS010402MK070034", lidar_ip="192.168.1.200",
                            dest_ip="127.0.0.1", dest_port=40123, downsample=2)
    assert len(beat) == 138
    hb = parse_heartbeat(beat, source=("127.0.0.1", 5))
    assert (hb.model, hb.serial, hb.ip, hb.data_port) == (
        "ML30S", "Z1AS010402MK070034", "192.168.1.200", 40123)
    assert (hb.dest_ip, hb.time_sync, hb.downsample) == ("127.0.0.1", "PTP", 4)
    assert "first" in hb.echo_mode
