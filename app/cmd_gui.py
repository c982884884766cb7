"""``polarfuse gui``: the desktop app, on the simulated bench unless devices are given.

    polarfuse gui                                   # the sim bench (glass-cart) as a child
    polarfuse gui --sim SCENE [--seed N]            # another scene
    polarfuse gui --replay SESSION                  # a recorded session (polarfuse sim replay)
    polarfuse gui --polarizer PORT --camera URL --lidar SOURCE   # hardware (any subset)

Devices not given on the command line come from the bench file (``--bench FILE``, else
``$POLARFUSE_BENCH``, else ``~/.config/polarfuse/bench.toml``: ``app.benchcfg``), as
``polarfuse capture`` takes them; with no device given and none in the file, the sim bench runs.
The file's ``[lidar] cal`` is the angle table and its ``[calibration]`` K and CALIB the pages'
defaults. ``--sim`` and ``--replay`` use none of its devices.

The sim bench is ``polarfuse sim serve`` in a child process, stopped when the window closes.
Without a display (``$DISPLAY`` and ``$WAYLAND_DISPLAY`` unset, no ``QT_QPA_PLATFORM``) the
command says so and exits 2.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from app.benchcfg import BenchConfig, load_bench_config
from app.cmd_sim import _scene_arg  # the one check of a scene name, as sim serve makes it
from app.common import EXIT_USAGE, number_arg

log = logging.getLogger(__name__)


def has_display(env: dict[str, str] | None = None) -> bool:
    """Whether Qt has somewhere to draw: X11, Wayland, or a platform chosen explicitly."""
    e = os.environ if env is None else env
    return bool(e.get("DISPLAY") or e.get("WAYLAND_DISPLAY") or e.get("QT_QPA_PLATFORM"))


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("gui", parents=[common], help="the desktop app (simulated bench by default)",
                       description="The desktop app. With no device given it starts the "
                       "simulated bench (polarfuse sim serve) as a child process.")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--sim", metavar="SCENE", default=None, type=_scene_arg,
                     help="run the simulated bench with this scene (default glass-cart)")
    src.add_argument("--replay", metavar="SESSION", default=None,
                     help="open a recorded session and replay its LiDAR stream")
    p.add_argument("--seed", type=number_arg(int, lo=0, hi=2**32 - 1), default=0,
                   help="seed of the simulated bench")
    p.add_argument("--polarizer", metavar="PORT", help="the polarizer controller's serial port")
    p.add_argument("--camera", metavar="URL", help="the camera (tcp://HOST:PORT)")
    p.add_argument("--lidar", metavar="SOURCE",
                   help="the LiDAR: a UDP port, udp://HOST:PORT, or a .pcap")
    p.add_argument("--bench", default=None, metavar="FILE",
                   help="bench file for the devices not given (default $POLARFUSE_BENCH or "
                   "~/.config/polarfuse/bench.toml)")
    p.add_argument("--cal", default=None,
                   help="the LiDAR's .cal angle table (default: the shared ML30S-A1 table)")
    p.add_argument("--sessions", default=None, help="folder the Sessions page lists")
    p.add_argument("--quit-after", type=number_arg(float, lo=0, lo_open=True), default=None,
                   metavar="S", help="close the window after S seconds (demos, smoke tests)")
    p.set_defaults(func=cmd_gui)


def _endpoints(args: argparse.Namespace, cfg: BenchConfig) -> tuple[object, object]:
    """(Endpoints, SimBench or None) from the options, the bench file filling the devices not
    given; raises ValueError on a bad mix."""
    from app.gui.simbench import Endpoints, SimBench

    hardware = any((args.polarizer, args.camera, args.lidar))
    if hardware and (args.sim or args.replay):
        raise ValueError("--sim/--replay cannot be combined with --polarizer/--camera/--lidar")
    if args.replay:  # the app starts the replay itself (app.gui.app.Gui.replay)
        session = Path(args.replay)
        if not (session / "session.json").is_file():
            raise FileNotFoundError(f"--replay: {session}: no session manifest (session.json)")
        return Endpoints(), None
    if not args.sim:
        given = Endpoints(polarizer=args.polarizer or cfg.polarizer.port,
                          camera=args.camera or cfg.camera.url,
                          lidar=args.lidar or cfg.lidar.source)
        if any((given.polarizer, given.camera, given.lidar)):
            filled = [n for n, mine in (("polarizer", args.polarizer), ("camera", args.camera),
                                        ("lidar", args.lidar)) if not mine and getattr(given, n)]
            if filled:
                log.info("%s from the bench file %s", ", ".join(filled), cfg.path)
            return given, None
    bench = SimBench(scene=args.sim or "glass-cart", seed=args.seed)
    return bench.start(), bench


def angle_table(args: argparse.Namespace, cfg: BenchConfig) -> str:
    """The LiDAR's .cal: --cal, else a replayed session's own, else the bench file's (not for
    the sim bench), else the shared ML30S-A1 table; FileNotFoundError naming a missing one."""
    from sim.bench import default_cal_path

    table = Path(args.replay or ".") / "streams" / "lidar.cal"
    if args.cal:
        cal = str(args.cal)
    elif args.replay and table.is_file():
        cal = str(table)
    elif cfg.lidar.cal is not None and not args.sim:
        cal = str(cfg.lidar.cal)
    else:
        cal = str(default_cal_path())
    if not Path(cal).is_file():
        raise FileNotFoundError(f"--cal: {cal}: no such angle table")
    return cal


def cmd_gui(args: argparse.Namespace) -> int:
    if not has_display():
        sys.stderr.write("polarfuse gui: no display ($DISPLAY and $WAYLAND_DISPLAY are unset); "
                         "run `make demo` for the headless demo\n")
        return EXIT_USAGE
    cfg = load_bench_config(args.bench)
    cal = angle_table(args, cfg)
    endpoints, bench = _endpoints(args, cfg)
    try:
        from app.gui.app import run

        return run(endpoints, cal=cal,  # type: ignore[arg-type]
                   sessions_dir=Path(args.sessions) if args.sessions else None,
                   replay=Path(args.replay) if args.replay else None,
                   connect=not args.replay,
                   calib=cfg.calibration.calib, k_json=cfg.calibration.K,
                   quit_after_s=args.quit_after)
    finally:
        if bench is not None:
            bench.stop()  # type: ignore[attr-defined]
