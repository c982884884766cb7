"""Angle tables: .cal files of every variant, the TCP table read against the real tables."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from drivers.errors import DeviceError, DeviceTimeout, LinkLost
from drivers.ml30s import layout_of, load_calibration, read_calibration_tcp, save_calibration
from sim.ml30s_calserver import CalServer

from .conftest import Capture


def test_load_every_real_table(capture: Capture) -> None:
    cal = load_calibration(capture.cal)
    ref = capture.table()
    assert cal.rows == len(ref) == capture.slots // 8
    np.testing.assert_array_equal(cal.azimuth_deg, ref[:, 1::2])
    np.testing.assert_array_equal(cal.elevation_deg, ref[:, 2::2])
    headerless = capture.name == "ML30S_A1_Default"
    assert (cal.mode is None) == headerless


def test_directions_are_unit_vectors_along_plus_y_at_zero(a1: Capture) -> None:
    cal = load_calibration(a1.cal)
    d = cal.directions(layout_of(0x04, 0xFF, 1))
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    assert cal.directions(layout_of(0x04, 0xFF, 1)) is d  # computed once per layout
    # Spec §3.2 axes: azimuth 0, elevation 0 is +Y; positive azimuth toward +X; elevation to +Z.
    from drivers.ml30s.calibration import unit_vectors_rad

    np.testing.assert_allclose(unit_vectors_rad(np.array([0.0]), np.array([0.0])), [[0, 1, 0]])
    np.testing.assert_allclose(
        unit_vectors_rad(np.array([np.pi / 2]), np.array([0.0])), [[1, 0, 0]], atol=1e-15
    )
    np.testing.assert_allclose(
        unit_vectors_rad(np.array([0.0]), np.array([np.pi / 2])), [[0, 0, 1]], atol=1e-15
    )


def test_wrong_table_for_the_mode_names_the_file(shared_data: Path) -> None:
    cal = load_calibration(shared_data / "ml30s" / "ML30S_A1_downsample_1_2.cal")
    with pytest.raises(ValueError, match=r"downsample_1_2\.cal: table has 3200 rows"):
        cal.directions(layout_of(0x04, 0xFF, 1))


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("1 " + "0 " * 15 + "\n", r"bad\.cal:1: 16 columns"),
        ("# c\nVERSION 0.1\n1 " + "0 " * 16 + "\n3 " + "0 " * 16 + "\n", r"bad\.cal:4: row index"),
        ("1 " + "x " * 16 + "\n", r"bad\.cal:1: not a number"),
        ("Mode ML30S_160_1_2\n1 " + "0 " * 16 + "\n", r"needs 3200"),
        ("# only a comment\n", r"no calibration rows"),
    ],
)
def test_bad_cal_files(tmp_path: Path, text: str, match: str) -> None:
    path = tmp_path / "bad.cal"
    path.write_text(text)
    with pytest.raises(ValueError, match=match):
        load_calibration(path)


@pytest.mark.parametrize("sep", ["\n", "\r\n", "\n\n", "\n# a note\n", "\n \t\n"])
def test_a_table_reads_the_same_however_its_lines_are_spelled(tmp_path: Path, sep: str) -> None:
    # numpy's parser reads the rows at once; a comment among them sends the table to the
    # line-by-line parse: either way the same values, and an inline comment is refused by both
    rows = [f"{i} " + "\t".join(f"{0.25 * i + k:.6f}" for k in range(16)) for i in (1, 2, 3)]
    path = tmp_path / "t.cal"
    path.write_bytes(("VERSION 1\n" + sep.join(rows) + "\n").encode())
    cal = load_calibration(path)
    want = np.array([[0.25 * i + k for k in range(16)] for i in (1, 2, 3)])
    np.testing.assert_array_equal(cal.azimuth_deg, want[:, 0::2])
    np.testing.assert_array_equal(cal.elevation_deg, want[:, 1::2])
    path.write_text(rows[0] + " # inline\n")
    with pytest.raises(ValueError, match=r"t\.cal:1: 19 columns"):
        load_calibration(path)


@pytest.mark.slow
def test_save_and_load_round_trip(capture: Capture, tmp_path: Path) -> None:
    cal = load_calibration(capture.cal)
    out = tmp_path / "copy.cal"
    save_calibration(cal, out)
    back = load_calibration(out)
    assert back.mode == cal.mode
    np.testing.assert_array_equal(back.azimuth_deg, cal.azimuth_deg)
    np.testing.assert_array_equal(back.elevation_deg, cal.elevation_deg)


def _read_served(cal_path: Path, model: str):
    with CalServer(cal_path) as server:
        host, port = server.address
        return read_calibration_tcp(host, port=port, model=model, timeout_s=5)


def _assert_same_table(got, want) -> None:
    assert got.rows == want.rows
    # The wire carries float32; 3-decimal degrees survive it to within half a float32 ulp.
    np.testing.assert_allclose(got.azimuth_deg, want.azimuth_deg, atol=1e-5)
    np.testing.assert_allclose(got.elevation_deg, want.elevation_deg, atol=1e-5)


def test_tcp_read_gives_the_served_table(capture: Capture) -> None:
    want = load_calibration(capture.cal)
    got = _read_served(capture.cal, "ML30S")
    _assert_same_table(got, want)
    if capture.slots < 51200:  # the mode byte of the CAL packets says 1/2 or 1/4
        assert got.mode == want.mode


def test_tcp_read_with_the_ml30s_plus_command(shared_data: Path) -> None:
    path = shared_data / "ml30s" / "ML30SPlus_Default.cal"
    _assert_same_table(_read_served(path, "ML30S+"), load_calibration(path))


@pytest.mark.parametrize(
    ("fault", "error", "match"),
    [
        ("nack", DeviceError, "refused"),
        ("hangup", LinkLost, "closed after"),
        ("silent", DeviceTimeout, "no answer"),
    ],
)
def test_tcp_faults_raise_named_errors(a1: Capture, fault: str, error: type, match: str) -> None:
    with CalServer(a1.cal, fault=fault) as server:
        host, port = server.address
        with pytest.raises(error, match=match) as info:
            read_calibration_tcp(host, port=port, timeout_s=0.5)
    assert f"tcp://{host}:{port}" in str(info.value)


def test_tcp_nobody_listening_is_link_lost() -> None:
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    with pytest.raises(LinkLost, match=str(port)):
        read_calibration_tcp("127.0.0.1", port=port, timeout_s=0.5)


@pytest.mark.parametrize("name", ["ML30SPlus_Default", "ML30S_A1_downsample_1_4"])
def test_tcp_read_ml30s_plus_b1_framed_protocol(shared_data: Path, name: str) -> None:
    path = shared_data / "ml30s" / f"{name}.cal"
    want = load_calibration(path)
    got = _read_served(path, "ML30S+ B1")
    _assert_same_table(got, want)
    assert (got.mode is None) == (want.rows == 6400)


@pytest.mark.parametrize(
    ("fault", "error", "match"),
    [("nack", DeviceError, "refused"), ("badsum", DeviceError, "checksum"),
     ("hangup", LinkLost, "closed after")],
)  # fmt: skip
def test_tcp_b1_faults(a1: Capture, fault: str, error: type, match: str) -> None:
    with CalServer(a1.cal, fault=fault) as server:
        host, port = server.address
        with pytest.raises(error, match=match):
            read_calibration_tcp(host, port=port, model="ML30S+ B1", timeout_s=1)


def test_unknown_model_lists_the_known_ones() -> None:
    with pytest.raises(ValueError, match="ML30S\\+ B1"):
        read_calibration_tcp("127.0.0.1", model="ML30X")


@pytest.mark.slow
def test_stray_cal_packet_beyond_the_set_does_not_block_the_table(a1: Capture) -> None:
    from drivers.ml30s.calibration import CalCollector
    from sim.ml30s_calserver import cal_packets, cal_pairs

    packets = cal_packets(cal_pairs(a1.cal), code=b"30S_A1", mode=0)  # 400 of them
    stray = packets[0][:9] + (400).to_bytes(2, "big") + packets[0][11:]  # seq 400 of 0…399
    collector = CalCollector()
    assert collector.add(packets[0]) is None
    assert collector.add(stray) is None
    got = [collector.add(p) for p in packets[1:]]
    assert all(t is None for t in got[:-1]) and got[-1] is not None
    _assert_same_table(got[-1], load_calibration(a1.cal))


def test_the_angle_table_is_named_for_what_it_is(a1) -> None:
    import re
    from pathlib import Path

    import drivers.ml30s as ml30s
    from drivers.ml30s.calibration import AngleTable

    assert isinstance(ml30s.load_calibration(a1.cal), AngleTable)
    assert "AngleTable" in ml30s.__all__ and "Calibration" not in ml30s.__all__
    # No module imports the ML-30S table under its old name.
    root = Path(__file__).resolve().parents[2]
    old = re.compile(r"from drivers\.ml30s(\.calibration)? import [^\n]*\bCalibration\b")
    users = [p for room in ("app", "drivers", "sim", "fusion")
             for p in (root / room).rglob("*.py") if old.search(p.read_text())]  # fmt: skip
    assert users == []
