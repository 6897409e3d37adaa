"""A RealSense D435 as the station's camera (`camera.source: realsense`),
through pyrealsense2: colour (RGB8) and depth (Z16) at the scenario's
resolution and `camera.fps` (30 Hz), depth aligned to colour (`rs.align`), scaled by the
device's depth scale; the intrinsics are the device's colour stream's
(OpenCV convention, as the controller uses them).

pyrealsense2 is imported only here, when the source is asked for; a
missing package or device is a `HardwareError` that says what to do.
(Install: `pip install pyrealsense2`.) One pipeline per device is kept for
the process: the hardware link's probe and the station share it.
"""

from __future__ import annotations

import time

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import CameraInfo, ImageDepth32F, ImageRgba8U

from shaping.hardware.errors import HardwareError

_PIPELINES: dict = {}


class FrameClock:
    """When the last new frame came (wall clock), as FrameMonitor does for
    LCM; `poll` takes a frame if the device has one."""

    def __init__(self, camera: "RealSenseCamera"):
        self.channel, self.count, self.last, self._camera = "realsense", 0, -np.inf, camera

    def stamp(self):
        self.count += 1
        self.last = time.monotonic()

    def poll(self):
        self._camera.poll()

    def age(self) -> float:
        self.poll()
        return time.monotonic() - self.last


def _start(rs, width: int, height: int, serial: str, fps: int = 30):
    devices = {d.get_info(rs.camera_info.serial_number): d for d in rs.context().query_devices()}
    if not devices:
        raise HardwareError("camera.source realsense: no RealSense camera found (is it plugged into a USB 3 port, "
                            "and not held by another program?)")
    if serial and serial not in devices:
        raise HardwareError(f"camera.realsense_serial {serial} not found; connected: {', '.join(devices)}")
    serial = serial or next(iter(devices))
    if serial not in _PIPELINES:
        pipeline, config = rs.pipeline(), rs.config()
        config.enable_device(serial)
        config.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        config.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
        try:
            profile = pipeline.start(config)
        except RuntimeError as e:
            raise HardwareError(f"the RealSense {serial} cannot stream {width}x{height} colour and depth at {fps} Hz: "
                                f"{e}") from e
        scale = profile.get_device().first_depth_sensor().get_depth_scale()
        intr = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        _PIPELINES[serial] = (pipeline, rs.align(rs.stream.color), scale,
                              CameraInfo(width, height, intr.fx, intr.fy, intr.ppx, intr.ppy))
    return _PIPELINES[serial]


class RealSenseCamera(LeafSystem):
    """The newest frames of a D435 (module doc), polled every 1/60 s.

    .. pydrake_system::

        name: RealSenseCamera
        output_ports:
        - rgb_image
        - depth_image
    """

    def __init__(self, width: int, height: int, serial: str = "", fps: int = 30):
        super().__init__()
        try:
            import pyrealsense2 as rs
        except ImportError as e:
            raise HardwareError("camera.source realsense needs pyrealsense2: pip install pyrealsense2") from e
        self._rs = rs
        self._pipeline, self._align, self._scale, self.info = _start(rs, width, height, serial, fps)
        self.clock = FrameClock(self)
        self._rgb, self._depth = ImageRgba8U(width, height), ImageDepth32F(width, height)
        self._frame = self.DeclareAbstractState(AbstractValue.Make((self._rgb, self._depth)))
        self.DeclarePeriodicUnrestrictedUpdateEvent(0.5 / fps, 0.0, self._update)  # twice the frame rate
        self.DeclareAbstractOutputPort("rgb_image", lambda: AbstractValue.Make(ImageRgba8U(width, height)),
                                       lambda c, o: o.set_value(c.get_abstract_state(self._frame).get_value()[0]))
        self.DeclareAbstractOutputPort("depth_image", lambda: AbstractValue.Make(ImageDepth32F(width, height)),
                                       lambda c, o: o.set_value(c.get_abstract_state(self._frame).get_value()[1]))

    def poll(self) -> bool:
        """Takes the newest frame pair if the device has one."""
        frames = self._pipeline.poll_for_frames()
        if not frames:
            return False
        frames = self._align.process(frames)
        color, depth = frames.get_color_frame(), frames.get_depth_frame()
        if not color or not depth:
            return False
        rgb, d = ImageRgba8U(self._rgb.width(), self._rgb.height()), ImageDepth32F(self._rgb.width(), self._rgb.height())
        np.array(rgb.mutable_data, copy=False)[:, :, :3] = np.asanyarray(color.get_data())
        np.array(rgb.mutable_data, copy=False)[:, :, 3] = 255
        np.array(d.mutable_data, copy=False)[:, :, 0] = np.asanyarray(depth.get_data()).astype(np.float32) * self._scale
        self._rgb, self._depth = rgb, d
        self.clock.stamp()
        return True

    def latest(self) -> tuple[np.ndarray, np.ndarray]:
        """The newest frame as arrays: (h, w, 3) uint8 RGB, (h, w) depth [m]."""
        return (np.array(self._rgb.data, copy=True)[:, :, :3], np.array(self._depth.data, copy=True)[:, :, 0])

    def _update(self, context, state):
        self.poll()
        state.get_mutable_abstract_state(self._frame).set_value((self._rgb, self._depth))
