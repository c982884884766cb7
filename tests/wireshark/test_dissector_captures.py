"""The Wireshark dissector on the four real ML-30S captures, point by point against drivers.ml30s.

Each capture is cut to a sample first (:func:`sampled_capture`): every datagram but the point
packets, and the point packets of its first two frames and its last. The sample keeps what
differs between frames (a partial first or last frame, the seq wrap between frames, the
heartbeats, each capture's layout) while the dissector's Lua decodes about a quarter of the
1.7 million points, which cost ~55 s of CPU a run whole. One tshark run a sample (in parallel):
every datagram on the data and heartbeat ports is ours, none is malformed or draws an expert
warning, each point packet's seq and device time equal the driver's, and for every frame the
driver assembles from the sample, every slot it holds has the same frame, point index, fire
number, distance, reflectivity, flags, FOV and calibration row in the dissector's output.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import dpkt
import numpy as np
import pytest

from drivers.ml30s.heartbeat import HEARTBEAT_PORT, parse_heartbeat
from drivers.ml30s.packet import PACKET_LEN, RANGE_UNIT_M, decode_packet, slot_tables
from drivers.ml30s.source import PcapSource
from drivers.pcap import read_udp
from tests.wireshark.conftest import parse_fields, tshark_command

CAPTURES = ["ML30S_A1_Default", "ML30SPlus_Default", "ML30S_A1_downsample_1_2",
            "ML30S_A1_downsample_1_4"]
DATA_PORT = 2368
POINT = ["index", "fire", "distance", "reflectivity", "flags", "fov", "row"]
FIELDS = ["frame.protocols", "udp.dstport", "_ws.malformed", "_ws.expert.severity",
          "zvision.frame", "zvision.seq", "zvision.time", "zvision.hb.serial", "zvision.hb.ip",
          "zvision.hb.data_port", *[f"zvision.point.{p}" for p in POINT]]

pytestmark = pytest.mark.slow


def _point_packet_seq(buf: bytes) -> tuple[str, int] | None:
    """(sender, seq) of a record that is a point packet on the data port, else None."""
    ip = dpkt.ethernet.Ethernet(buf).data
    udp = ip.data if isinstance(ip, dpkt.ip.IP) else None
    if not isinstance(udp, dpkt.udp.UDP) or udp.dport != DATA_PORT or len(udp.data) != PACKET_LEN:
        return None
    return f"{ip.src.hex()}:{udp.sport}", decode_packet(bytes(udp.data)).seq


def sampled_capture(src: Path, out: Path) -> Path:
    """``src`` with every record but the point packets, and the point packets of its first two
    frames and its last (a frame per sender ends where seq does not grow, as the driver and the
    dissector count). Records are copied as they are, timestamps included."""
    with open(src, "rb") as f:
        reader = dpkt.pcap.Reader(f)
        linktype, snaplen = reader.datalink(), reader.snaplen
        records = list(reader)
    frame_of: list[int | None] = []
    last: dict[str, tuple[int, int]] = {}  # sender -> (frame, seq)
    for _, buf in records:
        key = _point_packet_seq(buf)
        if key is None:
            frame_of.append(None)
            continue
        sender, seq = key
        frame, prev = last.get(sender, (-1, 1 << 16))
        frame += seq <= prev
        last[sender] = (frame, seq)
        frame_of.append(frame)
    n_frames = max(n for n in frame_of if n is not None) + 1
    keep = {0, 1, n_frames - 1}
    with open(out, "wb") as f:
        writer = dpkt.pcap.Writer(f, snaplen=snaplen, linktype=linktype)
        for (ts, buf), frame in zip(records, frame_of, strict=True):
            if frame is None or frame in keep:
                writer.writepkt(buf, ts=ts)
    return out


@pytest.fixture(scope="module")
def samples(shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("captures")
    return {name: sampled_capture(shared_data / "ml30s" / f"{name}.pcap", root / f"{name}.pcap")
            for name in CAPTURES}


@pytest.fixture(scope="module")
def dissected(samples: dict[str, Path]) -> dict[str, list[dict[str, list[str]]]]:
    procs = {name: subprocess.Popen(tshark_command(p, FIELDS), stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True)
             for name, p in samples.items()}
    out = {}
    for name, proc in procs.items():
        stdout, stderr = proc.communicate(timeout=900)
        assert proc.returncode == 0, stderr
        assert "Lua" not in stderr and "rror" not in stderr, stderr
        out[name] = parse_fields(stdout, FIELDS)
    return out


def _ours(rows: list[dict[str, list[str]]]) -> list[dict[str, list[str]]]:
    return [r for r in rows if r["frame.protocols"] and
            r["frame.protocols"][0].endswith(":zvision")]


@pytest.mark.parametrize("name", CAPTURES)
def test_every_datagram_on_our_ports_decodes_with_no_malformed_packet(name, dissected, samples):
    rows = dissected[name]
    expected = [d for d in read_udp(samples[name])
                if d.dst[1] in (DATA_PORT, HEARTBEAT_PORT)]
    assert len(_ours(rows)) == len(expected) > 0
    assert [r for r in rows if r["_ws.malformed"] or r["_ws.expert.severity"]] == []


@pytest.mark.parametrize("name", CAPTURES)
def test_packet_seq_time_and_heartbeats_match_the_driver(name, dissected, samples):
    ours = _ours(dissected[name])
    datagrams = [d for d in read_udp(samples[name])
                 if d.dst[1] in (DATA_PORT, HEARTBEAT_PORT)]
    heartbeats = 0
    for row, d in zip(ours, datagrams, strict=True):
        if d.dst[1] == DATA_PORT and len(d.payload) == PACKET_LEN:
            pkt = decode_packet(d.payload)
            assert int(row["zvision.seq"][0]) == pkt.seq
            secs, nsecs = row["zvision.time"][0].split(".")
            assert int(secs) * 10**9 + int(nsecs.ljust(9, "0")) == pkt.t_ns
        else:
            hb = parse_heartbeat(d.payload)
            assert hb is not None
            heartbeats += 1
            assert row["zvision.hb.serial"] == [hb.serial]
            assert row["zvision.hb.ip"] == [hb.ip]
            assert row["zvision.hb.data_port"] == [str(hb.data_port)]
    assert heartbeats == {"ML30S_A1_Default": 0}.get(name, heartbeats)


def _slots(rows: list[dict[str, list[str]]]) -> dict[int, dict[str, np.ndarray]]:
    """frame number → each point field over the frame's packets, concatenated."""
    frames: dict[int, dict[str, list[np.ndarray]]] = {}
    for r in rows:
        if not r["zvision.point.index"]:
            continue
        per = frames.setdefault(int(r["zvision.frame"][0]), {p: [] for p in POINT})
        for p in POINT:
            values = r[f"zvision.point.{p}"]
            if p == "flags":  # printed as 0x%08x
                raw = bytes.fromhex("".join(v[2:] for v in values))
                per[p].append(np.frombuffer(raw, dtype=">u4").astype(np.int64))
            else:
                per[p].append(np.array(values, dtype=np.float64 if p == "distance" else np.int64))
    return {n: {p: np.concatenate(v) for p, v in per.items()} for n, per in frames.items()}


@pytest.mark.parametrize("name", CAPTURES)
def test_every_point_of_every_frame_matches_the_driver(name, dissected, samples):
    slots = _slots(dissected[name])
    frames = list(PcapSource(samples[name], table_from_file=False))
    assert sorted(slots) == [f.frame_id for f in frames] == [0, 1, 2]
    for frame in frames:
        got = slots[frame.frame_id]
        held = np.flatnonzero(~frame.missing)
        # the dissector shows exactly the slots whose packets the driver placed, in order
        np.testing.assert_array_equal(got["index"], frame.point_index[held])
        # the driver keeps float32 metres; the dissector's doubles sit on the 1.5 mm grid
        np.testing.assert_array_equal(got["distance"].astype(np.float32), frame.distance[held])
        steps = got["distance"] / RANGE_UNIT_M
        np.testing.assert_allclose(steps, np.round(steps), atol=1e-6, rtol=0)
        np.testing.assert_array_equal(got["reflectivity"], frame.reflectivity[held])
        np.testing.assert_array_equal(got["flags"], frame.flags[held])
        layout = frame.meta["layout"]
        tables = slot_tables(layout)
        np.testing.assert_array_equal(got["fov"], tables.fov[held])
        np.testing.assert_array_equal(got["row"], tables.row[held])
        fires_per_packet = 320 // layout.echo
        seq = held // 320
        np.testing.assert_array_equal(got["fire"],
                                      seq * fires_per_packet + tables.fire_in_packet[held])


@pytest.mark.parametrize("name", CAPTURES)
def test_the_sample_is_the_first_two_and_the_last_frame_and_every_other_datagram(name, samples,
                                                                                shared_data):
    whole = shared_data / "ml30s" / f"{name}.pcap"
    frames = list(PcapSource(whole, table_from_file=False))
    kept = list(PcapSource(samples[name], table_from_file=False))
    assert len(kept) == 3 and len(frames) > 3
    for got, want in zip(kept, [frames[0], frames[1], frames[-1]], strict=True):
        np.testing.assert_array_equal(got.missing, want.missing)
        np.testing.assert_array_equal(got.distance, want.distance)

    def others(path: Path) -> list[bytes]:
        return [d.payload for d in read_udp(path)
                if not (d.dst[1] == DATA_PORT and len(d.payload) == PACKET_LEN)]

    assert others(samples[name]) == others(whole)
