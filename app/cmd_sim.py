"""``polarfuse sim serve`` and ``polarfuse sim render``: the simulated bench from the command line.

serve  runs the controller (pty), the LiDAR (UDP to a loopback port, the device's pacing) and the
       camera (local TCP frame stream) in real time, prints one JSON line
       ``{"polarizer": PTY, "lidar": {"host", "port"}, "camera": URL}`` and runs until interrupted
       (or for ``--duration`` seconds).
render writes a session folder directly, in virtual time: streams, per-angle images, the cloud,
       truth.json and truth.npz.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import socket
import sys
import threading
from pathlib import Path
from typing import Any

from app.common import emit, group, number_arg

log = logging.getLogger(__name__)

SCENES_HELP = "glass-cart (default), glass-cart-oblique, open-room, calib-board, or a .json file"


def _scene_arg(value: str) -> str:
    from sim.scene import SCENE_NAMES

    if value in SCENE_NAMES or value.endswith(".json"):
        return value
    raise argparse.ArgumentTypeError(
        f"unknown scene {value!r}; built-ins: {', '.join(SCENE_NAMES)} (or a .json file)")


SEED_MAX = 2**32 - 1
_positive_float = number_arg(float, lo=0, lo_open=True)
_seed = number_arg(int, lo=0, hi=SEED_MAX)
_positive_int = number_arg(int, lo=1)


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    verbs = group(sub, "sim", help="the simulated bench: devices on their wires, sessions",
                  common=common)
    p = verbs.add_parser("render", parents=[common], help="write a simulated session folder",
                         description="Write a simulated session folder (virtual time).")
    p.add_argument("--scene", type=_scene_arg, default="glass-cart", help=SCENES_HELP)
    p.add_argument("--out", required=True, help="session folder to create")
    p.add_argument("--seed", type=_seed, default=0, help="seed of the scene and every device")
    p.add_argument("--lux", type=_positive_float, default=None,
                   help="scene illuminance, lx (default: the scene's, 1e-3 for glass-cart)")
    p.add_argument("--frames-per-angle", type=_positive_int, default=4,
                   help="still frames averaged per polarizer angle (default 4)")
    p.add_argument("--pose", type=int, default=None, help="calibration-board pose (calib-board)")
    p.add_argument("--cal", default=None, help="ML30S .cal table (default: the shared A1 table)")
    p.add_argument("--overwrite", action="store_true", help="write into an existing session")
    p.set_defaults(func=cmd_render)

    s = verbs.add_parser("serve", parents=[common], help="run the devices on their wires",
                         description="Run the simulated devices in real time on their wires.")
    s.add_argument("--scene", type=_scene_arg, default="glass-cart", help=SCENES_HELP)
    s.add_argument("--seed", type=_seed, default=0, help="seed of the scene and every device")
    s.add_argument("--lux", type=_positive_float, default=None, help="scene illuminance, lx")
    s.add_argument("--lidar-port", type=int, default=0,
                   help="UDP port on 127.0.0.1 the LiDAR sends to (default: a free one)")
    s.add_argument("--camera-port", type=int, default=0,
                   help="TCP port of the camera frame stream (default: a free one)")
    s.add_argument("--link", default=None, help="stable symlink for the controller's pty")
    s.add_argument("--duration", type=_positive_float, default=None,
                   help="stop after this many seconds (default: run until interrupted)")
    s.add_argument("--cal", default=None, help="ML30S .cal table (default: the shared A1 table)")
    s.set_defaults(func=cmd_serve)
    _register_truth_verbs(verbs, common)


def cmd_render(args: argparse.Namespace) -> int:
    from sim.bench import render_session

    summary = render_session(
        args.out, scene=args.scene, seed=args.seed, lux=args.lux,
        frames_per_angle=args.frames_per_angle, pose=args.pose, cal=args.cal,
        overwrite=args.overwrite,
    )
    emit(args, summary, text=(
        f"{summary['session']}: {summary['scene']} at {summary['lux']:g} lx, "
        f"{summary['camera_frames']} camera frames, {summary['lidar_frames']} LiDAR frames, "
        f"{summary['wall_s']:.1f} s"))
    return 0


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def cmd_serve(args: argparse.Namespace) -> int:
    from sim.bench import Devices
    from sim.serve import Bench

    if not 0 <= args.lidar_port <= 65535:
        raise ValueError(f"--lidar-port: {args.lidar_port} is not a port number")
    dev = Devices.build(args.scene, seed=args.seed, lux=args.lux, cal=args.cal)
    port = args.lidar_port or _free_udp_port()
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        stop.set()

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)
    with Bench(dev, lidar_dest=("127.0.0.1", port), camera_port=args.camera_port,
               pty_link=args.link) as bench:
        line = bench.start()
        # The app reads this one line to connect, whatever --json says.
        sys.stdout.write(json.dumps(line) + "\n")
        sys.stdout.flush()
        stop.wait(args.duration)
        stats = bench.stats()
    log.info("sim serve stopped: %s", stats)
    if args.json:
        sys.stdout.write(json.dumps({"stopped": stats}) + "\n")
    return 0


# -- truth-calib and score: the simulator's truth, for the fusion's tests and the demo ---------
def _register_truth_verbs(verbs: argparse._SubParsersAction, common: argparse.ArgumentParser
                          ) -> None:
    tc = verbs.add_parser("truth-calib", parents=[common],
                          help="write a rendered session's true calibration as CALIB.json",
                          description="Write the true {K, dist, R, t, size} of a rendered "
                                      "session (the simulator's truth, not a measurement).")
    tc.add_argument("session", help="a rendered session folder (with truth.json)")
    tc.add_argument("--out", required=True, help="CALIB.json to write")
    tc.add_argument("--overwrite", action="store_true", help="replace an existing file")
    tc.set_defaults(func=cmd_truth_calib)
    sc = verbs.add_parser("score", parents=[common],
                          help="score a fusion's glass.json/target.json against the truth",
                          description="Errors of a fusion against the session's truth, into "
                                      "FUSION_DIR/score.json and the report's truth panel.")
    sc.add_argument("session", help="a rendered session folder (with truth.json)")
    sc.add_argument("fusion_dir", nargs="?", default=None,
                    help="the fusion's folder (default: SESSION/fusion)")
    sc.set_defaults(func=cmd_score)


def _read_doc(path: Path) -> Any:
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not JSON ({exc})") from None


def cmd_truth_calib(args: argparse.Namespace) -> int:
    from app.common import to_json
    from drivers.fileio import atomic_write_text, check_output
    from sim.score import truth_calibration

    out = check_output(args.out, overwrite=args.overwrite)
    doc = truth_calibration(_read_doc(Path(args.session) / "truth.json"))
    atomic_write_text(out, to_json(doc) + "\n")
    emit(args, {"calibration": str(out), **doc}, text=f"{out}: the true calibration of "
                                                      f"{args.session} (simulator's truth)")
    return 0


def cmd_score(args: argparse.Namespace) -> int:
    from app.common import to_json
    from drivers.fileio import atomic_write_text
    from sim.score import TRUTH_MARK, score, truth_panel_html

    session = Path(args.session)
    fdir = Path(args.fusion_dir) if args.fusion_dir else session / "fusion"
    result = score(_read_doc(session / "truth.json"), _read_doc(fdir / "glass.json"),
                   _read_doc(fdir / "target.json"))
    atomic_write_text(fdir / "score.json", to_json(result) + "\n")
    report = fdir / "report.html"
    if report.is_file():
        page = report.read_text(encoding="utf-8")
        if TRUTH_MARK in page:
            atomic_write_text(report, page.replace(TRUTH_MARK, truth_panel_html(result)))
    lines = [f"{fdir / 'score.json'}"]
    for t in result["targets"]:
        if "range_error_m" in t:
            lines.append(f"{t['name']}: range {t['range_m']:.3f} m, truth {t['true_range_m']:.3f}"
                         f" m, error {100 * t['range_error_m']:+.1f} cm "
                         f"({t['range_error_pct']:+.2f} %)")
        else:
            lines.append(f"{t['name']}: interval holds the truth "
                         f"({t['true_range_m']:.3f} m): {t['interval_contains_truth']}")
    emit(args, result, text="\n".join(lines))
    return 0
