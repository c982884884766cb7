"""The Wireshark dissector on the four real ML-30S captures, point by point against drivers.ml30s.

One tshark run a capture (in parallel, the dissector decodes 512,000 points a capture through
Lua): every datagram on the data and heartbeat ports is ours, none is malformed or draws an
expert warning, each point packet's seq and device time equal the driver's, and for every frame
the driver assembles, every slot it holds has the same frame, point index, fire number,
distance, reflectivity, flags, FOV and calibration row in the dissector's output.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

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


@pytest.fixture(scope="module")
def dissected(shared_data: Path) -> dict[str, list[dict[str, list[str]]]]:
    paths = {name: shared_data / "ml30s" / f"{name}.pcap" for name in CAPTURES}
    procs = {name: subprocess.Popen(tshark_command(p, FIELDS), stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True)
             for name, p in paths.items()}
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
def test_every_datagram_on_our_ports_decodes_with_no_malformed_packet(name, dissected,
                                                                       shared_data):
    rows = dissected[name]
    expected = [d for d in read_udp(shared_data / "ml30s" / f"{name}.pcap")
                if d.dst[1] in (DATA_PORT, HEARTBEAT_PORT)]
    assert len(_ours(rows)) == len(expected) > 0
    assert [r for r in rows if r["_ws.malformed"] or r["_ws.expert.severity"]] == []


@pytest.mark.parametrize("name", CAPTURES)
def test_packet_seq_time_and_heartbeats_match_the_driver(name, dissected, shared_data):
    ours = _ours(dissected[name])
    datagrams = [d for d in read_udp(shared_data / "ml30s" / f"{name}.pcap")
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
def test_every_point_of_every_frame_matches_the_driver(name, dissected, shared_data):
    slots = _slots(dissected[name])
    frames = list(PcapSource(shared_data / "ml30s" / f"{name}.pcap", table_from_file=False))
    assert sorted(slots) == [f.frame_id for f in frames]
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
