"""The polarizer's own clock on the host's: when a move ended, from a stamp the device made.

The controller stamps every status frame and event with ``t=``, milliseconds since its reset
(``firmware/PROTOCOL.md``). A move's end is taken from its ``DONE``'s ``t=`` mapped to host time,
not from when the host happened to read the line: the device's stamp is the same in a recording
and in its replay, and a loaded host reads the line late by a different few ms each time, which
used to decide which frame passed the keep threshold.

The mapping is measured at every connect: a few ``STATUS`` round trips, each giving
``host time after the reply was read − t=``. The device stamped the reply before the host read
it, so each is an upper bound of the true offset and the smallest is kept (the round trip with
the least delay). A device time ``d`` then maps to ``(d + 1 ms) + offset`` (``t=`` is truncated to
the ms) plus a drift allowance of :data:`DRIFT_PPM` of the device time since the measurement (the
board's 8 MHz crystal against the host's clock): never earlier than the true host time of the
event, so a frame judged still after it was still.

A replay reports the offsets the recording used, re-based onto its own timeline
(``sim.replay``), and the capture takes those instead of its own measurement: then every input
of the frame selection is a recorded stamp.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass
from typing import Any

from drivers.clock import Clock

log = logging.getLogger(__name__)

DRIFT_PPM = 100  # allowance for the device's crystal against the host's clock, parts per million
DEVICE_MS_WRAP = 1 << 32  # t= is a uint32 of ms (49.7 days)
SAMPLES = 3  # STATUS round trips per measurement


@dataclass(frozen=True)
class DeviceClock:
    """One connection's mapping of the device's ``t=`` (ms) to host ns.

    boot : the device's boot count (its clock restarts with every reset).
    offset_ns : host ns − device ms × 10⁶ at the measurement, an upper bound of the true offset.
    ref_ms : the device time of the measurement, ms (the drift allowance grows from here).
    measured : True when measured on this host; False when a replay reported it.
    """

    boot: int
    offset_ns: int
    ref_ms: int
    measured: bool = True

    def host_ns(self, device_ms: int) -> int:
        """Host time no earlier than the device's event stamped ``device_ms``, ns."""
        elapsed_ms = (int(device_ms) - self.ref_ms) % DEVICE_MS_WRAP
        return (self.offset_ns + (self.ref_ms + elapsed_ms + 1) * 1_000_000
                + elapsed_ms * DRIFT_PPM)  # elapsed_ms × 10⁶ ns × DRIFT_PPM × 10⁻⁶

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any], *, measured: bool) -> DeviceClock:
        try:
            return cls(int(d["boot"]), int(d["offset_ns"]), int(d["ref_ms"]), measured)
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"polarizer clock: {d!r} is not {{boot, offset_ns, ref_ms}}") from exc


def measure(pol: Any, clock: Clock, *, boot: int, samples: int = SAMPLES) -> DeviceClock:
    """Measure the mapping over ``samples`` STATUS round trips of ``pol`` (a ``Polarizer``)."""
    if samples < 1:
        raise ValueError(f"samples: must be >= 1, got {samples!r}")
    best: tuple[int, int] | None = None
    for _ in range(samples):
        st = pol.status()
        after_ns = clock.time_ns()
        offset = after_ns - int(st.device_ms) * 1_000_000
        if best is None or offset < best[0]:
            best = (offset, int(st.device_ms))
    assert best is not None
    return DeviceClock(boot, best[0], best[1])
