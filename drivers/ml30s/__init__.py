"""ZVISION ML-30S family LiDAR: packets, angle tables, frames, live UDP and pcap sources.

Axes (``calibration`` module): +Y boresight, +X right, +Z up, right-handed, metres.
"""

from drivers.ml30s.calibration import (
    Calibration,
    load_calibration,
    parse_cal_packets,
    read_calibration_tcp,
    save_calibration,
)
from drivers.ml30s.frames import FrameAssembler, decode_frame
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

__all__ = [
    "PACKET_LEN",
    "Calibration",
    "FrameAssembler",
    "Layout",
    "Packet",
    "check_packet",
    "decode_frame",
    "decode_headers",
    "decode_packet",
    "layout_of",
    "load_calibration",
    "parse_cal_packets",
    "read_calibration_tcp",
    "save_calibration",
    "slot_tables",
]
