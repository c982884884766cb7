"""``polarfuse sim serve|controller|render|replay``: the simulated bench from the command line.

serve      runs the controller (pty), the LiDAR (UDP to a loopback port, the device's pacing, its
           angle table on TCP) and the camera (local TCP frame stream) in real time, prints one
           JSON line ``{"polarizer": PTY, "lidar": {"host", "port", "tcp_port"}, "camera": URL}``
           and runs until interrupted (or for ``--duration`` seconds). Each device can be
           unplugged and plugged back by a JSON line on stdin (``sim.serve``).
controller serves the simulated polarizer controller alone on a pty.
render     writes a session folder directly, in virtual time: streams, per-angle images, the
           cloud, truth.json and truth.npz.
replay     puts a recorded session's streams back on their wires, as serve does (``sim.replay``).

One ``register_*`` and one ``cmd_*`` function per verb.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import signal
import socket
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from app.common import emit, group, number_arg, to_json

log = logging.getLogger(__name__)

SCENES_HELP = "glass-cart (default), glass-cart-oblique, open-room, calib-board, or a .json file"
CONTROL_HELP = """\
control: one JSON line per request on stdin, one JSON line per answer on stdout:
  {"cmd": "stop", "device": "camera"}     unplug camera, lidar or polarizer
  {"cmd": "start", "device": "camera"}    plug it back in (same port, link or URL)
  {"cmd": "reset", "device": "polarizer"} restart the MCU (its link drops for 0.2 s)
  {"cmd": "status"}                       the devices' states and endpoints"""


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
_port = number_arg(int, lo=0, hi=65535)


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    verbs = group(sub, "sim", help="the simulated bench: devices on their wires, sessions",
                  common=common)
    register_render(verbs, common)
    register_serve(verbs, common)
    register_controller(verbs, common)
    register_replay(verbs, common)


# -- sim render ---------------------------------------------------------------------------------
def register_render(verbs: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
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


def cmd_render(args: argparse.Namespace) -> int:
    from app.simrender import cmd_render as render

    return render(args)


# -- sim serve ----------------------------------------------------------------------------------
def register_serve(verbs: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    s = verbs.add_parser("serve", parents=[common], help="run the devices on their wires",
                         description="Run the simulated devices in real time on their wires.",
                         epilog=CONTROL_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    s.add_argument("--scene", type=_scene_arg, default="glass-cart", help=SCENES_HELP)
    s.add_argument("--seed", type=_seed, default=0, help="seed of the scene and every device")
    s.add_argument("--lux", type=_positive_float, default=None, help="scene illuminance, lx")
    s.add_argument("--lidar-port", type=_port, default=0,
                   help="UDP port on 127.0.0.1 the LiDAR sends to (default: a free one)")
    s.add_argument("--camera-port", type=_port, default=0,
                   help="TCP port of the camera frame stream (default: a free one)")
    s.add_argument("--cal-port", type=_port, default=0,
                   help="TCP port on 127.0.0.1 serving the LiDAR's angle table as the device's "
                   "control port does; 3000 is the device's (default: a free one, printed as "
                   "lidar.tcp_port, so benches side by side never collide)")
    s.add_argument("--link", default=None, help="stable symlink for the controller's pty")
    s.add_argument("--duration", type=_positive_float, default=None,
                   help="stop after this many seconds (default: run until interrupted)")
    s.add_argument("--cal", default=None, help="ML30S .cal table (default: the shared A1 table)")
    s.set_defaults(func=cmd_serve)
    _register_truth_verbs(verbs, common)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _stop_on_signals() -> threading.Event:
    """An event SIGTERM and SIGINT set (when called from the main thread)."""
    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda _s, _f: stop.set())
    return stop


def _write_line(payload: dict[str, Any], lock: threading.Lock) -> None:
    with lock:
        sys.stdout.write(to_json(payload, indent=None) + "\n")
        sys.stdout.flush()


def _serve_control(handle: Callable[[dict[str, Any]], dict[str, Any]],
                   lock: threading.Lock) -> None:
    """Answer JSON-line requests from stdin until it ends (a daemon thread's body)."""
    try:
        for line in sys.stdin:
            if not line.strip():
                continue
            try:
                request = json.loads(line)
            except json.JSONDecodeError as exc:
                _write_line({"ok": False, "error": f"control line: not JSON ({exc.msg})"}, lock)
                continue
            _write_line(handle(request), lock)
    except (OSError, ValueError) as exc:
        log.debug("control channel closed: %s", exc)


def cmd_serve(args: argparse.Namespace) -> int:
    from sim.wires import check_wires

    check_wires(camera_port=args.camera_port, cal_port=args.cal_port, pty_link=args.link)
    from sim.bench import Devices
    from sim.serve import Bench

    dev = Devices.build(args.scene, seed=args.seed, lux=args.lux, cal=args.cal)
    port = args.lidar_port or _free_udp_port()
    stop = _stop_on_signals()
    # Run in the background of a terminal, reading stdin would stop the whole process (SIGTTIN);
    # ignored, the read fails instead and only the control channel ends.
    with contextlib.suppress(ValueError):  # settable from the main thread only
        signal.signal(signal.SIGTTIN, signal.SIG_IGN)
    out_lock = threading.Lock()
    with Bench(dev, lidar_dest=("127.0.0.1", port), camera_port=args.camera_port,
               pty_link=args.link, cal_port=args.cal_port, cal=args.cal) as bench:
        # The app reads this one line to connect, whatever --json says.
        _write_line(bench.start(), out_lock)
        threading.Thread(target=_serve_control, args=(bench.control, out_lock),
                         name="sim control", daemon=True).start()
        stop.wait(args.duration)
        stats = bench.stats()
    log.info("sim serve stopped: %s", stats)
    if args.json:
        _write_line({"stopped": stats}, out_lock)
    return 0


# -- sim controller -----------------------------------------------------------------------------
def register_controller(verbs: argparse._SubParsersAction,
                        common: argparse.ArgumentParser) -> None:
    p = verbs.add_parser(
        "controller", help="serve a simulated polarizer controller on a pty", parents=[common],
        description="Serve the simulated polarizer controller alone on a pty. SIGUSR1 unplugs "
        "it for 0.2 s, SIGUSR2 resets the MCU; SIGTERM or SIGINT stops it.")
    p.add_argument("--zero-offset", type=float, default=0.0, metavar="DEG",
                   help="film axis relative to the home index, degrees (default 0)")
    p.add_argument("--handedness", type=int, choices=[1, -1], default=1,
                   help="which way the film turns for a positive step (default +1)")
    p.add_argument("--link", default=None, metavar="PATH",
                   help="a stable symlink to the pty, surviving unplug and reset")
    p.add_argument("--seed", type=int, default=0, help="chip UID and rest position (default 0)")
    p.add_argument("--rest-deg", type=float, default=None, metavar="DEG",
                   help="where the shaft rests at power-on, degrees from the index "
                   "(default: drawn from --seed)")
    p.set_defaults(func=cmd_controller)


def cmd_controller(args: argparse.Namespace) -> int:
    """Serve until SIGTERM or SIGINT; SIGUSR1 unplugs (0.2 s), SIGUSR2 resets the MCU."""
    from drivers.polarizer_protocol import DEG_PER_USTEP
    from sim.controller import PtyController, VirtualController

    rest = None if args.rest_deg is None else round(args.rest_deg / DEG_PER_USTEP)
    vc = VirtualController(
        zero_offset_deg=args.zero_offset, handedness=args.handedness, seed=args.seed,
        rest_usteps=rest,
    )
    server = PtyController(vc, args.link)
    done = threading.Event()
    actions = {
        signal.SIGTERM: done.set,
        signal.SIGINT: done.set,
        signal.SIGUSR1: server.unplug,
        signal.SIGUSR2: server.reset,
    }
    pending: list[signal.Signals] = []

    def on_signal(signum: int, _frame: object) -> None:
        pending.append(signal.Signals(signum))
        done.set()

    for sig in actions:
        signal.signal(sig, on_signal)
    try:
        path = server.start()
        # The contract is one JSON line whatever --json says: scripts read the port from it.
        sys.stdout.write(to_json({"port": path}, indent=None) + "\n")
        sys.stdout.flush()
        while True:
            done.wait()
            done.clear()
            while pending:
                sig = pending.pop(0)
                if sig in (signal.SIGTERM, signal.SIGINT):
                    return 0
                actions[sig]()
    finally:
        server.stop()
        vc.close()


# -- sim replay ---------------------------------------------------------------------------------
def register_replay(verbs: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = verbs.add_parser(
        "replay", parents=[common], help="serve a recorded session's streams on their wires",
        description="Put a recorded session back on its wires as `sim serve` does: the pcap "
        "to UDP with its pacing, the camera frames on the frame stream, the polarizer on a pty "
        "answering from the recorded byte log. Prints the same connection line as serve, runs "
        "until the recording ends (or is interrupted).")
    p.add_argument("session", metavar="SESSION", help="the session folder to replay")
    p.add_argument("--speed", type=_positive_float, default=1.0,
                   help="playback speed, × real time (default 1)")
    p.add_argument("--lidar-port", type=_port, default=0,
                   help="UDP port on 127.0.0.1 the packets go to (default: a free one)")
    p.add_argument("--camera-port", type=_port, default=0,
                   help="TCP port of the camera frame stream (default: a free one)")
    p.add_argument("--link", default=None, help="stable symlink for the polarizer's pty")
    p.add_argument("--start-delay", type=number_arg(float, lo=0), default=1.0, metavar="S",
                   help="seconds between the connection line and the recording's first event, "
                   "for clients to connect (default 1)")
    p.set_defaults(func=cmd_replay)


def cmd_replay(args: argparse.Namespace) -> int:
    from sim.replay import Replay

    stop = _stop_on_signals()
    port = args.lidar_port or _free_udp_port()
    out_lock = threading.Lock()
    with contextlib.suppress(ValueError):  # as serve: no SIGTTIN stop in a terminal's background
        signal.signal(signal.SIGTTIN, signal.SIG_IGN)
    with Replay(args.session, speed=args.speed, lidar_dest=("127.0.0.1", port),
                camera_port=args.camera_port, pty_link=args.link,
                start_delay_s=args.start_delay) as rep:
        _write_line(rep.start(), out_lock)
        threading.Thread(target=_serve_control, args=(rep.control, out_lock),
                         name="replay control", daemon=True).start()
        while not stop.wait(0.1) and not rep.wait(0):
            pass
        stats = rep.stats()
    log.info("sim replay stopped: %s", stats)
    if args.json:
        _write_line({"stopped": stats}, out_lock)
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
    from sim.score import TRUTH_MARK, score, score_models, truth_panel_html

    session = Path(args.session)
    fdir = Path(args.fusion_dir) if args.fusion_dir else session / "fusion"
    truth = _read_doc(session / "truth.json")
    result = score(truth, _read_doc(fdir / "glass.json"), _read_doc(fdir / "target.json"))
    if (fdir / "metrics.json").is_file():  # each depth model's answer, side by side
        doc = _read_doc(fdir / "metrics.json")
        models = doc.get("depth_models") if isinstance(doc, dict) else None
        if models is not None:
            result["depth_models"] = score_models(truth, models)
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
    for m, t in result.get("depth_models", {}).items():
        if t is not None and "range_error_m" in t:
            lines.append(f"  depth model {m}: range {t['range_m']:.3f} m, error "
                         f"{t['range_error_pct']:+.2f} %, σ {t['sigma_pct']:.2f} %")
    emit(args, result, text="\n".join(lines))
    return 0
