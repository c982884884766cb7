"""What every command shares: the common options, output in text or JSON, and the exit codes.

Exit codes (DESIGN.md, "The command line"): 0 success, 2 bad input or usage (one line naming the
file, line or argument), 3 a device or link failed (no answer, timeout, lost).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import Any

from drivers.jsonsafe import dumps

EXIT_OK = 0
EXIT_USAGE = 2
EXIT_DEVICE = 3


EXIT_INTERRUPTED = 130  # 128 + SIGINT, as a shell reports it


class UsageError(ValueError):
    """Bad input from the user: the message names the file, line or argument."""


class Interrupted(KeyboardInterrupt):
    """Ctrl-C, caught by a command that has made things safe: its message says what was
    interrupted and what was done about it (the dispatcher prints it, exit 130)."""


def common_parser(*, defaults: bool = True) -> argparse.ArgumentParser:
    """The options every verb takes, before or after the verb (``polarfuse --json lidar info X``
    and ``polarfuse lidar info X --json`` alike).

    The top-level parser gets them with their defaults; every group and verb gets them with
    ``defaults=False`` (``argparse.SUPPRESS``), because argparse copies a subparser's defaults
    over what the parser above it parsed, so a flag given before the verb would be undone.
    """
    common = argparse.ArgumentParser(add_help=False)
    keep: dict[str, Any] = {} if defaults else {"default": argparse.SUPPRESS}
    common.add_argument("--json", action="store_true", **keep,
                        help="print one JSON document on stdout (on failure: {\"error\": ...})")
    common.add_argument(
        "--log-level",
        default="warning" if defaults else argparse.SUPPRESS,
        choices=["debug", "info", "warning", "error"],
        help="logging threshold on stderr (default: warning)",
    )
    return common


def to_json(payload: Any, *, indent: int | None = 2) -> str:
    """Strict JSON (NaN and infinity become null) of dicts, lists and numpy values."""
    return dumps(payload, non_finite="null", indent=indent)


def emit(args: argparse.Namespace, payload: dict[str, Any], text: str | None = None) -> None:
    """Print ``payload`` as JSON with ``--json``, else ``text`` (or one key: value a line)."""
    if getattr(args, "json", False):
        sys.stdout.write(to_json(payload) + "\n")
    elif text is not None:
        sys.stdout.write(text.rstrip("\n") + "\n")
    else:
        for key, value in payload.items():
            sys.stdout.write(f"{key}: {to_json(value, indent=None)}\n")
    sys.stdout.flush()


def group(
    sub: argparse._SubParsersAction, name: str, *, help: str, common: argparse.ArgumentParser
) -> argparse._SubParsersAction:
    """The verbs of command group ``name`` (``polarfuse sim …``), created on first use.

    Several command modules may add verbs to one group (the sim bench and the simulated
    controller both live under ``sim``), so the group is looked up before it is made.
    """
    parser = sub.choices.get(name)
    if parser is None:
        parser = sub.add_parser(name, help=help, description=help, parents=[common])
        verbs = parser.add_subparsers(dest="verb", metavar="<verb>")
        parser.set_defaults(_verbs=verbs)
        parser.set_defaults(func=lambda args, _p=parser: _p.print_help() or EXIT_USAGE)
    return parser.get_default("_verbs")


def number_arg(
    kind: type[int] | type[float],
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    hi_open: bool = False,
) -> Callable[[str], Any]:
    """An argparse ``type``: parse ``kind`` and refuse values outside the bounds (NaN too).

    Bounds are inclusive unless ``lo_open``/``hi_open``; argparse puts the option's name in front
    of the message, so the user reads e.g. ``argument --seed: must be in 0..4294967295, got '-1'``.
    """
    noun = "an integer" if kind is int else "a number"
    if lo is not None and hi is not None:
        if kind is int and not (lo_open or hi_open):
            want = f"in {lo}..{hi}"
        else:
            want = f"in {'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"
    elif lo is not None:
        want = f"{'>' if lo_open else '>='} {lo}"
    elif hi is not None:
        want = f"{'<' if hi_open else '<='} {hi}"
    else:
        want = ""

    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not {noun}: {text!r}") from None
        ok = value == value  # NaN fails every bound
        if ok and lo is not None:
            ok = value > lo if lo_open else value >= lo
        if ok and hi is not None:
            ok = value < hi if hi_open else value <= hi
        if not ok:
            raise argparse.ArgumentTypeError(f"must be {want}, got {text!r}")
        return value

    return parse
