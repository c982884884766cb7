"""The main window: the device bar on top, one tab per page, the log pane below."""

from __future__ import annotations

from pathlib import Path

from PySide6 import QtCore, QtGui, QtWidgets

from app.gui.bridge import EventBridge
from app.gui.devicebar import DeviceBar, LogPane

APP_TITLE = "polarfuse"


class MainWindow(QtWidgets.QMainWindow):
    """Holds the pages; knows the bridge (to route device states and log lines) and nothing of
    the devices themselves."""

    session_changed = QtCore.Signal(object)  # Path | None

    def __init__(self, bridge: EventBridge, parent: QtWidgets.QWidget | None = None) -> None:
        super().__init__(parent)
        self.bridge = bridge
        self.session: Path | None = None
        self.device_bar = DeviceBar()
        self.tabs = QtWidgets.QTabWidget()
        self.tabs.setObjectName("pages")
        central = QtWidgets.QWidget()
        col = QtWidgets.QVBoxLayout(central)
        col.setContentsMargins(0, 0, 0, 0)
        col.addWidget(self.device_bar)
        col.addWidget(self.tabs, 1)
        self.setCentralWidget(central)
        self.log_pane = LogPane()
        dock = QtWidgets.QDockWidget("Log", self)
        dock.setObjectName("log_dock")
        dock.setWidget(self.log_pane)
        dock.setFeatures(QtWidgets.QDockWidget.DockWidgetFeature.DockWidgetMovable)
        self.addDockWidget(QtCore.Qt.DockWidgetArea.BottomDockWidgetArea, dock)
        self.resizeDocks([dock], [150], QtCore.Qt.Orientation.Vertical)
        bridge.state.connect(self.device_bar.show_state)
        bridge.log_line.connect(self.log_pane.add_line)
        quit_action = QtGui.QAction("Quit", self)
        quit_action.setShortcut(QtGui.QKeySequence.StandardKey.Quit)
        quit_action.triggered.connect(self.close)
        self.addAction(quit_action)
        self.set_session(None)
        self.resize(1280, 860)

    def add_page(self, page: QtWidgets.QWidget, title: str) -> None:
        page.setObjectName(f"page_{title.lower()}")
        self.tabs.addTab(page, title)

    def page(self, title: str) -> QtWidgets.QWidget:
        for i in range(self.tabs.count()):
            widget = self.tabs.widget(i)
            if self.tabs.tabText(i) == title and widget is not None:
                return widget
        raise KeyError(title)

    def set_session(self, path: Path | None) -> None:
        """The session in use: shown in the title, passed on to the pages that follow it."""
        self.session = path
        name = "no session" if path is None else str(path)
        self.setWindowTitle(f"{APP_TITLE} — {name}")
        self.session_changed.emit(path)
