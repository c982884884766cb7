"""``polarfuse camera list|info DEVICE|grab DEVICE --out DIR``: the capture card from the shell.

Thin over ``drivers.camera``. DEVICE is ``/dev/videoN``, a card name (``stk1160``, ``usbtv``), or
a camera URL (``tcp://HOST:PORT`` for the sim bench's frame stream). ``grab`` writes each frame as
an 8-bit PGM (``frame_SEQ.pgm``, the luma), ``frames.csv`` (one row a frame: ``seq, t_ns,
t_kernel_ns, offset_ns, seq_gap, file``) and ``grab.json`` (the card, its settings and counters);
every file is written atomically. Ctrl-C keeps the frames already written and lists them.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Any

from app.common import Interrupted, UsageError, emit, group, number_arg, to_json

log = logging.getLogger(__name__)

_frames = number_arg(int, lo=1, hi=100_000)
_seconds = number_arg(float, lo=0, lo_open=True, hi=3600)


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    verbs = group(sub, "camera", help="the low-light camera", common=common)
    p = verbs.add_parser("list", help="the V4L2 capture cards on this machine", parents=[common])
    p.set_defaults(func=_list)
    dev = argparse.ArgumentParser(add_help=False)
    dev.add_argument("device", metavar="DEVICE",
                     help="/dev/videoN, a card name (stk1160, usbtv) or tcp://HOST:PORT")
    p = verbs.add_parser("info", help="inputs, standards, formats and controls of a card",
                         parents=[common, dev])  # fmt: skip
    p.set_defaults(func=_info)
    p = verbs.add_parser("grab", help="capture frames into a folder (PGM + frames.csv)",
                         parents=[common, dev])  # fmt: skip
    p.add_argument("--out", required=True, metavar="DIR", help="folder to write (created)")
    p.add_argument("--frames", type=_frames, default=25, metavar="N",
                   help="frames to keep (default 25: one second of PAL)")
    p.add_argument("--std", choices=["pal", "ntsc"], default="pal",
                   help="the camera's analog standard (default pal)")
    p.add_argument("--input", type=number_arg(int, lo=0, hi=15), default=0, metavar="N",
                   help="the card's input (default 0)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="set a control first (brightness=128); repeatable")
    p.add_argument("--timeout", type=_seconds, default=2.0, metavar="S",
                   help="longest wait for a frame (default 2 s)")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier grab in DIR")
    p.set_defaults(func=_grab)


def _list(args: argparse.Namespace) -> int:
    from drivers.camera.v4l2 import DEV_DIR, list_cards

    cards = list_cards()
    payload = {"cards": [{k: c.as_dict()[k] for k in ("path", "driver", "card", "bus_info")}
                         for c in cards]}  # fmt: skip
    lines = [f"{c.path:14s} {c.driver:8s} {c.card:20s} {c.bus_info}" for c in cards]
    emit(args, payload, "\n".join(lines) or f"no capture card under {DEV_DIR}")
    return 0


def _info(args: argparse.Namespace) -> int:
    from drivers.camera.v4l2 import card_info, find_card

    info = card_info(find_card(args.device))
    d = info.as_dict()
    ctl = ", ".join(f"{c.name}={c.value} ({c.minimum}..{c.maximum}, default {c.default})"
                    for c in info.controls)  # fmt: skip
    text = (f"{info.path}: {info.card} ({info.driver}, {info.bus_info})\n"
            f"inputs: {', '.join(f'{i}:{n}' for i, n in enumerate(info.inputs))} "
            f"(now {info.input})\nstandards: {', '.join(info.standards)} (now {info.standard})\n"
            f"formats: {', '.join(info.formats)}\ncontrols: {ctl or 'none'}")  # fmt: skip
    emit(args, d, text)
    return 0


def _controls(pairs: list[str]) -> dict[str, int]:
    out = {}
    for pair in pairs:
        name, sep, value = pair.partition("=")
        try:
            out[name.strip()] = int(value)
        except ValueError:
            sep = ""
        if not sep or not name.strip():
            raise UsageError(f"--set {pair!r}: expected NAME=INTEGER (brightness=128)")
    return out


def _open(args: argparse.Namespace) -> Any:
    from drivers.camera import open_camera
    from drivers.camera.v4l2 import V4l2Source

    controls = _controls(args.set)
    if args.device.startswith("tcp://"):
        if controls:
            raise UsageError("--set: the frame stream has no controls")
        return open_camera(args.device, timeout_s=args.timeout)
    if args.device.startswith("v4l2://"):  # a URL carries its own std/input/format
        src = open_camera(args.device, timeout_s=args.timeout)
        try:
            for name, value in controls.items():
                src.set_control(name, value)  # type: ignore[attr-defined]
        except BaseException:
            src.close()
            raise
        return src
    return V4l2Source(args.device, standard=args.std, input_index=args.input,
                      controls=controls, timeout_s=args.timeout)  # fmt: skip


def _out_dir(args: argparse.Namespace) -> Path:
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: is a file, not a folder")
    if (out / "frames.csv").exists() and not args.overwrite:
        raise UsageError(f"--out {out}: holds a grab already (pass --overwrite to replace it)")
    return out


def _pgm(image: Any) -> bytes:
    h, w = image.shape
    return f"P5\n{w} {h}\n255\n".encode() + image.tobytes()


def _grab(args: argparse.Namespace) -> int:
    from drivers.fileio import atomic_write_bytes, atomic_write_text

    out = _out_dir(args)
    src = _open(args)
    for old in out.glob("frame_*.pgm"):  # --overwrite: no frame of the earlier grab stays
        old.unlink()
    rows = ["seq,t_ns,t_kernel_ns,offset_ns,seq_gap,file"]
    interrupted = False
    try:
        for _ in range(args.frames):
            f = src.read()
            name = f"frame_{f.seq:08d}.pgm"
            atomic_write_bytes(out / name, _pgm(f.image))
            m = f.meta
            rows.append(f"{f.seq},{f.t_ns},{m.get('t_kernel_ns', '')},"
                        f"{m.get('offset_ns', '')},{m.get('seq_gap', '')},{name}")
    except KeyboardInterrupt:
        interrupted = True
    finally:
        # Whatever ended the grab, the frames written are listed: none is left unaccounted.
        counters = src.counters()
        src.close()
        info = getattr(src, "info", None)
        payload = {"out": str(out), "device": src.url, "frames": len(rows) - 1,
                   "counters": counters, "card": info.as_dict() if info is not None else None}
        atomic_write_text(out / "frames.csv", "\n".join(rows) + "\n")
        atomic_write_text(out / "grab.json", to_json(payload) + "\n")
    if interrupted:
        raise Interrupted(f"grab: {len(rows) - 1} of {args.frames} frames kept in {out}")
    emit(args, payload, f"{out}: {len(rows) - 1} frames from {src.url} "
         f"({counters.get('seq_gaps', 0)} lost by the card, {counters.get('dropped', 0)} "
         "dropped here)")  # fmt: skip
    return 0
