"""Screenshots the GUI tests save, and the checks that they show something."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PySide6 import QtGui, QtWidgets


def to_array(image: QtGui.QImage) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a QImage."""
    img = image.convertToFormat(QtGui.QImage.Format.Format_RGB888)
    w, h, stride = img.width(), img.height(), img.bytesPerLine()
    buf = np.frombuffer(img.constBits(), np.uint8, count=stride * h).reshape(h, stride)
    return buf[:, : 3 * w].reshape(h, w, 3).copy()


def grab(widget: QtWidgets.QWidget) -> np.ndarray:
    return to_array(widget.grab().toImage())


def save(widget: QtWidgets.QWidget, path: Path) -> np.ndarray:
    """Save ``widget`` as a PNG at ``path``; returns its pixels."""
    pix = widget.grab()
    assert pix.save(str(path)), path
    return to_array(pix.toImage())


def region(window: QtWidgets.QWidget, child: QtWidgets.QWidget, pixels: np.ndarray) -> np.ndarray:
    """The part of a window screenshot that ``child`` covers."""
    top_left = child.mapTo(window, child.rect().topLeft())
    x, y, w, h = top_left.x(), top_left.y(), child.width(), child.height()
    return pixels[y : y + h, x : x + w]


def distinct_colours(pixels: np.ndarray) -> int:
    return len(np.unique(pixels.reshape(-1, 3)[::7], axis=0))
