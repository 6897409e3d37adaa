"""The camera's frames over LCM (Drake's `lcmt_image_array`: a colour image
and a depth image aligned to it, as a RealSense driver or the simulated
cell sends them), each checked where it is decoded.

Drake's `LcmImageArrayToImages` does this decode, but it cannot refuse a
message: bytes that do not decode throw inside `AdvanceTo` (the run then
ends with no hold), and Drake 1.51's copies a quarter of an uncompressed
32-bit depth image. Here a frame that does not decode, lacks a colour or a
depth image, has another size than the scenario's camera, or whose data
do not fill it is a `CAMERA_MESSAGE_INVALID` fault, named with the
channel; the station's `robot.fault` carries it, the arms hold and the run
stops `camera_message_invalid`.
"""

from __future__ import annotations

import time
import zlib

import cv2
import drake
import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.manipulation import kIiwaLcmStatusPeriod
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import ImageDepth32F, ImageRgba8U

from shaping.cell.signals import RobotFault

_IMG = drake.lcmt_image
_COLOUR = {_IMG.PIXEL_FORMAT_RGBA: (4, None), _IMG.PIXEL_FORMAT_RGB: (3, None),
           _IMG.PIXEL_FORMAT_BGRA: (4, cv2.COLOR_BGRA2RGBA), _IMG.PIXEL_FORMAT_BGR: (3, cv2.COLOR_BGR2RGB)}
_DEPTH = {_IMG.CHANNEL_TYPE_UINT16: (np.dtype("<u2"), 1e-3), _IMG.CHANNEL_TYPE_FLOAT32: (np.dtype("<f4"), 1.0)}


class FrameError(ValueError):
    """Why a camera message is not a frame."""


def _pixels(image, channels: int, dtype: np.dtype, what: str) -> np.ndarray:
    """An lcmt_image's pixels as (height, width, channels) of dtype."""
    if image.bigendian and dtype.itemsize > 1:
        raise FrameError(f"the {what} image is big-endian")
    data = bytes(image.data)
    method = image.compression_method
    if method == _IMG.COMPRESSION_METHOD_ZLIB:
        try:
            data = zlib.decompress(data)
        except zlib.error as e:
            raise FrameError(f"the {what} image's zlib data do not decompress ({e})") from None
    elif method in (_IMG.COMPRESSION_METHOD_PNG, _IMG.COMPRESSION_METHOD_JPEG):
        flag = cv2.IMREAD_UNCHANGED
        out = cv2.imdecode(np.frombuffer(data, np.uint8), flag)
        if out is None:
            raise FrameError(f"the {what} image's PNG/JPEG data do not decode")
        out = out.reshape(out.shape[0], out.shape[1], -1)
        if out.shape != (image.height, image.width, channels) or out.dtype != dtype.newbyteorder("="):
            raise FrameError(f"the {what} image decodes to {out.shape} {out.dtype}, its header says "
                             f"{image.height}x{image.width}x{channels} {dtype}")
        return out
    elif method != _IMG.COMPRESSION_METHOD_NOT_COMPRESSED:
        raise FrameError(f"the {what} image's compression method {method} is not one we read")
    row = image.width * channels * dtype.itemsize
    stride = image.row_stride or row
    if stride < row or len(data) < stride * image.height:
        raise FrameError(f"the {what} image's {len(data)} bytes do not fill {image.width}x{image.height} pixels "
                         f"of {channels * dtype.itemsize} bytes (row stride {stride})")
    rows = np.frombuffer(data, np.uint8, count=stride * image.height).reshape(image.height, stride)[:, :row]
    return rows.copy().view(dtype).reshape(image.height, image.width, channels)


def decode_frame(data: bytes, width: int, height: int, depth_16u_offset_mm: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """An lcmt_image_array's colour image (h, w, 4) uint8 RGBA and depth
    (h, w) float32 in metres (0 where there is no reading: a non-finite
    float depth too); FrameError (module doc) when it is not one.
    `depth_16u_offset_mm`: added to every 16-bit reading of the millimetres
    (camera.depth_16u_rounding: 0.5 where the sender truncated them, as
    Drake's RgbdSensor does)."""
    try:
        msg = drake.lcmt_image_array.decode(data)
    except Exception as e:  # the generated decoder raises ValueError, struct.error, ...
        raise FrameError(f"a message of {len(data)} bytes that does not decode as lcmt_image_array "
                         f"({type(e).__name__}: {e})") from None
    colour = next((im for im in msg.images if im.pixel_format in _COLOUR), None)
    depth = next((im for im in msg.images if im.pixel_format == _IMG.PIXEL_FORMAT_DEPTH), None)
    if colour is None or depth is None:
        raise FrameError(f"a frame of {msg.num_images} images needs a colour (RGB, RGBA, BGR or BGRA) and a "
                         f"depth image; it has pixel formats {[im.pixel_format for im in msg.images]}")
    for im, what in ((colour, "colour"), (depth, "depth")):
        if (im.width, im.height) != (width, height):
            raise FrameError(f"the {what} image is {im.width}x{im.height}; the scenario's camera is {width}x{height}")
    if colour.channel_type != _IMG.CHANNEL_TYPE_UINT8:
        raise FrameError(f"the colour image's channel type {colour.channel_type} is not 8-bit")
    if depth.channel_type not in _DEPTH:
        raise FrameError(f"the depth image's channel type {depth.channel_type} is not 16-bit (mm) or float (m)")
    channels, convert = _COLOUR[colour.pixel_format]
    rgb = _pixels(colour, channels, np.dtype(np.uint8), "colour")
    if convert is not None:
        rgb = cv2.cvtColor(rgb, convert).reshape(height, width, channels)
    rgba = np.concatenate([rgb, np.full((height, width, 1), 255, np.uint8)], axis=2) if channels == 3 else rgb
    dtype, scale = _DEPTH[depth.channel_type]
    z = _pixels(depth, 1, dtype, "depth")[:, :, 0].astype(np.float32)
    if depth.channel_type == _IMG.CHANNEL_TYPE_UINT16 and depth_16u_offset_mm:
        z[z > 0] += np.float32(depth_16u_offset_mm)  # (0: no return)
    z *= np.float32(scale)
    z[~np.isfinite(z)] = 0.0
    if (z < 0).any():
        raise FrameError(f"the depth image has negative depths (down to {float(z.min()):.3f} m)")
    return np.ascontiguousarray(rgba), z


class FrameMonitor:
    """Every camera message on a bus and channel, decoded and checked where
    it arrives (`decode_frame`): the last few good frames by number
    (`frame(n)`), how many (`count`), when the last arrived (`last`,
    monotonic; `age()`), and the first fault (`fault`, `detail`), after
    which nothing more is believed."""

    KEEP = 4  # frames kept: a context a few frames old still reads its own

    def __init__(self, lcm, channel: str, width: int, height: int, depth_16u_offset_mm: float = 0.0):
        self.channel, self.width, self.height = channel, width, height
        self.depth_16u_offset_mm = float(depth_16u_offset_mm)  # (decode_frame)
        self.count, self.last = 0, -np.inf
        self.fault, self.detail = RobotFault.NONE, ""
        # the arms' status monitor (set by the station): each frame's arrival is stamped on the robot's
        # clock too (`arrived_robot_utime`), so that the FrameGate judges a frame's age on it
        self.robot_clock = None
        self.arrived_robot_utime = None
        self._frames: dict[int, tuple] = {}
        self._lcm = lcm
        lcm.Subscribe(channel, self._on_message)

    def age(self) -> float:
        self._lcm.HandleSubscriptions(0)
        return time.monotonic() - self.last

    def frame(self, n: int) -> tuple[ImageRgba8U, ImageDepth32F]:
        """Frame number n (1, 2, ...; 0: an empty frame) as Drake images."""
        if n in self._frames:
            return self._frames[n]
        w, h = self.width, self.height
        if n == 0 or not self._frames:
            return ImageRgba8U(w, h), ImageDepth32F(w, h)
        return self._frames[max(self._frames)]

    def _on_message(self, data: bytes) -> None:
        if self.fault != RobotFault.NONE:
            return
        try:
            rgba, depth = decode_frame(data, self.width, self.height, self.depth_16u_offset_mm)
        except FrameError as e:
            self.fault, self.detail = RobotFault.CAMERA_MESSAGE_INVALID, f"camera frames on {self.channel}: {e}"
            return
        rgb_img, depth_img = ImageRgba8U(self.width, self.height), ImageDepth32F(self.width, self.height)
        np.array(rgb_img.mutable_data, copy=False)[:] = rgba
        np.array(depth_img.mutable_data, copy=False)[:, :, 0] = depth
        self.count += 1
        self._frames[self.count] = (rgb_img, depth_img)
        self._frames.pop(self.count - self.KEEP, None)
        self.last = time.monotonic()
        self.arrived_robot_utime = self.robot_clock.utime if self.robot_clock is not None else None


class CameraInput(LeafSystem):
    """The camera's latest good frame as the station's images, and the
    monitor's fault. The state holds which frame (its number, taken every
    5 ms and at initialization) and the fault; the frames' pixels stay in
    the FrameMonitor (a Drake update would copy images held in the state at
    every tick).

    .. pydrake_system::

        name: CameraInput
        output_ports:
        - rgb_image
        - depth_image
        - fault
    """

    def __init__(self, monitor: FrameMonitor, period: float = kIiwaLcmStatusPeriod):
        super().__init__()
        self._monitor = monitor
        w, h = monitor.width, monitor.height
        self._state = self.DeclareDiscreteState(2)  # [frame number, fault]
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._take)
        self.DeclareInitializationDiscreteUpdateEvent(self._take)

        def number(c) -> int:
            return int(c.get_discrete_state(self._state).value()[0])

        self.DeclareAbstractOutputPort("rgb_image", lambda: AbstractValue.Make(ImageRgba8U(w, h)),
                                       lambda c, o: o.set_value(monitor.frame(number(c))[0]),
                                       prerequisites_of_calc={self.xd_ticket()})
        self.DeclareAbstractOutputPort("depth_image", lambda: AbstractValue.Make(ImageDepth32F(w, h)),
                                       lambda c, o: o.set_value(monitor.frame(number(c))[1]),
                                       prerequisites_of_calc={self.xd_ticket()})
        self.DeclareAbstractOutputPort("fault", lambda: AbstractValue.Make(RobotFault.NONE),
                                       lambda c, o: o.set_value(RobotFault(int(c.get_discrete_state(
                                           self._state).value()[1]))), prerequisites_of_calc={self.xd_ticket()})

    @property
    def clock(self) -> FrameMonitor:
        return self._monitor

    def _take(self, context, discrete_state) -> None:
        discrete_state.get_mutable_vector(self._state).SetFromVector([self._monitor.count, int(self._monitor.fault)])
