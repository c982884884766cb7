"""The bench end to end: a full-size rendered session, its LiDAR behind the glass, the commands,
and the devices served on their wires."""

from __future__ import annotations

import ast
import itertools
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from app.simrender import render_session
from drivers.session import open_session, verify
from sim.bench import Devices
from sim.serve import Bench

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def glass_session(tmp_path_factory, shared_data):
    out = tmp_path_factory.mktemp("render") / "glass"
    summary = render_session(out, scene="glass-cart", seed=11, frames_per_angle=4,
                             cal=shared_data / "ml30s" / "ML30S_A1_Default.cal")
    return out, summary


def _target_box(target: dict) -> tuple[np.ndarray, np.ndarray]:
    """A truth target's corners (lo, hi) in the LiDAR frame, 5 cm larger on every side for the
    range noise and the mixed pixels at its edges. ``size_m`` is [w, h, d] = [ΔX, ΔZ, ΔY]."""
    w, h, d = target["size_m"]
    half = np.array([w, d, h]) / 2 + 0.05
    c = np.asarray(target["center_lidar"])
    return c - half, c + half


def _lidar_frames(session_dir: Path):
    from drivers.ml30s import open_source

    with open_source(session_dir / "streams" / "lidar.pcap",
                     cal=session_dir / "streams" / "lidar.cal") as src:
        return list(src)


@pytest.mark.slow
def test_render_writes_the_session_contract(glass_session, shared_data):
    out, summary = glass_session
    s = open_session(out)
    assert verify(s) == []
    truth = s.read_json("truth.json")
    K = np.asarray(truth["intrinsics"]["K"])
    assert K.shape == (3, 3) and truth["intrinsics"]["size"] == [720, 576]
    assert len(truth["intrinsics"]["dist"]) == 5
    R = np.asarray(truth["extrinsics"]["R"])
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert len(truth["extrinsics"]["t"]) == 3
    corners = np.asarray(truth["glass"]["corners_lidar"])
    normal = np.asarray(truth["glass"]["normal_lidar"])
    assert corners.shape == (4, 3)
    # Counter-clockwise as seen from the sensors ⇔ the right-hand normal points back at them.
    n_ccw = np.cross(corners[1] - corners[0], corners[2] - corners[1])
    np.testing.assert_allclose(n_ccw / np.linalg.norm(n_ccw), normal, atol=1e-12)
    assert normal @ (np.zeros(3) - corners.mean(axis=0)) > 0
    (cart,) = [t for t in truth["targets"] if t["name"] == "cart"]
    assert cart["range_m"] == pytest.approx(np.linalg.norm(cart["center_lidar"]))
    assert len(cart["size_m"]) == 3
    assert set(truth["polarization"]) >= {"convention", "zero_offset_deg", "handedness"}
    for a in ("000", "045", "090", "135"):
        img = s.read_image(f"capture/I{a}.tiff")
        assert img.dtype == np.float32 and img.shape == (576, 720)
    m = s.manifest
    assert set(m["angles_reached_deg"]) == {"0", "45", "90", "135"}
    assert m["frames_per_angle"] == 4 and m["black_level_dn"] == 16
    assert s.path("streams/lidar.cal").read_bytes() == (
        shared_data / "ml30s" / "ML30S_A1_Default.cal").read_bytes()
    # The byte log has both directions, in the ByteLog format.
    recs = [json.loads(line) for line in s.path("streams/polarizer.jsonl").read_text().splitlines()]
    assert {r["dir"] for r in recs} == {"tx", "rx"}
    assert any("MOVE" in r["data"] for r in recs if r["dir"] == "tx")
    rows = s.camera_index()
    pngs = sorted(p.name for p in s.path("streams/camera").glob("*.png"))
    assert [r["file"] for r in rows] == pngs == [f"{int(r['seq']):06d}.png" for r in rows]
    t_ns = np.array([int(r["t_ns"]) for r in rows])
    np.testing.assert_array_equal(np.diff(t_ns), 40_000_000)  # 25 frames/s on the bench clock
    # Moves happened during the stream: the index marks those frames, none of them was kept.
    moving = {int(r["seq"]) for r in rows if r["moving"] == "1"}
    assert len(moving) >= 10
    kept = {q for seqs in m["frames_kept"].values() for q in seqs}
    assert len(kept) == 16 and not kept & moving
    arrays = s.read_npz("truth.npz")
    assert arrays["stokes_dn"].shape == (3, 576, 720)
    assert arrays["depth_m"].shape == arrays["object_id"].shape == (576, 720)
    assert summary["lidar_frames"] >= 10


@pytest.mark.slow
def test_no_lidar_return_from_behind_the_pane(glass_session):
    out, _ = glass_session
    truth = open_session(out).read_json("truth.json")
    c = np.asarray(truth["glass"]["corners_lidar"])
    n = np.asarray(truth["glass"]["normal_lidar"])
    right = (c[1] - c[0]) / np.linalg.norm(c[1] - c[0])
    up = (c[3] - c[0]) / np.linalg.norm(c[3] - c[0])
    w, h = np.linalg.norm(c[1] - c[0]), np.linalg.norm(c[3] - c[0])
    frames = _lidar_frames(out)
    assert len(frames) >= 10
    for fr in frames:
        u = fr.xyz[fr.valid].astype(np.float64)
        d = fr.distance[fr.valid].astype(np.float64)
        u = u / d[:, None]
        s = (c[0] @ n) / (u @ n)  # range to the pane's plane along each ray
        p = u * s[:, None] - c[0]
        a, b = p @ right, p @ up
        margin = 0.02  # rays within 2 cm of the pane's edge are not judged
        inside = (s > 0) & (a > margin) & (a < w - margin) & (b > margin) & (b < h - margin)
        # From behind the pane: further than its plane by 0.5 m. Nothing stands closer than
        # 1.1 m behind it (the cart), and the pane's own weak returns (σ_R ≈ 0.9 cm at I = 0,
        # a 12 % Laplace tail of scale 1.4 cm, +1 cm walk) reach 0.5 m with odds of ~e⁻³⁵.
        behind = inside & (d > s + 0.5)
        assert behind.sum() == 0, f"frame {fr.frame_id}: {behind.sum()} returns behind the pane"
        on_pane = inside & (np.abs(d - s) < 0.5)
        assert on_pane.sum() > 1000  # the pane's own returns are there (≈1800 rays)


@pytest.mark.slow
def test_cli_render_open_room_returns_the_cart(tmp_path, capsys, shared_data):
    out = tmp_path / "open"
    rc = main(["sim", "render", "--scene", "open-room", "--out", str(out), "--seed", "2",
               "--frames-per-angle", "1", "--json",
               "--cal", str(shared_data / "ml30s" / "ML30S_A1_Default.cal")])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["scene"] == "open-room" and summary["camera_frames"] > 4
    truth = open_session(out).read_json("truth.json")
    assert truth["glass"] is None
    (cart,) = [t for t in truth["targets"] if t["name"] == "cart"]
    lo, hi = _target_box(cart)
    for fr in _lidar_frames(out):
        xyz = fr.xyz[fr.valid]
        on_cart = np.all((xyz > lo) & (xyz < hi), axis=1)
        assert on_cart.sum() > 300  # its front face through the opening: ≈640 fires


@pytest.mark.slow
def test_cli_errors_are_one_line_exit_2(tmp_path, capsys):
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "session.json").write_text("{}")
    rc = main(["sim", "render", "--out", str(tmp_path / "s"), "--frames-per-angle", "1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "session.json" in err[0]
    with pytest.raises(SystemExit) as exc:
        main(["sim", "render", "--scene", "no-such-scene", "--out", str(tmp_path / "x")])
    assert exc.value.code == 2
    assert "unknown scene 'no-such-scene'" in capsys.readouterr().err
    rc = main(["sim", "render", "--scene", str(tmp_path / "bad.json"), "--out",
               str(tmp_path / "y")])
    assert rc == 2 and "bad.json" in capsys.readouterr().err


@pytest.mark.slow
def test_serve_puts_the_devices_on_their_wires(shared_data):
    from drivers.camera import open_camera
    from drivers.polarizer import Polarizer

    dev = Devices.build("glass-cart", seed=4, cal=shared_data / "ml30s" / "ML30S_A1_Default.cal")
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)  # two frames' worth and more
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    with Bench(dev, lidar_dest=rx.getsockname()) as bench:
        line = bench.start()
        assert line["lidar"] == {"host": "127.0.0.1", "port": rx.getsockname()[1]}
        # Read the packets at once: a loopback socket buffer holds only ~100 datagrams.
        packets = [rx.recv(2048) for _ in range(320)]
        assert {len(p) for p in packets} == {1304}
        seq = [((p[2] & 0x0F) << 8) | p[3] for p in packets]
        # In order, none lost: consecutive within a frame, wrapping from 159 to 0.
        assert all((b - a) % 160 == 1 for a, b in itertools.pairwise(seq))
        with open_camera(line["camera"]) as cam:
            frames = [cam.read() for _ in range(3)]
            assert [f.image.shape for f in frames] == [(576, 720)] * 3
            seqs = [f.seq for f in frames]
            assert seqs == sorted(seqs) and frames[-1].t_ns > frames[0].t_ns
            pol = Polarizer.open(line["polarizer"])
            try:
                pol.home()
                reached = pol.move_to(45.0)
            finally:
                pol.close()
            assert reached == pytest.approx(45.0, abs=0.05)
            # The camera integrates the shaft's true angle: θ0 + 45° once the move is done.
            # Frames still queued from before the move are skipped by their host time, for as
            # long as a loaded machine takes to deliver a newer one.
            t_done = time.time_ns() + 100_000_000
            deadline = time.monotonic() + 20.0
            f = cam.read()
            while f.t_ns <= t_done and time.monotonic() < deadline:
                f = cam.read()
            assert f.t_ns > t_done, "no frame exposed after the move within 20 s"
            assert not f.meta["moving"]
            want = dev.zero_offset_deg + 45.0
            assert f.meta["angle_start_deg"] % 360 == pytest.approx(want % 360, abs=0.2)
    rx.close()


@pytest.mark.slow
def test_served_lidar_frames_decode_live_and_complete(shared_data):
    from drivers.ml30s import open_source

    cal = shared_data / "ml30s" / "ML30S_A1_Default.cal"
    dev = Devices.build("open-room", seed=5, cal=cal)
    from drivers.ml30s import parse_heartbeat

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    beats = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    beats.bind(("127.0.0.1", 0))
    beats.settimeout(3.0)
    with open_source(port, cal=cal, host="127.0.0.1") as src, \
            Bench(dev, lidar_dest=("127.0.0.1", port),
                  heartbeat_port=beats.getsockname()[1]) as bench:
        bench.start()
        frames = [f for f, _ in zip(src, range(3), strict=False)]
        hb = parse_heartbeat(beats.recv(2048))
    beats.close()
    # The heartbeat names the data port the packets go to, as the device's does.
    assert hb is not None and hb.model == "ML30S" and hb.data_port == port
    (cart,) = dev.truth["targets"]
    lo, hi = _target_box(cart)
    assert len(frames) == 3
    for fr in frames:
        assert fr.complete and fr.stats.received == 160 and fr.stats.out_of_order == 0
        # A closed room returns nearly every fire; the cart through the opening among them.
        assert fr.valid.sum() > 51_000
        assert np.all((fr.xyz[fr.valid] > lo) & (fr.xyz[fr.valid] < hi), axis=1).sum() > 300


@pytest.mark.slow
def test_sim_serve_command_prints_its_connection_line():
    proc = subprocess.run(
        [sys.executable, "-m", "app.cli", "sim", "serve", "--duration", "1.5", "--cal-port", "0"],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    line = json.loads(proc.stdout.splitlines()[0])
    assert set(line) == {"polarizer", "lidar", "camera"}
    assert line["camera"].startswith("tcp://127.0.0.1:")
    assert set(line["lidar"]) == {"host", "port", "tcp_port"}


@pytest.mark.slow
def test_sim_never_imports_fusion_or_app():
    for path in (REPO / "sim").glob("*.py"):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            for name in names:
                assert name.split(".")[0] not in ("fusion", "app"), f"{path.name} imports {name}"


@pytest.mark.slow
def test_captured_angles_map_through_the_truths_zero_and_handedness(tmp_path, shared_data):
    # physics.md §6.2 check 5: Stokes computed from the four captured images with their
    # NOMINAL angles read the scene's AoP turned by −θ0 (handedness +1), the offset that
    # truth.json records. Seed 3 draws θ0 = −1.66°, so a wrong sign would be off by 3.3°.
    out = tmp_path / "oblique"
    render_session(out, scene="glass-cart-oblique", seed=3, lux=1.0, frames_per_angle=4,
                   cal=shared_data / "ml30s" / "ML30S_A1_Default.cal")
    s = open_session(out)
    truth = s.read_json("truth.json")
    imgs = {a: s.read_image(f"capture/I{a:03d}.tiff").astype(np.float64) for a in (0, 45, 90, 135)}
    S1, S2 = imgs[0] - imgs[90], imgs[45] - imgs[135]
    arrays = s.read_npz("truth.npz")
    pane = arrays["object_id"] == truth["object_names"].index("pane")
    polarized = pane & (arrays["dop"] > 0.01)
    assert polarized.sum() > 5000
    measured = np.exp(1j * np.arctan2(S2, S1)[polarized])  # e^{2i·AoP}
    ideal = np.exp(2j * np.radians(arrays["aop_deg"][polarized]))
    turn_deg = np.degrees(np.angle(np.mean(measured / ideal)) / 2)
    pol = truth["polarization"]
    assert pol["handedness"] == 1
    offsets = [pol["true_axis_deg"][k] - float(k) for k in ("0", "45", "90", "135")]
    assert np.mean(offsets) == pytest.approx(pol["zero_offset_deg"], abs=0.1)
    # Region-averaged AoP at DoP ≈ 0.02 and S0 ≈ 220 DN over 4 frames: noise ≈ 0.1°.
    assert turn_deg == pytest.approx(-np.mean(offsets), abs=0.3)


@pytest.mark.slow
def test_a_render_that_dies_midway_leaves_its_streams_listed_and_readable(tmp_path, monkeypatch,
                                                                          shared_data):
    # A crash mid-capture must leave the session readable with everything received so far;
    # the pcap was once listed in the manifest only after the last packet.
    import sim.virtual as bench

    real_encode = bench.encode_frame
    calls = []

    def encode_then_die(*args, **kwargs):
        if len(calls) == 3:
            raise RuntimeError("unplugged")
        calls.append(1)
        return real_encode(*args, **kwargs)

    monkeypatch.setattr(bench, "encode_frame", encode_then_die)
    out = tmp_path / "crashed"
    with pytest.raises(RuntimeError, match="unplugged"):
        render_session(out, scene="open-room", seed=1, frames_per_angle=1,
                       cal=shared_data / "ml30s" / "ML30S_A1_Default.cal")
    s = open_session(out)
    assert {"streams/lidar.pcap", "streams/polarizer.jsonl",
            "streams/camera/index.csv"} <= set(s.files)
    assert len(_lidar_frames(out)) == 3  # every frame written before the crash
    rows = s.camera_index()
    assert rows and all(s.path(f"streams/camera/{r['file']}").is_file() for r in rows)


@pytest.mark.slow
def test_rendered_pcap_decodes_to_the_simulated_ranges_to_the_quantum(glass_session,
                                                                        shared_data):
    # The Done-when item on the sim's own frames (the wire tests use random words): the same
    # seed redraws the LiDAR frames the render encoded; the project's decoder must give back
    # each slot's simulated range on the 1.5 mm quantum (exact but for float32 rounding, below
    # 4 µm at the 40 m cap), its reflectivity and its flags, in every frame of the session.
    out, summary = glass_session
    dev = Devices.build("glass-cart", seed=11, cal=shared_data / "ml30s" / "ML30S_A1_Default.cal")
    frames = _lidar_frames(out)
    assert len(frames) == summary["lidar_frames"]
    for fr in frames:
        shot = dev.lidar.frame()
        assert fr.complete
        np.testing.assert_array_equal(fr.valid, shot.raw19 > 0)
        np.testing.assert_allclose(fr.distance, shot.distance_m, rtol=0, atol=1e-5)
        np.testing.assert_array_equal(fr.reflectivity, shot.reflectivity)
        np.testing.assert_array_equal(fr.flags, shot.flags13)


def test_out_of_range_seeds_are_usage_errors_naming_the_argument(tmp_path, capsys):
    # A negative seed once failed with numpy's bare "expected non-negative integer", and one
    # beyond 64 bits with a traceback from the texture hash.
    for bad in ("-1", str(2**70)):
        with pytest.raises(SystemExit) as exc:
            main(["sim", "render", "--out", str(tmp_path / "s"), "--seed", bad])
        assert exc.value.code == 2
        assert f"argument --seed: must be in 0..{2**32 - 1}" in capsys.readouterr().err
    with pytest.raises(ValueError, match="seed: must be an integer"):
        Devices.build("glass-cart", seed=-1)
    assert not (tmp_path / "s").exists()
