"""The Devices page: connect each device, drive the polarizer, watch the camera and the LiDAR.

Thin: every button calls a controller of :class:`~app.gui.controllers.DeviceSet` (which returns at
once; the work runs on the controller's threads) and every view is fed by the bridge's signals.
"""

from __future__ import annotations

import numpy as np
from PySide6 import QtCore, QtWidgets

from app.gui.bridge import EventBridge
from app.gui.controllers import CameraImage, CommandDone, DeviceSet, LidarScan
from app.gui.health import DeviceState, Health
from app.gui.views import AngleDial, CloudView, ImagePanel, make_cloud_view

# At 1e-3 lx one frame's shot noise (~10 DN) hides a scene ~3 DN above black; 25 frames
# (one second of frames) bring the noise under the signal before the stretch amplifies both.
DEFAULT_AVERAGE = 25


class PolarizerPanel(QtWidgets.QGroupBox):
    def __init__(self, devices: DeviceSet) -> None:
        super().__init__("Polarizer")
        self.devices = devices
        self.connect_btn = _toggle("Connect", "polarizer_connect")
        self.home_btn = QtWidgets.QPushButton("Home")
        self.home_btn.setObjectName("polarizer_home")
        self.angle = QtWidgets.QDoubleSpinBox()
        self.angle.setObjectName("polarizer_angle")
        self.angle.setRange(0.0, 359.99)
        self.angle.setDecimals(2)
        self.angle.setSingleStep(45.0)
        self.angle.setSuffix(" °")
        self.move_btn = QtWidgets.QPushButton("Move")
        self.move_btn.setObjectName("polarizer_move")
        self.stop_btn = QtWidgets.QPushButton("Stop")
        self.stop_btn.setObjectName("polarizer_stop")
        self.dial = AngleDial()
        self.message = QtWidgets.QLabel("")
        self.message.setObjectName("polarizer_message")
        self.message.setWordWrap(True)
        grid = QtWidgets.QGridLayout(self)
        grid.addWidget(self.connect_btn, 0, 0, 1, 2)
        grid.addWidget(self.home_btn, 1, 0)
        grid.addWidget(self.stop_btn, 1, 1)
        grid.addWidget(self.angle, 2, 0)
        grid.addWidget(self.move_btn, 2, 1)
        grid.addWidget(self.dial, 3, 0, 1, 2)
        grid.addWidget(self.message, 4, 0, 1, 2)
        self.connect_btn.toggled.connect(lambda on: _connect(devices, "polarizer", on))
        self.home_btn.clicked.connect(lambda: self._ctl("home"))
        self.move_btn.clicked.connect(lambda: self._ctl("move", self.angle.value()))
        self.stop_btn.clicked.connect(lambda: self._ctl("stop_motion"))

    def _ctl(self, verb: str, *args: float) -> None:
        ctl = self.devices.polarizer
        if ctl is None:
            self.message.setText("no polarizer given")
            return
        self.message.setText(f"{verb.replace('_motion', '')} …")
        getattr(ctl, verb)(*args)

    def show_state(self, st: DeviceState) -> None:
        v = st.values
        self.dial.set_angles(reported_deg=v.get("deg"), target_deg=v.get("target_deg"),
                             moving=bool(v.get("moving")))

    def show_command(self, done: CommandDone) -> None:
        self.message.setText(f"{done.command}: {'done' if done.ok else done.message}")


class CameraPanel(QtWidgets.QGroupBox):
    def __init__(self, devices: DeviceSet) -> None:
        super().__init__("Camera")
        self.devices = devices
        self.connect_btn = _toggle("Connect", "camera_connect")
        self.average = QtWidgets.QSpinBox()
        self.average.setObjectName("camera_average")
        self.average.setRange(1, 64)
        self.average.setPrefix("average ")
        self.average.setSuffix(" frames")
        self.average.setValue(DEFAULT_AVERAGE)
        self._set_average(DEFAULT_AVERAGE)
        self.info = _status_label("camera_info")
        self.view = ImagePanel()
        self.view.setObjectName("camera_view")
        top = QtWidgets.QHBoxLayout()
        top.addWidget(self.connect_btn)
        top.addWidget(self.average)
        top.addWidget(self.info, 1)
        col = QtWidgets.QVBoxLayout(self)
        col.addLayout(top)
        col.addWidget(self.view, 1)
        self.connect_btn.toggled.connect(lambda on: _connect(devices, "camera", on))
        self.average.valueChanged.connect(self._set_average)

    def _set_average(self, n: int) -> None:
        if self.devices.camera is not None:
            self.devices.camera.set_average(n)

    def show_image(self, img: CameraImage) -> None:
        self.view.show_image(img.display, levels=(0, 255))
        lo, hi = float(img.mean_dn.min()), float(img.mean_dn.max())
        self.info.setText(f"frame {img.frame.seq}, mean of {img.n_averaged}, "
                          f"{lo:.1f}–{hi:.1f} DN")
        self.info.setToolTip(f"the mean of the last {img.n_averaged} frames, {lo:.1f}–{hi:.1f} "
                             "DN, stretched to the screen's range")


class LidarPanel(QtWidgets.QGroupBox):
    def __init__(self, devices: DeviceSet) -> None:
        super().__init__("LiDAR")
        self.devices = devices
        self.connect_btn = _toggle("Connect", "lidar_connect")
        self.channel = QtWidgets.QComboBox()
        self.channel.setObjectName("lidar_channel")
        self.channel.addItems(["reflectivity", "range"])
        self.info = _status_label("lidar_info")
        self.cloud = make_cloud_view()
        self.pano = ImagePanel(cmap="viridis")
        self.pano.setObjectName("lidar_panorama")
        self.pano.setMaximumHeight(220)
        top = QtWidgets.QHBoxLayout()
        top.addWidget(self.connect_btn)
        top.addWidget(self.channel)
        top.addWidget(self.info, 1)
        col = QtWidgets.QVBoxLayout(self)
        col.addLayout(top)
        col.addWidget(self.cloud, 3)
        col.addWidget(self.pano, 1)
        self.connect_btn.toggled.connect(lambda on: _connect(devices, "lidar", on))
        self.last_panorama: np.ndarray | None = None
        self.channel.currentTextChanged.connect(self._set_channel)

    def _set_channel(self, channel: str) -> None:
        if self.devices.lidar is not None:
            self.devices.lidar.set_channel(channel)

    def show_scan(self, scan: LidarScan) -> None:
        """Set what the controller made of the frame (no array work here: the GUI thread)."""
        f = scan.frame
        if scan.channel != self.channel.currentText():  # a controller made anew (a replay)
            self._set_channel(self.channel.currentText())
        if scan.panorama is not None:
            self.last_panorama = scan.panorama
            self.pano.show_image(scan.panorama, levels=scan.panorama_levels)
        if isinstance(self.cloud, CloudView) and scan.xyz_m is not None:
            self.cloud.set_cloud(scan.xyz_m, values=scan.values, cmap="viridis",
                                 levels=scan.levels)
        self.info.setText(f"frame {f.frame_id}: {int(f.valid.sum())} returns, "
                          f"{int(f.missing.sum())} slots missing")


class DevicesPage(QtWidgets.QWidget):
    def __init__(self, devices: DeviceSet, bridge: EventBridge) -> None:
        super().__init__()
        self.devices = devices
        self.polarizer = PolarizerPanel(devices)
        self.camera = CameraPanel(devices)
        self.lidar = LidarPanel(devices)
        split = QtWidgets.QSplitter()
        split.addWidget(self.camera)
        split.addWidget(self.lidar)
        split.setSizes([560, 560])
        row = QtWidgets.QHBoxLayout(self)
        row.addWidget(self.polarizer)
        row.addWidget(split, 1)
        self.polarizer.setMaximumWidth(260)
        bridge.state.connect(self._state)
        bridge.camera.connect(self.camera.show_image)
        bridge.lidar.connect(self.lidar.show_scan)
        bridge.command.connect(self._command)

    @QtCore.Slot(object)
    def _state(self, st: DeviceState) -> None:
        panels: dict[str, PolarizerPanel | CameraPanel | LidarPanel] = {
            "polarizer": self.polarizer, "camera": self.camera, "lidar": self.lidar}
        panel = panels.get(st.device)
        if panel is None:
            return
        btn = panel.connect_btn
        if (st.health is Health.OFF) == btn.isChecked():  # follow the controller, silently
            btn.blockSignals(True)
            btn.setChecked(st.health is not Health.OFF)
            btn.setText("Disconnect" if btn.isChecked() else "Connect")
            btn.blockSignals(False)
        if st.device == "polarizer" and st.health is not Health.OFF:
            self.polarizer.show_state(st)

    @QtCore.Slot(object)
    def _command(self, done: CommandDone) -> None:
        if done.device == "polarizer":
            self.polarizer.show_command(done)


def _toggle(text: str, name: str) -> QtWidgets.QPushButton:
    """A Connect/Disconnect button as wide as its longer label: a width that followed its text
    moved the splitter beside it, and every view on the page was resized and drawn again."""
    btn = QtWidgets.QPushButton("Disconnect")
    btn.setMinimumWidth(btn.sizeHint().width())
    btn.setText(text)
    btn.setObjectName(name)
    btn.setCheckable(True)
    btn.toggled.connect(lambda on: btn.setText("Disconnect" if on else text))
    return btn


def _status_label(name: str) -> QtWidgets.QLabel:
    """A one-line status that takes the width it is given, whatever its text (clipped rather
    than widened: see :func:`_toggle`)."""
    label = QtWidgets.QLabel("")
    label.setObjectName(name)
    label.setSizePolicy(QtWidgets.QSizePolicy.Policy.Ignored,
                        QtWidgets.QSizePolicy.Policy.Preferred)
    return label


def _connect(devices: DeviceSet, name: str, on: bool) -> None:
    if on:
        devices.connect(name)
    else:
        devices.disconnect(name)
