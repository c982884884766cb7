"""WCH USB ISP flasher for the CH32V203 (``ch32v203.md`` §6): protocol, USB link, flash flow."""

from drivers.wchisp.flasher import (
    Chip,
    ChipRefused,
    Flasher,
    FlashReport,
    VerifyMismatch,
    flash_image,
)
from drivers.wchisp.protocol import ImageError, check_image

__all__ = ["Chip", "ChipRefused", "FlashReport", "Flasher", "ImageError", "VerifyMismatch",
           "check_image", "flash_image"]
