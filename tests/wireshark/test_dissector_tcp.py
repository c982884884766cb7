"""The dissector on the calibration-table exchange over TCP (no public capture has one).

A client fetches the table from the sim's table server (sim/ml30s_calserver.py) on loopback; the
bytes each side sent are written as one TCP conversation on the control port, cut into 1448-byte
segments so CAL packets straddle segments and tshark must reassemble them. Every angle the
dissector shows is compared with the .cal file it was served from.
"""

from __future__ import annotations

import socket
from pathlib import Path

import numpy as np
import pytest

from sim.ml30s_calserver import B1_BODY, CMD_ML30S, CalServer, cal_pairs
from tests.wireshark.conftest import run_tshark
from tests.wireshark.tcp_pcap import write_tcp_conversation

CONTROL_PORT = 3000
B1_CMD = B1_BODY + (sum(B1_BODY) & 0xFFFF).to_bytes(2, "big")
pytestmark = pytest.mark.slow

FIELDS = ["_ws.malformed", "_ws.expert.severity", "zvision.cmd", "zvision.ack.cmd",
          "zvision.ack.status", "zvision.cal.code", "zvision.cal.seq", "zvision.cal.mode",
          "zvision.cal.first_row", "zvision.cal.azimuth", "zvision.cal.elevation",
          "zvision.b1.status", "zvision.b1.total_bytes", "zvision.b1.chunk",
          "zvision.checksum.ok"]


def _exchange(cal: Path, command: bytes, tmp_path: Path, *, fault: str | None = None) -> Path:
    with CalServer(cal, fault=fault) as server, \
            socket.create_connection(server.address, timeout=5) as s:
        s.sendall(command)
        s.shutdown(socket.SHUT_WR)
        chunks = []
        while chunk := s.recv(1 << 16):
            chunks.append(chunk)
    pcap = tmp_path / "exchange.pcap"
    write_tcp_conversation(pcap, request=command, response=b"".join(chunks),
                           server_port=CONTROL_PORT)
    return pcap


PI_WARN = 0x00600000  # expert severities: TCP's own chat and notes (handshake, close) stay below


def _warnings(rows: list[dict[str, list[str]]]) -> list[int]:
    return [int(s) for r in rows for s in r["_ws.expert.severity"] if int(s) >= PI_WARN]


def _all(rows: list[dict[str, list[str]]], name: str) -> list[str]:
    return [v for r in rows for v in r[name]]


@pytest.mark.parametrize(("table", "packets", "mode"),
                         [("ML30S_A1_Default.cal", 400, 0),
                          ("ML30S_A1_downsample_1_4.cal", 100, 2)])
def test_the_ml30s_table_exchange_decodes_to_the_served_table(shared_data, tmp_path, table,
                                                               packets, mode):
    cal = shared_data / "ml30s" / table
    rows = run_tshark(_exchange(cal, CMD_ML30S, tmp_path), FIELDS)
    assert _all(rows, "_ws.malformed") == [] and _warnings(rows) == []
    assert _all(rows, "zvision.cmd") == ["0x07"]
    assert _all(rows, "zvision.ack.cmd") == ["0x07", "0x07"]  # before and after the table
    assert _all(rows, "zvision.ack.status") == ["0x0000", "0x0000"]
    assert _all(rows, "zvision.cal.seq") == [str(i) for i in range(packets)]
    assert set(_all(rows, "zvision.cal.code")) == {"30S_A1"}
    assert set(_all(rows, "zvision.cal.mode")) == {str(mode)}
    assert _all(rows, "zvision.cal.first_row") == [str(16 * i) for i in range(packets)]
    truth = cal_pairs(cal).astype(np.float32)
    az = np.array(_all(rows, "zvision.cal.azimuth"), dtype=np.float64).astype(np.float32)
    el = np.array(_all(rows, "zvision.cal.elevation"), dtype=np.float64).astype(np.float32)
    np.testing.assert_array_equal(np.stack([az, el], axis=1), truth)


def test_the_ml30s_plus_b1_exchange_and_its_checksums(shared_data, tmp_path):
    cal = shared_data / "ml30s" / "ML30SPlus_Default.cal"
    rows = run_tshark(_exchange(cal, B1_CMD, tmp_path), FIELDS)
    assert _all(rows, "_ws.malformed") == [] and _warnings(rows) == []
    truth = cal_pairs(cal).astype(np.float32)
    assert _all(rows, "zvision.b1.status") == ["0"]
    assert _all(rows, "zvision.b1.total_bytes") == [str(truth.size * 4)]
    assert _all(rows, "zvision.b1.chunk") == [str(i) for i in range(400)]
    # the command frame, the reply and every chunk carry a good checksum
    assert _all(rows, "zvision.checksum.ok") == ["1"] * (1 + 1 + 400)
    az = np.array(_all(rows, "zvision.cal.azimuth"), dtype=np.float64).astype(np.float32)
    el = np.array(_all(rows, "zvision.cal.elevation"), dtype=np.float64).astype(np.float32)
    np.testing.assert_array_equal(np.stack([az, el], axis=1), truth)


def test_a_corrupted_chunk_checksum_is_flagged(shared_data, tmp_path):
    cal = shared_data / "ml30s" / "ML30SPlus_Default.cal"
    rows = run_tshark(_exchange(cal, B1_CMD, tmp_path, fault="badsum"), FIELDS)
    ok = _all(rows, "zvision.checksum.ok")
    # the server corrupts every chunk's sum but the first (sim/ml30s_calserver.py, "badsum")
    assert ok == ["1", "1", "1"] + ["0"] * 399
    assert _all(rows, "_ws.malformed") == []
    assert _warnings(rows) == [0x00800000] * 399  # one error a bad chunk


def test_a_refused_command_is_noted(shared_data, tmp_path):
    cal = shared_data / "ml30s" / "ML30S_A1_Default.cal"
    rows = run_tshark(_exchange(cal, CMD_ML30S, tmp_path, fault="nack"), FIELDS)
    assert _all(rows, "zvision.ack.status") == ["0xffff"]
    assert _all(rows, "zvision.cal.seq") == [] and _all(rows, "_ws.malformed") == []


def test_other_traffic_on_the_control_port_is_left_to_other_dissectors(tmp_path):
    pcap = tmp_path / "http.pcap"
    write_tcp_conversation(pcap, request=b"GET / HTTP/1.1\r\nHost: x\r\n\r\n",
                           response=b"HTTP/1.1 200 OK\r\nContent-Length: 0\r\n\r\n",
                           server_port=CONTROL_PORT)
    rows = run_tshark(pcap, ["frame.protocols", *FIELDS])
    protocols = [r["frame.protocols"][0] for r in rows]
    assert not any(p.endswith("zvision") for p in protocols)
    assert sum(p.endswith(":http") for p in protocols) == 2 and _warnings(rows) == []
