"""``polarfuse capture``: one capture into a session folder: the real bench, the sim, a replay.

The devices come from the options, else the bench file (``app.benchcfg``): ``--polarizer PORT``
(else USB discovery), ``--camera URL``, ``--lidar SOURCE`` (a UDP port or ``udp://host:port``).
``--sim SCENE`` starts the live simulated bench (``polarfuse sim serve``) and ``--replay SESSION``
a replay of a recorded session (``polarfuse sim replay``), each as a child process that is
stopped at the end and dies with this one (a parent-death signal). The sequence itself is
``app.acquire``'s.

A progress bar goes to stderr on a terminal; at the end one summary line, or with ``--json`` one
JSON document with ``cycle_s`` (from the move to 0°, homing excluded, to the last frame kept).
Exit 0 done; 2 bad input (an existing session, a full disk); 3 a device failed and reconnecting
did not cure it (the message names it); 130 interrupted (the message says what was kept).
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import logging
import os
import selectors
import signal
import socket
import subprocess
import sys
import tempfile
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from app.acquire import (
    MAX_FRAMES_PER_ANGLE,
    BenchDevices,
    CameraTiming,
    CaptureController,
    CaptureError,
    CaptureEvent,
    CaptureSettings,
    Stopped,
)
from app.benchcfg import BenchConfig, load_bench_config
from app.cmd_sim import _scene_arg  # the one check of a scene name, as sim serve makes it
from app.common import EXIT_DEVICE, emit, number_arg, to_json
from drivers.errors import DriverError, LinkLost
from drivers.session import open_session

log = logging.getLogger(__name__)

EXIT_INTERRUPTED = 130
_CAMERA_QUEUE = 64  # frames held while the sequence is busy (2.5 s): stamped at the source,
# a frame read late is judged as when it came
_START_TIMEOUT_S = 120.0  # a child bench builds its scene before it prints its line
_frames = number_arg(int, lo=1, hi=MAX_FRAMES_PER_ANGLE)
_dark = number_arg(int, lo=0, hi=MAX_FRAMES_PER_ANGLE)
_seconds = number_arg(float, lo=0, hi=10)
_seed = number_arg(int, lo=0, hi=2**32 - 1)
_lux = number_arg(float, lo=0, hi=1e5, lo_open=True)


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("capture", parents=[common], help="capture a session at the bench",
                       description="Capture a session: the polarizer through 0/45/90/135 deg, "
                       "the still frames averaged per angle, the LiDAR recorded meanwhile.")
    p.add_argument("--out", required=True, help="session folder to create")
    p.add_argument("--overwrite", action="store_true", help="replace a session in --out")
    p.add_argument("--bench", default=None, help="bench file (default $POLARFUSE_BENCH or "
                   "~/.config/polarfuse/bench.toml)")
    p.add_argument("--polarizer", default=None, help="the controller's port (default: found by "
                   "its USB id)")
    p.add_argument("--camera", default=None, help="camera URL (/dev/videoN, tcp://HOST:PORT)")
    p.add_argument("--lidar", default=None, help="LiDAR data port or udp://HOST:PORT")
    p.add_argument("--cal", default=None, help="the LiDAR's .cal angle table")
    p.add_argument("--frames-per-angle", type=_frames, default=None,
                   help="still frames averaged per angle (default 8)")
    p.add_argument("--settle-s", type=_seconds, default=None,
                   help="frames exposed this long after a move ends are not kept (0.06)")
    p.add_argument("--dark", type=_dark, default=0, help="dark frames to take first (lens capped)")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--sim", default=None, metavar="SCENE", type=_scene_arg,
                     help="start the live simulated bench with this scene and capture it")
    src.add_argument("--replay", default=None, metavar="SESSION",
                     help="start a replay of a recorded session and capture it")
    p.add_argument("--seed", type=_seed, default=0, help="with --sim: the bench's seed")
    p.add_argument("--lux", type=_lux, default=None, help="with --sim: scene illuminance, lx")
    p.set_defaults(func=cmd_capture)


# ----------------------------------------------------------------------------------- children
def _die_with_parent() -> None:
    """In the child before exec: SIGTERM when the parent dies (even by kill -9)."""
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


class ChildBench:
    """A ``polarfuse sim serve|replay`` child: its connection line, and a clean stop."""

    def __init__(self, argv: list[str], *, what: str) -> None:
        self.what = what
        self._err = tempfile.TemporaryFile()  # noqa: SIM115 - read back if it fails to start
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "app.cli", *argv], stdout=subprocess.PIPE,
            stderr=self._err, stdin=subprocess.PIPE, preexec_fn=_die_with_parent,
            cwd=Path(__file__).resolve().parent.parent)
        self.line = self._first_line()

    def _first_line(self) -> dict[str, Any]:
        assert self.proc.stdout is not None
        sel = selectors.DefaultSelector()
        sel.register(self.proc.stdout, selectors.EVENT_READ)
        ready = sel.select(timeout=_START_TIMEOUT_S)
        sel.close()
        text = self.proc.stdout.readline().decode(errors="replace") if ready else ""
        try:
            line = json.loads(text)
            if isinstance(line, dict) and "polarizer" in line:
                return line
        except json.JSONDecodeError:
            pass
        self._err.seek(0)
        tail = self._err.read().decode(errors="replace").strip().splitlines()
        self.stop()
        raise LinkLost(f"{self.what}: did not start ({tail[-1] if tail else 'no output'})")

    def control(self, request: dict[str, Any]) -> None:
        """One request to the bench on its stdin (``sim serve``: unplug, replug, reset)."""
        assert self.proc.stdin is not None
        self.proc.stdin.write((json.dumps(request) + "\n").encode())
        self.proc.stdin.flush()

    def ask(self, request: dict[str, Any], key: str, *, timeout_s: float = 10.0) -> Any:
        """One request on stdin and ``key`` of its answer on stdout (lines before it, answers
        to ``control`` requests nobody read, are passed over)."""
        import time

        self.control(request)
        assert self.proc.stdout is not None
        deadline = time.monotonic() + timeout_s
        with selectors.DefaultSelector() as sel:
            sel.register(self.proc.stdout, selectors.EVENT_READ)
            while (left := deadline - time.monotonic()) > 0 and sel.select(timeout=left):
                raw = self.proc.stdout.readline()
                if not raw:
                    break
                with contextlib.suppress(json.JSONDecodeError):
                    answer = json.loads(raw)
                    if isinstance(answer, dict) and key in answer:
                        return answer[key]
        raise LinkLost(f"{self.what}: no answer to {request!r}")

    def stop(self) -> None:
        if self.proc.stdin is not None:
            with contextlib.suppress(OSError):
                self.proc.stdin.close()
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        self._err.close()


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# ----------------------------------------------------------------------------------- devices
def wire_bench(*, polarizer: str | None, camera: str | None, lidar: str | None,
               cal: Path | None, device_ip: str | None = None,
               info: dict[str, Any] | None = None) -> BenchDevices:
    """The devices on their wires (hardware, the live sim, a replay), on the system clock."""
    from drivers.camera import open_camera
    from drivers.clock import SYSTEM_CLOCK
    from drivers.ml30s import open_source
    from drivers.polarizer import discover
    from drivers.polarizer_link import SerialLink

    if camera is None:
        raise ValueError("--camera: no camera given (or [camera] url in the bench file)")
    port = polarizer or discover()
    lidar_open = None
    if lidar is not None:
        if cal is None:
            raise ValueError("--cal: the LiDAR's angle table is needed (or [lidar] cal in the "
                             "bench file)")
        src = lidar

        def lidar_open(record: Path, table: Any) -> Any:
            return open_source(src, cal=table, record=record, device_ip=device_ip)

    return BenchDevices(
        clock=SYSTEM_CLOCK, polarizer_link=lambda: SerialLink(port),
        camera=lambda: open_camera(camera, max_frames=_CAMERA_QUEUE), lidar=lidar_open,
        lidar_cal=cal.read_bytes() if (cal is not None and lidar is not None) else None,
        info={"polarizer": {"port": port}, "camera": {"url": camera},
              "lidar": {"source": lidar}, **(info or {})})


def _check_replayable(replay: Path) -> None:
    """Refuse a recording whose capture did not end: its replay runs out of frames before a
    capture of it can finish, which would read as a device failure."""
    manifest = open_session(replay).manifest
    if manifest.get("complete", True) is True:
        return
    cut = manifest.get("interrupted") or {}
    parts = (cut.get("why"), cut.get("during") and f"during {cut['during']}")
    # No record of an interruption: the process died (kill -9, power) in that state.
    how = " ".join(str(p) for p in parts if p) or \
        f"it stopped while {manifest.get('status') or 'not finished'}"
    raise ValueError(f"--replay: {replay}: its capture is incomplete ({how}), so a capture of "
                     f"its replay cannot finish; `polarfuse sim replay {replay}` streams what it "
                     "holds")


@contextlib.contextmanager
def open_bench(args: argparse.Namespace, cfg: BenchConfig) -> Iterator[BenchDevices]:
    """The devices the options name; a ``--sim`` or ``--replay`` child lives inside the block."""
    cal = Path(args.cal) if args.cal else cfg.lidar.cal
    if args.sim is None and args.replay is None:
        yield wire_bench(polarizer=args.polarizer or cfg.polarizer.port,
                         camera=args.camera or cfg.camera.url,
                         lidar=args.lidar or cfg.lidar.source, cal=cal,
                         device_ip=cfg.lidar.device_ip)
        return
    port = _free_udp_port()
    stack = contextlib.ExitStack()
    if args.sim is not None:
        from sim.bench import default_cal_path

        if args.sim.endswith(".json") and not Path(args.sim).is_file():
            raise ValueError(f"--sim: {args.sim}: no such scene file")

        # A stable name for the controller's pty: a replugged device comes back behind it.
        link_dir = tempfile.TemporaryDirectory(prefix="polarfuse-bench-")
        stack.callback(link_dir.cleanup)
        argv = ["sim", "serve", "--scene", args.sim, "--seed", str(args.seed),
                "--lidar-port", str(port), "--link", str(Path(link_dir.name) / "polarizer")]
        if args.lux is not None:
            argv += ["--lux", repr(args.lux)]
        if cal is not None:
            argv += ["--cal", str(cal)]
        child = ChildBench(argv, what=f"sim serve --scene {args.sim}")
        cal = cal or default_cal_path()
        info = {"bench": {"sim": args.sim, "seed": args.seed}}
    else:
        replay = Path(args.replay)
        if not (replay / "session.json").is_file():
            raise ValueError(f"--replay: {replay}: not a session folder")
        _check_replayable(replay)
        child = ChildBench(["sim", "replay", str(replay), "--lidar-port", str(port)],
                           what=f"sim replay {replay}")
        cal = replay / "streams" / "lidar.cal"
        info = {"bench": {"replay": str(replay)}}
    try:
        line = child.line
        devices = wire_bench(polarizer=line["polarizer"], camera=line["camera"],
                             lidar=f"udp://127.0.0.1:{port}", cal=cal, info=info)
        devices.control = child.control
        if args.replay is not None:  # the recording's clock mappings, on the replay's timeline
            devices.polarizer_clock = lambda: list(child.ask({"cmd": "clock"},
                                                             "polarizer_clock"))
        yield devices
    finally:
        child.stop()
        stack.close()


def settings_from(args: argparse.Namespace, cfg: BenchConfig) -> CaptureSettings:
    cam = cfg.camera
    timing = CameraTiming(exposure_s=cam.exposure_s, latency_s=cam.latency_s,
                          field_order=cam.field_order)
    n = args.frames_per_angle or cfg.capture.frames_per_angle
    settle = cfg.capture.settle_s if args.settle_s is None else args.settle_s
    return CaptureSettings(frames_per_angle=n, settle_s=settle, dark_frames=args.dark,
                           timing=timing)


# ----------------------------------------------------------------------------------- running
def check_session_out(out: str | os.PathLike[str], *, overwrite: bool) -> Path:
    """Refuse an output folder that holds a session (complete or not) unless ``overwrite``."""
    from drivers.session import open_session

    p = Path(out)
    if p.exists() and not p.is_dir():
        raise ValueError(f"{p}: not a folder")
    if (p / "session.json").exists() and not overwrite:
        try:
            m = open_session(p).manifest
        except (ValueError, FileNotFoundError):
            raise ValueError(f"{p}: holds an unreadable session.json; remove it or pass "
                             "--overwrite") from None
        if m.get("complete") is False:
            during = (m.get("interrupted") or {}).get("during", "?")
            raise ValueError(f"{p}: holds an incomplete session (stopped during {during}); "
                             "pass --overwrite to replace it")
        raise ValueError(f"{p}: a session already exists here (pass --overwrite to replace it)")
    return p


class ProgressBar:
    """Frames kept of all wanted, the angle, and what just happened, on one stderr line."""

    def __init__(self, stream: Any = None) -> None:
        self.stream = stream or sys.stderr
        self.width = 30

    def __call__(self, ev: CaptureEvent) -> None:
        if ev.kind in ("lidar_frame",):
            return
        done = round(ev.progress * self.width)
        angle = "" if ev.angle_deg is None else f"{ev.angle_deg:5.1f} deg"
        what = ev.verdict if ev.kind == "frame" else ev.kind
        self.stream.write(f"\r[{'#' * done}{'.' * (self.width - done)}] "
                          f"{ev.progress * 100:5.1f}%  {angle}  {what or '':<14}")
        if ev.kind in ("done", "failed", "aborted"):
            self.stream.write("\n")
        self.stream.flush()


def _interrupted_text(ctl: CaptureController) -> str:
    kept = ", ".join(f"{k} deg" for k in ctl.kept) or "no angle"
    return (f"interrupted during {ctl.in_progress}; kept in {ctl.out}: {kept} averaged, "
            f"{ctl.counts['camera_frames']} camera frames, every stream closed "
            f"(`polarfuse session verify` calls it incomplete; --overwrite replaces it)")


def run_controller(args: argparse.Namespace, ctl: CaptureController,
                   describe: Callable[[dict[str, Any]], tuple[dict[str, Any], str]]) -> int:
    """Run ``ctl`` with a progress bar, SIGTERM as a stop, and the exit codes of the module."""
    listeners: list[Callable[[CaptureEvent], None]] = []
    if ctl.on_event is not None:
        listeners.append(ctl.on_event)
    if sys.stderr.isatty():
        listeners.append(ProgressBar())

    def fan_out(ev: CaptureEvent) -> None:
        for f in listeners:
            f(ev)

    ctl.on_event = fan_out
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, lambda *_: ctl.stop())
    try:
        summary = ctl.run()
    except (KeyboardInterrupt, Stopped):
        text = _interrupted_text(ctl)
        print(f"polarfuse: {text}", file=sys.stderr)
        if getattr(args, "json", False):
            sys.stdout.write(to_json({"error": text, "interrupted": True,
                                      "session": str(ctl.out)}) + "\n")
        return EXIT_INTERRUPTED
    except CaptureError as exc:
        print(f"polarfuse: device error: {exc} (the session is kept, incomplete)",
              file=sys.stderr)
        if getattr(args, "json", False):
            sys.stdout.write(to_json({"error": str(exc), "device": exc.device}) + "\n")
        return EXIT_DEVICE
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    payload, text = describe(summary)
    emit(args, payload, text=text)
    return 0


def _describe(summary: dict[str, Any]) -> tuple[dict[str, Any], str]:
    kept = sum(len(v) for v in summary["frames_kept"].values())
    return summary, (f"{summary['session']}: {len(summary['frames_kept'])} angles, {kept} frames "
                     f"kept of {summary['camera_frames']}, {summary['camera_gaps']} gaps, "
                     f"{summary['lidar_frames_kept']} LiDAR frames, "
                     f"cycle {summary['cycle_s']:.3f} s")


def cmd_capture(args: argparse.Namespace) -> int:
    cfg = load_bench_config(args.bench)
    settings = settings_from(args, cfg)
    out = check_session_out(args.out, overwrite=args.overwrite)
    try:
        with open_bench(args, cfg) as devices:
            if settings.dark_frames and args.sim is None and args.replay is None:
                devices.light = _ask_operator
            ctl = CaptureController(
                out, devices, settings=settings, overwrite=args.overwrite,
                extra_manifest={"bench_file": cfg.as_dict(),
                                "zero_offset_deg": cfg.polarizer.zero_offset_deg},
                black_level_dn=cfg.camera.black_level_dn)
            return run_controller(args, ctl, _describe)
    except DriverError as exc:
        if isinstance(exc, CaptureError):
            raise
        raise CaptureError("bench", str(exc)) from exc


def _ask_operator(light_on: bool) -> None:
    """The real bench's "light switch": ask the operator to cap or uncap the lens."""
    if not sys.stdin.isatty():
        raise ValueError("--dark: cap the lens by hand; needs a terminal to ask when")
    prompt = "uncap the lens, then press Enter" if light_on else "cap the lens, then press Enter"
    input(f"polarfuse: {prompt} ")
