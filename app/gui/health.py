"""Each device's light on the device bar: green, amber or red, and the reason in words.

Pure functions of what the drivers report (no Qt, no threads), so the rules are tested alone:

* polarizer — red: not connected, link lost or a fault; amber: not homed (the device knows no
  position); green: homed, no fault.
* camera — red: not connected or no frame for ``STALE_S``; amber: frames dropped in the last
  ``WINDOW_S`` or the rate below ``MIN_RATE_SHARE`` of nominal; green otherwise.
* LiDAR — red: not connected or no packet for ``STALE_S``; amber: packets missing, malformed or
  frames lost in the last ``WINDOW_S``, or the receive buffer smaller than ``MIN_RCVBUF_BYTES``;
  green otherwise.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any

STALE_S = 1.5  # no data this long: the device is gone (camera 25 Hz, LiDAR 1,600 pkt/s)
WINDOW_S = 10.0  # losses this recent keep the light amber
MIN_RATE_SHARE = 0.9
CAMERA_NOMINAL_FPS = 25.0
MIN_RCVBUF_BYTES = 2 << 20  # host-stack.md §3.4: below ~2 MB a GIL stall loses packets


class Health(enum.Enum):
    OFF = "off"  # not connected, by the user's choice
    GREEN = "green"
    AMBER = "amber"
    RED = "red"


@dataclass(frozen=True)
class DeviceState:
    """What the device bar shows for one device.

    device : "polarizer", "camera" or "lidar". summary : the short text on the bar.
    reason : why the light has its colour (the tooltip). values : the numbers behind it.
    """

    device: str
    health: Health
    summary: str
    reason: str
    values: dict[str, Any] = field(default_factory=dict)


def off(device: str, reason: str = "not connected") -> DeviceState:
    return DeviceState(device, Health.OFF, "—", reason)


def failed(device: str, reason: str) -> DeviceState:
    return DeviceState(device, Health.RED, "lost", reason)


def polarizer_state(*, port: str, deg: float | None, moving: bool, homed: bool,
                    error: tuple[int, str] | None, target_deg: float | None = None) -> DeviceState:
    """The polarizer's light from its last status frame (``deg`` None or NaN: not homed)."""
    angle = "—" if deg is None or deg != deg else f"{deg:7.2f}°"
    summary = f"{angle} {'moving' if moving else 'still'}{'' if homed else ', not homed'}"
    values = {"port": port, "deg": deg, "moving": moving, "homed": homed, "error": error,
              "target_deg": target_deg}
    if error is not None:
        return DeviceState("polarizer", Health.RED, summary,
                           f"{port}: fault {error[0]}: {error[1]}", values)
    if not homed:
        return DeviceState("polarizer", Health.AMBER, summary,
                           f"{port}: not homed, the angle is unknown (Home it)", values)
    return DeviceState("polarizer", Health.GREEN, summary, f"{port}: homed, no fault", values)


def _stream_rule(device: str, url: str, summary: str, values: dict[str, Any], *,
                 since_last_s: float, unit: str, lost_recent: int, lost: str, none_yet: bool
                 ) -> DeviceState | None:
    """The rule a stream's light shares (camera frames, LiDAR packets): red when no ``unit``
    came for ``STALE_S``, amber while none has come since connecting (``none_yet``: not green
    at 0 per second) and with ``lost`` when any was lost in the last ``WINDOW_S``, None when
    neither (the device's own checks follow)."""
    if since_last_s > STALE_S:
        return DeviceState(device, Health.RED, summary,
                           f"{url}: no {unit} for {since_last_s:.1f} s", values)
    if none_yet:
        return DeviceState(device, Health.AMBER, summary,
                           f"{url}: connected, waiting for the first {unit}", values)
    if lost_recent:
        return DeviceState(device, Health.AMBER, summary, f"{url}: {lost}", values)
    return None


def camera_state(*, url: str, fps: float, dropped_recent: int, dropped_total: int,
                 frames: int, since_last_s: float, nominal_fps: float = CAMERA_NOMINAL_FPS,
                 none_yet: bool = False) -> DeviceState:
    """The camera's light from its frame counters (``dropped_*``: gaps in the sequence)."""
    summary = f"{fps:4.1f} fps, {dropped_total} dropped"
    values = {"url": url, "fps": fps, "dropped": dropped_total, "frames": frames}
    bad = _stream_rule("camera", url, summary, values, since_last_s=since_last_s, unit="frame",
                       lost_recent=dropped_recent, none_yet=none_yet,
                       lost=f"{dropped_recent} frames dropped in the last {WINDOW_S:g} s")
    if bad is not None:
        return bad
    if fps < MIN_RATE_SHARE * nominal_fps:
        return DeviceState("camera", Health.AMBER, summary,
                           f"{url}: {fps:.1f} fps, below {nominal_fps:g}", values)
    return DeviceState("camera", Health.GREEN, summary,
                       f"{url}: {fps:.1f} fps, no frame dropped in {WINDOW_S:g} s", values)


def lidar_state(*, url: str, packets_per_s: float, lost_recent: int, counters: dict[str, Any],
                since_last_s: float) -> DeviceState:
    """The LiDAR's light from ``UdpSource.counters()`` and the losses of the last window.

    ``lost_recent`` : packets missing + malformed + in lost frames, over the last ``WINDOW_S``.
    """
    pk = counters.get("packets", {})
    lost_total = int(pk.get("missing", 0)) + int(pk.get("malformed", 0))
    frames = int(counters.get("frames", 0))
    summary = f"{packets_per_s:5.0f} pkt/s, {lost_total} lost, {frames} frames"
    values = {"url": url, "packets_per_s": packets_per_s, "frames": frames, **pk,
              "frames_lost": counters.get("frames_lost", 0)}
    bad = _stream_rule("lidar", url, summary, values, since_last_s=since_last_s, unit="packet",
                       lost_recent=lost_recent, none_yet=int(pk.get("received", 0)) == 0,
                       lost=f"{lost_recent} packets lost in the last {WINDOW_S:g} s (missing "
                       f"{pk.get('missing', 0)}, malformed {pk.get('malformed', 0)}, duplicated "
                       f"{pk.get('duplicated', 0)}, out of order {pk.get('out_of_order', 0)})")
    if bad is not None:
        return bad
    rcvbuf = int(counters.get("rcvbuf_bytes", MIN_RCVBUF_BYTES))
    if rcvbuf < MIN_RCVBUF_BYTES:
        return DeviceState("lidar", Health.AMBER, summary,
                           f"{url}: receive buffer {rcvbuf} B, under {MIN_RCVBUF_BYTES} B: "
                           "raise net.core.rmem_max", values)
    return DeviceState("lidar", Health.GREEN, summary,
                       f"{url}: {packets_per_s:.0f} packets/s, none lost in {WINDOW_S:g} s",
                       values)
