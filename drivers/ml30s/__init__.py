"""ZVISION ML-30S family LiDAR: packets, angle tables, frames, live UDP and pcap sources.

Axes (``calibration`` module): +Y boresight, +X right, +Z up, right-handed, metres.

Layers, each usable alone: ``packet`` (pure decoding of one or many 1304-byte packets),
``calibration`` (``.cal`` files, the device's TCP table read, per-slot unit vectors), ``frames``
(assembly with exact loss accounting), ``live`` (the UDP receiver thread), ``heartbeat``
(discovery), ``source`` (one interface over recordings and live ports), ``export`` (npz/ply/pcd).

>>> from drivers.ml30s import open_source
>>> with open_source("capture.pcap", cal="capture.cal") as src:   # or open_source(2368, …)
...     for frame in src:
...         points = frame.xyz[frame.valid]                      # (M, 3) float32, metres
"""

from drivers.ml30s.calibration import (
    AngleTable,
    load_calibration,
    parse_cal_packets,
    read_calibration_tcp,
    save_calibration,
)
from drivers.ml30s.frames import FrameAssembler, decode_frame
from drivers.ml30s.heartbeat import Heartbeat, discover, parse_heartbeat
from drivers.ml30s.live import UdpSource, open_udp_socket
from drivers.ml30s.packet import (
    PACKET_LEN,
    Layout,
    Packet,
    check_packet,
    decode_headers,
    decode_packet,
    layout_of,
    slot_tables,
)
from drivers.ml30s.source import LidarSource, PcapSource, open_source

__all__ = [
    "PACKET_LEN",
    "AngleTable",
    "FrameAssembler",
    "Heartbeat",
    "Layout",
    "LidarSource",
    "Packet",
    "PcapSource",
    "UdpSource",
    "check_packet",
    "decode_frame",
    "decode_headers",
    "decode_packet",
    "discover",
    "layout_of",
    "load_calibration",
    "open_source",
    "open_udp_socket",
    "parse_cal_packets",
    "parse_heartbeat",
    "read_calibration_tcp",
    "save_calibration",
    "slot_tables",
]
