"""The device bar (always visible) and the log pane: thin widgets over ``DeviceState`` and lines."""

from __future__ import annotations

from PySide6 import QtCore, QtGui, QtWidgets

from app.gui.health import DeviceState, Health

COLOURS = {Health.OFF: "#8a8a8a", Health.GREEN: "#2e9d3a", Health.AMBER: "#e0a000",
           Health.RED: "#d23030"}
TITLES = {"polarizer": "Polarizer", "camera": "Camera", "lidar": "LiDAR"}


class DeviceIndicator(QtWidgets.QFrame):
    """A coloured light, the device's name and its summary; the reason is the tooltip."""

    def __init__(self, device: str, parent: QtWidgets.QWidget | None = None) -> None:
        super().__init__(parent)
        self.device = device
        self.setObjectName(f"indicator_{device}")
        self.setFrameShape(QtWidgets.QFrame.Shape.StyledPanel)
        self.light = QtWidgets.QLabel()
        self.light.setFixedSize(14, 14)
        self.name = QtWidgets.QLabel(f"<b>{TITLES.get(device, device)}</b>")
        self.summary = QtWidgets.QLabel("—")
        # Its text changes several times a second: the bar is laid out once, not at each.
        self.summary.setSizePolicy(QtWidgets.QSizePolicy.Policy.Ignored,
                                   QtWidgets.QSizePolicy.Policy.Preferred)
        self.summary.setFont(QtGui.QFontDatabase.systemFont(
            QtGui.QFontDatabase.SystemFont.FixedFont))
        row = QtWidgets.QHBoxLayout(self)
        row.setContentsMargins(6, 2, 6, 2)
        row.addWidget(self.light)
        row.addWidget(self.name)
        row.addWidget(self.summary, 1)
        self.state: DeviceState | None = None
        self.health: Health | None = None
        self.reason = ""
        self.set_health(Health.OFF, "not connected")

    def set_health(self, health: Health, reason: str) -> None:
        # A style sheet set re-polishes the widget: only when the colour changes, not at every
        # state (several a second).
        if health is not self.health:
            self.light.setStyleSheet(f"background:{COLOURS[health]}; border-radius:7px;")
        if (health, reason) != (self.health, self.reason):
            self.setToolTip(f"{TITLES.get(self.device, self.device)}: {health.value} — {reason}")
        self.health = health
        self.reason = reason

    def show_state(self, state: DeviceState) -> None:
        self.state = state
        self.summary.setText(state.summary)
        self.set_health(state.health, state.reason)


class DeviceBar(QtWidgets.QWidget):
    """The three indicators in a row; ``show_state`` routes each state to its device."""

    def __init__(self, parent: QtWidgets.QWidget | None = None) -> None:
        super().__init__(parent)
        row = QtWidgets.QHBoxLayout(self)
        row.setContentsMargins(4, 4, 4, 4)
        self.indicators = {d: DeviceIndicator(d) for d in ("polarizer", "camera", "lidar")}
        for ind in self.indicators.values():
            row.addWidget(ind, 1)

    @QtCore.Slot(object)
    def show_state(self, state: DeviceState) -> None:
        ind = self.indicators.get(state.device)
        if ind is not None:
            ind.show_state(state)


class LogPane(QtWidgets.QPlainTextEdit):
    """The drivers' and app's log lines, newest at the bottom, the last ``MAX_LINES`` kept."""

    MAX_LINES = 2000

    def __init__(self, parent: QtWidgets.QWidget | None = None) -> None:
        super().__init__(parent)
        self.setObjectName("log_pane")
        self.setReadOnly(True)
        self.setMaximumBlockCount(self.MAX_LINES)
        # Always there: a bar that appears with the pane's first full page narrows it and
        # every line is wrapped again.
        self.setVerticalScrollBarPolicy(QtCore.Qt.ScrollBarPolicy.ScrollBarAlwaysOn)
        self.setFont(QtGui.QFontDatabase.systemFont(QtGui.QFontDatabase.SystemFont.FixedFont))

    @QtCore.Slot(str)
    def add_line(self, line: str) -> None:
        self.appendPlainText(line)
