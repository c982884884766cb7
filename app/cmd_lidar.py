"""``polarfuse lidar info|export|listen|discover|calibration``: the ML-30S from the command line.

Thin over ``drivers.ml30s``. ``info`` and ``export`` read a recording (pcap or pcapng); ``listen``
opens the data port and prints live counters; ``discover`` lists devices heard on the heartbeat
port; ``calibration`` reads a device's angle table over TCP into a ``.cal`` file.
"""

from __future__ import annotations

import argparse
import ipaddress
import logging
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from app.common import UsageError, emit, group, number_arg
from drivers.fileio import OutputError, check_output

log = logging.getLogger(__name__)

_port = number_arg(int, lo=0, hi=65535)


def _frame_range(text: str) -> slice:
    """``A:B`` (B exclusive), ``A:``, ``:B`` or ``A``: which frames, 0-based."""
    try:
        if ":" in text:
            a, b = text.split(":", 1)
            sel = slice(int(a) if a else 0, int(b) if b else None)
        else:
            sel = slice(int(text), int(text) + 1)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--frames {text!r}: expected A:B, A:, :B or A") from None
    if sel.start < 0 or (sel.stop is not None and sel.stop < 0):
        raise argparse.ArgumentTypeError(f"--frames {text!r}: frame numbers count from 0")
    return sel


def _ipv4(text: str) -> str:
    """An IPv4 dotted quad (``--device-ip``)."""
    try:
        return str(ipaddress.IPv4Address(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: not an IPv4 address") from None


def _check_out(path: str | None, flag: str, *, overwrite: bool) -> None:
    """Refuse, before any work, an output whose folder does not exist or that exists already
    (unless ``overwrite``), naming the option."""
    if path is None:
        return
    if not Path(path).parent.is_dir():
        raise UsageError(f"{flag} {path}: no such directory {Path(path).parent}")
    try:
        check_output(path, overwrite=overwrite)
    except OutputError as exc:
        raise UsageError(f"{flag} {exc}") from None


def _input(path: str, what: str, flag: str = "") -> Path:
    """An input file that exists and is not a folder, or a one-line refusal naming it."""
    p = Path(path)
    name = f"{flag} {path}" if flag else path
    if p.is_dir():
        raise UsageError(f"{name}: is a folder, not a {what}")
    if not p.exists():
        raise UsageError(f"{name}: no such {what}")
    return p


def _table(path: str | None, flag: str = "--cal") -> Any:
    """The angle table a ``--cal`` option names (None when not given)."""
    from drivers.ml30s import load_calibration

    if path is None:
        return None
    p = _input(path, ".cal angle table", flag)
    try:
        return load_calibration(p)
    except OSError as exc:
        raise UsageError(f"{flag} {path}: cannot read: {exc.strerror or exc}") from None


# Over 80 lines by design: one flat table of every lidar verb's options, read as the group's
# reference; split up, the options the verbs share (--port, --device-ip, --cal) would scatter.
def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    verbs = group(sub, "lidar", help="the ZVISION ML-30S LiDAR (UDP, pcap)", common=common)
    data_port = argparse.ArgumentParser(add_help=False)
    data_port.add_argument(
        "--port",
        type=_port,
        default=None,
        help="data port (default: 2368 live; in a recording, the port its point packets are on)",
    )
    data_port.add_argument(
        "--device-ip",
        type=_ipv4,
        default=None,
        metavar="IP",
        help="only packets from this device (default: any)",
    )
    parents = [common, data_port]

    p = verbs.add_parser(
        "info", help="frames and packet accounting of a recording", parents=parents
    )
    p.add_argument("file", metavar="FILE.pcap|SESSION",
                   help="a pcap or pcapng recording, or a session folder (its streams/lidar.pcap)")
    p.set_defaults(func=_info)

    p = verbs.add_parser(
        "export", help="points of a recording to .ply, .pcd or .npz, or one file per frame",
        parents=parents,
    )  # fmt: skip
    p.add_argument("file", metavar="FILE.pcap|SESSION",
                   help="a pcap or pcapng recording, or a session folder (its streams/lidar.pcap)")
    p.add_argument("--cal", default=None, metavar="FILE.cal",
                   help="the device's angle table (default for a session: its streams/lidar.cal)")
    p.add_argument("--per-frame", action="store_true",
                   help="OUT is a folder: one file per frame, named by frame id (000000.bin …)")
    p.add_argument("--format", choices=["bin", "ply", "pcd", "npz"], default="bin",
                   help="with --per-frame: bin (KITTI velodyne: float32 x y z reflectance), "
                   "ply, pcd or npz (default bin)")  # fmt: skip
    p.add_argument(
        "--frames",
        type=_frame_range,
        default=None,
        metavar="A:B",
        help="frames A to B-1, 0-based (default: all)",
    )
    p.add_argument("--out", required=True, metavar="OUT",
                   help="OUT.ply, OUT.pcd or OUT.npz; a folder with --per-frame")
    p.add_argument("--overwrite", action="store_true", help="replace an existing OUT")
    p.add_argument(
        "--plus-correction",
        action="store_true",
        help="apply the vendor SDK's ML30S+ far-range angle correction",
    )
    p.set_defaults(func=_export)

    p = verbs.add_parser("listen", help="receive live packets and print counters", parents=parents)
    p.add_argument("--host", default="", help="local address to bind (default: all)")
    p.add_argument("--group", default=None, help="multicast group to join")
    p.add_argument("--record", default=None, metavar="OUT.pcap", help="also record to a pcap")
    p.add_argument("--overwrite", action="store_true", help="replace an existing OUT.pcap")
    p.add_argument("--cal", default=None, metavar="FILE.cal", help="angle table (for XYZ)")
    p.add_argument(
        "--seconds",
        type=float,
        default=None,
        metavar="S",
        help="stop after S seconds (default: until Ctrl-C)",
    )
    p.set_defaults(func=_listen)

    p = verbs.add_parser("discover", help="devices heard on the heartbeat port", parents=[common])
    p.add_argument(
        "--seconds",
        type=float,
        default=2.5,
        metavar="S",
        help="how long to listen (default 2.5; devices beat about once a second)",
    )
    p.add_argument("--port", type=_port, default=55000, help="heartbeat port (default 55000)")
    p.set_defaults(func=_discover)

    p = verbs.add_parser("calibration", help="read a device's angle table over TCP",
                         parents=[common])  # fmt: skip
    p.add_argument("host", help="the device's address (e.g. 192.168.10.108)")
    p.add_argument("--tcp-port", type=_port, default=3000, help="control port (default 3000)")
    p.add_argument(
        "--model",
        choices=["ML30S", "ML30S+", "ML30S+ B1"],
        default="ML30S",
        help="which read protocol (default ML30S: A1/B1)",
    )
    p.add_argument("--out", required=True, metavar="OUT.cal", help="where to write the table")
    p.add_argument("--overwrite", action="store_true", help="replace an existing OUT.cal")
    p.add_argument("--timeout", type=float, default=5.0, metavar="S")
    p.set_defaults(func=_calibration)


def _info(args: argparse.Namespace) -> int:
    from drivers.ml30s import PcapSource

    layouts: dict[str, int] = {}
    frames = complete = 0
    path = _capture(args.file)
    with PcapSource(path, port=args.port, device_ip=args.device_ip, table_from_file=False) as src:
        for f in src:
            frames += 1
            complete += f.complete
            name = f.meta["layout"].name
            layouts[name] = layouts.get(name, 0) + 1
        asm = src.assembler
        serials = sorted({h.serial for h in src.heartbeats if h.serial})
    layout = asm.layout
    payload: dict[str, Any] = {
        "device": layout.model if layout else "",
        "frames": frames,
        "complete_frames": complete,
        "points_per_frame": layout.n_slots if layout else 0,
        "packets": asm.totals.as_dict(),
        "frames_lost": asm.frames_lost,
        "modes": layouts,
        "serials": serials,
    }
    pk = payload["packets"]
    text = (
        f"{args.file}: {payload['device'] or 'no ML-30S packets'}"
        + (f" ({', '.join(serials)})" if serials else "")
        + f"\nframes: {frames} ({complete} complete, {asm.frames_lost} lost whole), "
        + f"{payload['points_per_frame']} points each"
        + "\npackets: " + ", ".join(f"{k} {v}" for k, v in pk.items())
    )  # fmt: skip
    emit(args, payload, text)
    return 0


def _check_correction(args: argparse.Namespace, layout: Any) -> None:
    if args.plus_correction and not layout.model.startswith("ML30S+"):
        raise UsageError(
            f"--plus-correction: the ML30S+ far-range correction does not apply to {args.file}, "
            f"which holds {layout.name} packets"
        )


def _is_session(p: Path) -> bool:
    return p.is_dir() and (p / "session.json").is_file()


def _capture(file: str) -> Path:
    """The recording ``file`` names: a pcap, or a session folder's ``streams/lidar.pcap``."""
    if _is_session(Path(file)):
        return _input(str(Path(file) / "streams" / "lidar.pcap"), "LiDAR recording in the session")
    return _input(file, "capture file")


def _recording(args: argparse.Namespace) -> tuple[Path, Any]:
    """The recording and angle table ``export`` reads: a pcap and ``--cal``, or a session folder
    and its own table unless ``--cal`` names another."""
    p = Path(args.file)
    if _is_session(p):
        pcap = _capture(args.file)
        own = p / "streams" / "lidar.cal"
        if args.cal is None and not own.is_file():
            raise UsageError(
                f"{p}: the session holds no angle table (streams/lidar.cal); pass --cal"
            )
        return pcap, _table(args.cal or str(own))
    path = _capture(args.file)
    if args.cal is None:
        raise UsageError("--cal: the recording's angle table is needed (FILE.cal)")
    return path, _table(args.cal)


def _export(args: argparse.Namespace) -> int:
    from drivers.ml30s import PcapSource
    from drivers.ml30s.export import FORMATS, export_frames

    out = Path(args.out)
    if args.per_frame:
        _check_out_folder(out, overwrite=args.overwrite)
    elif out.suffix.lower() == ".bin":
        raise UsageError(f"--out {args.out}: a KITTI .bin holds one frame; add --per-frame")
    elif out.suffix.lower() not in FORMATS:
        raise UsageError(f"--out {args.out}: expected a .ply, .pcd or .npz file")
    else:
        _check_out(args.out, "--out", overwrite=args.overwrite)
    path, cal = _recording(args)
    sel: slice = args.frames or slice(0, None)
    with PcapSource(
        path, cal=cal, port=args.port, device_ip=args.device_ip,
        plus_correction=args.plus_correction,
    ) as src:  # fmt: skip
        # Keep only the frames asked for (per frame: write each as it comes): a long recording
        # does not fit in memory whole.
        chosen: list = []
        seen: int | None = 0
        points = 0
        for f in src:
            _check_correction(args, f.meta["layout"])
            if sel.stop is not None and f.frame_id >= sel.stop:
                seen = None  # stopped early: the total is not known
                break
            seen = f.frame_id + 1
            if f.frame_id < sel.start:
                continue
            if args.per_frame:
                points += _write_frame(f, out, args.format)
                f = _Written(f.frame_id)
            chosen.append(f)
        port = src.port
    if not chosen:
        if seen == 0:
            who = f" from {args.device_ip}" if args.device_ip else ""
            raise UsageError(f"{args.file}: no ML-30S frames on UDP port {port}{who}")
        has = "" if seen is None else f" (it has {seen})"
        raise UsageError(
            f"--frames {sel.start}:{'' if sel.stop is None else sel.stop} selects no frame "
            f"of {args.file}{has}"
        )
    n = points if args.per_frame else export_frames(chosen, out)
    payload = {"out": str(out), "frames": len(chosen), "points": n,
               "first_frame": chosen[0].frame_id, "last_frame": chosen[-1].frame_id}  # fmt: skip
    if args.per_frame:
        payload["format"] = args.format
    emit(args, payload, f"{out}: {n} points from {len(chosen)} frames")
    return 0


@dataclass(frozen=True)
class _Written:
    """A frame already written to its own file: only its id is kept."""

    frame_id: int


def _check_out_folder(out: Path, *, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: is a file; --per-frame writes a folder")
    if not out.parent.is_dir():
        raise UsageError(f"--out {out}: no such directory {out.parent}")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise UsageError(f"--out {out}: a folder with files in it (pass --overwrite to "
                         "replace its frames)")  # fmt: skip


def _write_frame(frame: Any, out: Path, fmt: str) -> int:
    from drivers.ml30s.export import frame_file_name, write_frame

    return write_frame(frame, out / frame_file_name(frame, f".{fmt}"))


def _read_until(src: Any, until_mono_s: float) -> None:
    """Take frames off ``src`` until the monotonic time ``until_mono_s``, then what is queued."""
    from drivers.errors import DeviceTimeout

    while True:
        try:
            src.read(timeout_s=max(0.0, until_mono_s - time.monotonic()))
        except DeviceTimeout:
            if time.monotonic() >= until_mono_s:
                return


def _listen(args: argparse.Namespace) -> int:
    from drivers.errors import DeviceTimeout
    from drivers.ml30s import UdpSource
    from drivers.ml30s.live import DATA_PORT

    cal = _table(args.cal)
    if args.seconds is not None and not args.seconds > 0:
        raise UsageError(f"--seconds {args.seconds}: must be > 0")
    _check_out(args.record, "--record", overwrite=args.overwrite)
    port = DATA_PORT if args.port is None else args.port
    t0 = time.monotonic()
    with UdpSource(
        port, cal=cal, host=args.host, group=args.group, device_ip=args.device_ip,
        record=args.record,
    ) as src:  # fmt: skip
        try:
            next_print = t0 + 1.0
            end = math.inf if args.seconds is None else t0 + args.seconds
            while time.monotonic() < end:
                # Take the frames as they come, so the bounded queue never fills and "frames
                # dropped" counts only frames this host could not keep up with.
                _read_until(src, min(next_print, end))
                if time.monotonic() >= next_print:
                    next_print += 1.0
                    if not args.json:
                        line = _counter_line(src.counters())
                        sys.stdout.write(f"{time.monotonic() - t0:6.1f} s  {line}\n")
                        sys.stdout.flush()
        except KeyboardInterrupt:
            pass
        # What the receiver queued, so the frame counts are final.
        _read_until(src, time.monotonic())
    # After the close, which delivers the frames still open: a recording's last frame is
    # counted as ``info`` counts it.
    counters = src.counters()
    if counters["datagrams"] == 0:
        raise DeviceTimeout(f"udp port {port}: no packets in {time.monotonic() - t0:.1f} s")
    counters["seconds"] = round(time.monotonic() - t0, 3)
    if args.record:
        counters["record"] = args.record
    text = f"total: {_counter_line(counters)}" + (
        f"\nrecorded to {args.record}" if args.record else ""
    )
    emit(args, counters, text)
    return 0


def _counter_line(c: dict[str, Any]) -> str:
    pk = c["packets"]
    return (
        f"datagrams {c['datagrams']}  frames {c['frames']} ({c['complete_frames']} complete)  "
        f"missing {pk['missing']}  dup {pk['duplicated']}  late {pk['out_of_order']}  "
        f"malformed {pk['malformed']}  frames dropped {c['frames_dropped']}"
    )


def _discover(args: argparse.Namespace) -> int:
    from drivers.ml30s import discover

    if not args.seconds > 0:
        raise UsageError(f"--seconds {args.seconds}: must be > 0")
    found = discover(timeout_s=args.seconds, port=args.port)
    payload = {"devices": [h.as_dict() for h in found]}
    lines = [
        f"{h.model:8s} {h.serial or '-':20s} {h.ip:15s} data port {h.data_port}" for h in found
    ] or [f"no devices heard on udp port {args.port} in {args.seconds} s"]
    emit(args, payload, "\n".join(lines))
    return 0


def _calibration(args: argparse.Namespace) -> int:
    from drivers.ml30s import read_calibration_tcp, save_calibration

    if not args.timeout > 0:
        raise UsageError(f"--timeout {args.timeout}: must be > 0")
    _check_out(args.out, "--out", overwrite=args.overwrite)
    cal = read_calibration_tcp(
        args.host, port=args.tcp_port, model=args.model, timeout_s=args.timeout
    )
    save_calibration(cal, args.out)
    payload = {"out": args.out, "rows": cal.rows, "mode": cal.mode, "source": cal.source}
    emit(args, payload, f"{args.out}: {cal.rows} rows from {cal.source}")
    return 0
