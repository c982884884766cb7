"""``polarfuse <group> <verb> …``: the one dispatcher.

Each room's commands live in their own ``app/cmd_*.py`` module with a ``register(subparsers,
common)`` function; this file only lists those modules, builds the parser and maps errors to exit
codes. Command modules import heavy libraries inside their handlers, so ``polarfuse --help`` and a
typo answer at once.

A failure is one line on stderr (``polarfuse: error: …``, ``polarfuse: device error: …``,
``polarfuse: interrupted: …``); with ``--json`` it is also one JSON document on stdout,
``{"error": MESSAGE, "exit": CODE}``, so a script reading stdout always gets a document.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence
from typing import NoReturn

from app.common import (
    EXIT_DEVICE,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_USAGE,
    common_parser,
    to_json,
)
from drivers.errors import DriverError

log = logging.getLogger("polarfuse")

# One line per room's command module; each registers its verbs or groups.
COMMAND_MODULES: tuple[str, ...] = (
    "app.cmd_polar",
    "app.cmd_calibrate",
    "app.cmd_camera",
    "app.cmd_polarizer",
    "app.cmd_lidar",
    "app.cmd_sim",
    "app.cmd_firmware",
    "app.cmd_gui",
    "app.cmd_capture",
    "app.cmd_session",
    "app.cmd_fuse",
    "app.cmd_export",
    "app.cmd_panorama",
)


class _Parser(argparse.ArgumentParser):
    """argparse, keeping the last usage error's text so ``--json`` can print it on stdout.

    Every group and verb parser is of this class too (``add_subparsers`` makes its parsers of the
    class of the parser it belongs to).
    """

    last_error: str | None = None

    def error(self, message: str) -> NoReturn:
        _Parser.last_error = f"{self.prog}: {message}"
        super().error(message)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="polarfuse",
        description="Fuse a low-light polarization camera with a ZVISION ML-30S LiDAR "
        "to see and range behind glass.",
        parents=[common_parser()],
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="<command>")
    verb_common = common_parser(defaults=False)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub, verb_common)
    return parser


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("polarfuse")
    except PackageNotFoundError:
        return "unknown"


def _fail(args: argparse.Namespace, code: int, kind: str, message: str) -> int:
    """``polarfuse: KIND: MESSAGE`` on stderr; with ``--json`` also ``{"error": MESSAGE, "exit":
    CODE}`` on stdout."""
    print(f"polarfuse: {kind}: {message}" if message else f"polarfuse: {kind}", file=sys.stderr)
    if getattr(args, "json", False):
        sys.stdout.write(to_json({"error": message or kind, "exit": code}, indent=None) + "\n")
        sys.stdout.flush()
    return code


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    _Parser.last_error = None
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        if exc.code == EXIT_USAGE and _Parser.last_error and "--json" in argv:
            sys.stdout.write(to_json({"error": _Parser.last_error, "exit": EXIT_USAGE},
                                     indent=None) + "\n")  # fmt: skip
        raise
    logging.basicConfig(
        level=getattr(logging, args.log_level.upper()),
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    try:
        rc = func(args)
    except DriverError as exc:
        log.debug("device failure", exc_info=True)
        return _fail(args, EXIT_DEVICE, "device error", str(exc))
    except (ValueError, FileNotFoundError, IsADirectoryError, NotADirectoryError) as exc:
        log.debug("bad input", exc_info=True)
        return _fail(args, EXIT_USAGE, "error", str(exc))
    except KeyboardInterrupt as exc:
        return _fail(args, EXIT_INTERRUPTED, "interrupted", str(exc))
    return EXIT_OK if rc is None else int(rc)


if __name__ == "__main__":
    sys.exit(main())
