"""What every command shares: the common options, output in text or JSON, and the exit codes.

Exit codes (DESIGN.md, "The command line"): 0 success, 2 bad input or usage (one line naming the
file, line or argument), 3 a device or link failed (no answer, timeout, lost).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

EXIT_OK = 0
EXIT_USAGE = 2
EXIT_DEVICE = 3


class UsageError(ValueError):
    """Bad input from the user: the message names the file, line or argument."""


def common_parser() -> argparse.ArgumentParser:
    """The options every verb takes, usable after the verb (``polarfuse polar ... --json``)."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--json", action="store_true", help="print one JSON document on stdout")
    common.add_argument(
        "--log-level",
        default="warning",
        choices=["debug", "info", "warning", "error"],
        help="logging threshold on stderr (default: warning)",
    )
    return common


def _jsonable(value: Any) -> Any:
    """numpy scalars and arrays, tuples and non-finite floats made safe for strict JSON."""
    if hasattr(value, "tolist"):
        value = value.tolist()
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def to_json(payload: Any, *, indent: int | None = 2) -> str:
    """Strict JSON (NaN and infinity become null) of dicts, lists and numpy values."""
    return json.dumps(_jsonable(payload), indent=indent, allow_nan=False)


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
