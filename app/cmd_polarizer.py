"""``polarfuse polarizer identify|home|status|move DEG|stop``.

Thin over ``drivers.polarizer``. Without ``--port`` the controller is found
by its USB VID:PID (``firmware/PROTOCOL.md`` §6). When no device answers, the dispatcher turns the
driver's error into exit code 3 with one line. Ctrl-C during ``move`` or ``home`` stops the motor
before the command ends (exit 130, saying where it stopped): the device would go on otherwise.
"""

from __future__ import annotations

import argparse
import logging
import signal
from typing import Any

from app.common import Interrupted, emit, group, number_arg

log = logging.getLogger(__name__)

_angle = number_arg(float, lo=0, hi=360, hi_open=True)
_seconds = number_arg(float, lo=0, lo_open=True)


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    verbs = group(sub, "polarizer", help="the polarizer controller (USB-CDC)", common=common)
    port_help = "the controller's tty (default: find it by USB VID:PID 1209:0001)"
    sub.choices["polarizer"].add_argument("--port", default=None, help=port_help)
    port = argparse.ArgumentParser(add_help=False)
    # SUPPRESS: a --port given before the verb is not overwritten by the verb's default.
    port.add_argument("--port", default=argparse.SUPPRESS, help=port_help)
    port.add_argument(
        "--timeout", type=_seconds, default=None, metavar="S",
        help="seconds to wait for the move or homing to end (default: planned time + 1 s; 40 s)",
    )
    parents = [common, port]
    p = verbs.add_parser("identify", help="firmware, protocol, serial, boot count", parents=parents)
    p.set_defaults(func=_identify)
    p = verbs.add_parser("status", help="angle, moving, homed, error", parents=parents)
    p.set_defaults(func=_status)
    p = verbs.add_parser("home", help="find the index and go to 0°", parents=parents)
    p.set_defaults(func=_home)
    p = verbs.add_parser("move", help="move to an absolute angle and wait", parents=parents)
    p.add_argument("deg", type=_angle, metavar="DEG", help="target angle, degrees in [0, 360)")
    p.set_defaults(func=_move)
    p = verbs.add_parser("stop", help="stop the motor now (decelerating) and say where",
                         parents=parents)  # fmt: skip
    p.set_defaults(func=_stop)


def _open(args: argparse.Namespace) -> Any:
    from drivers.polarizer import Polarizer

    return Polarizer.open(args.port)


def _identify(args: argparse.Namespace) -> int:
    with _open(args) as pol:
        ident = pol.identify()
    payload = ident.as_dict()
    emit(args, payload, " ".join(f"{k}={v}" for k, v in payload.items()))
    return 0


def _status(args: argparse.Namespace) -> int:
    with _open(args) as pol:
        payload = pol.status().as_dict()
    emit(args, payload)
    return 0


_STOP_WAIT_S = 3.0  # deceleration from the fastest vmax takes well under a second


def _stop_motor(pol: Any) -> Any:
    """``STOP``, then the status once the motor stands (or after ``_STOP_WAIT_S``)."""
    pol.stop()
    status = pol.status()
    deadline = pol.clock.monotonic_ns() + _STOP_WAIT_S * 1e9
    while status.moving and pol.clock.monotonic_ns() < deadline:
        pol.poll(0.05)
        status = pol.status()
    return status


def _where(status: Any) -> str:
    return "an unknown angle" if status.deg is None else f"{status.deg:.3f} deg"


def _interrupted(pol: Any, what: str) -> Interrupted:
    """Ctrl-C during ``what``: stop the motor, and say so (or say that it could not be)."""
    from drivers.errors import DriverError

    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not cut it
    try:
        status = _stop_motor(pol)
    except DriverError as exc:
        return Interrupted(f"{what}; the motor could not be stopped: {exc}")
    finally:
        signal.signal(signal.SIGINT, previous)
    state = "still moving" if status.moving else "stopped"
    return Interrupted(f"{what}; motor {state} at {_where(status)}")


def _home(args: argparse.Namespace) -> int:
    with _open(args) as pol:
        try:
            status = pol.home(timeout_s=40.0 if args.timeout is None else args.timeout)
        except KeyboardInterrupt:
            raise _interrupted(pol, "homing") from None
    emit(args, status.as_dict())
    return 0


def _move(args: argparse.Namespace) -> int:
    with _open(args) as pol:
        try:
            result = pol.start_move(args.deg).wait(args.timeout)
        except KeyboardInterrupt:
            raise _interrupted(pol, f"move to {args.deg:.3f} deg") from None
    payload = result.as_dict()
    emit(args, payload, f"reached {result.reached_deg:.3f} deg in {result.elapsed_s:.3f} s")
    return 0


def _stop(args: argparse.Namespace) -> int:
    with _open(args) as pol:
        status = _stop_motor(pol)
    emit(args, status.as_dict(), f"stopped at {_where(status)}" if not status.moving
         else f"still moving at {_where(status)}")  # fmt: skip
    return 0

