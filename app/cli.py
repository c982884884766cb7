"""``polarfuse <group> <verb> …``: the one dispatcher.

Each room's commands live in their own ``app/cmd_*.py`` module with a ``register(subparsers,
common)`` function; this file only lists those modules, builds the parser and maps errors to exit
codes. Command modules import heavy libraries inside their handlers, so ``polarfuse --help`` and a
typo answer at once.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from app.common import EXIT_DEVICE, EXIT_OK, EXIT_USAGE, common_parser
from drivers.errors import DriverError

log = logging.getLogger("polarfuse")

# One line per room's command module; each registers its verbs or groups.
COMMAND_MODULES: tuple[str, ...] = (
    "app.cmd_polar",
    "app.cmd_calibrate",
    "app.cmd_polarizer",
    "app.cmd_lidar",
    "app.cmd_sim",
    "app.cmd_fuse",
)


def build_parser() -> argparse.ArgumentParser:
    common = common_parser()
    parser = argparse.ArgumentParser(
        prog="polarfuse",
        description="Fuse a low-light polarization camera with a ZVISION ML-30S LiDAR "
        "to see and range behind glass.",
        parents=[common],
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="<command>")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub, common)
    return parser


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("polarfuse")
    except PackageNotFoundError:
        return "unknown"


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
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
        print(f"polarfuse: device error: {exc}", file=sys.stderr)
        return EXIT_DEVICE
    except (ValueError, FileNotFoundError, IsADirectoryError, NotADirectoryError) as exc:
        log.debug("bad input", exc_info=True)
        print(f"polarfuse: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130
    return EXIT_OK if rc is None else int(rc)


if __name__ == "__main__":
    sys.exit(main())
