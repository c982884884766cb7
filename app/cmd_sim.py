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
from typing import Any

from app.common import group, number_arg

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


def cmd_render(args: argparse.Namespace) -> int:
    from app.simrender import cmd_render as render

    return render(args)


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
