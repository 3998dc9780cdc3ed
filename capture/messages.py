"""Message types: every sample carries its capture time, its clock and its sequence number.

The time contract (``docs/architecture.md``):

* Host time is the host's monotonic clock (``time.monotonic_ns()``), integer nanoseconds.
* A video frame's time is the middle of its exposure.
* An audio block's time is the time of its first sample; the audio timeline is the sample
  index, mapped to host time by a fitted clock model in ``sync/``, never by arrival stamps.
* Nothing is stamped ``index / fps``.

A :class:`Stamp` therefore keeps three clocks apart: the device's own time
(``t_device_ns``), the host time the device or its SDK claims for the same instant, where it
gives one (``t_host_ns``), and when the message reached our process (``t_arrival_ns``).
The synchroniser fits device time to host time from these pairs.

Arrays are made read-only on construction so a message can be shared between threads and
consumers without copies; a consumer that wants to draw on an image copies it.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

NS_PER_S = 1_000_000_000


def exact_div(numerator: int, denominator: int) -> int:
    """``numerator // denominator``, raising if it does not divide exactly.

    Used for derived constants (samples per hop, frames per chunk) so that a rate change
    that breaks an assumption fails loudly instead of rounding.
    """
    q, r = divmod(numerator, denominator)
    if r:
        raise ValueError(f"{numerator} is not a multiple of {denominator}")
    return q


class Exposure(enum.Enum):
    """Which instant of an exposure a timestamp names (depthai's CameraExposureOffset)."""

    START = "start"
    MIDDLE = "middle"
    END = "end"


@dataclass(frozen=True, slots=True)
class Stamp:
    """When and where a sample was taken.

    Attributes:
        t_device_ns: the sample's time on the device's own clock (mid-exposure for video,
            first sample for audio), nanoseconds.
        seq: the device's sequence number for this stream; gaps mean dropped samples.
        clock_id: which clock ``t_device_ns`` is on, e.g. ``"oak:1844301041C7D90F00:device"``
            or ``"sim:camera"``; two streams with the same id share a clock.
        t_arrival_ns: host monotonic time at which the driver received the message.
        t_host_ns: the host monotonic time the device (or its SDK) reports for the same
            instant, or ``None`` where it reports none. depthai's ``getTimestamp()`` and
            PortAudio's ``inputBufferAdcTime`` are of this kind: already on the host clock,
            but jittery.
    """

    t_device_ns: int
    seq: int
    clock_id: str
    t_arrival_ns: int
    t_host_ns: int | None = None

    def __post_init__(self) -> None:
        if self.seq < 0:
            raise ValueError(f"sequence number must be >= 0, got {self.seq}")


def _readonly(a: npt.NDArray[Any]) -> npt.NDArray[Any]:
    a.flags.writeable = False
    return a


@dataclass(frozen=True, slots=True)
class VideoFrame:
    """One colour frame, stamped at the middle of its exposure.

    At least one of ``image`` (BGR, H x W x 3, uint8) and ``jpeg`` (the encoded frame, as an
    OAK's on-device MJPEG encoder hands it over) is present. ``bgr()`` decodes on demand.
    """

    stamp: Stamp
    width: int
    height: int
    image: npt.NDArray[np.uint8] | None = None
    jpeg: bytes | None = None
    exposure_us: int = 0
    stamp_at: Exposure = Exposure.MIDDLE

    def __post_init__(self) -> None:
        if self.image is None and self.jpeg is None:
            raise ValueError("a VideoFrame needs an image or a JPEG")
        if self.image is not None:
            if self.image.shape != (self.height, self.width, 3) or self.image.dtype != np.uint8:
                raise ValueError(
                    f"image must be {self.height}x{self.width}x3 uint8, "
                    f"got {self.image.shape} {self.image.dtype}"
                )
            _readonly(self.image)
        if self.stamp_at is not Exposure.MIDDLE:
            raise ValueError("avrig stamps video at mid-exposure; convert before building a frame")

    def bgr(self) -> npt.NDArray[np.uint8]:
        """The frame as a BGR array, decoding the JPEG if that is all there is."""
        if self.image is not None:
            return self.image
        import cv2  # lazily: capture/ stays importable without OpenCV

        assert self.jpeg is not None
        img = cv2.imdecode(np.frombuffer(self.jpeg, np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"frame {self.stamp.seq}: JPEG does not decode")
        return _readonly(img)


@dataclass(frozen=True, slots=True)
class DepthFrame:
    """One depth frame in millimetres (uint16, 0 = no measurement), registered to RGB.

    ``depth_mm`` has the RGB camera's geometry when ``registered`` is true (the OAK's
    StereoDepth ``setDepthAlign(CAM_A)``); its intrinsics are the RGB calibration scaled to
    the depth frame's size.
    """

    stamp: Stamp
    depth_mm: npt.NDArray[np.uint16]
    exposure_us: int = 0
    registered: bool = True

    def __post_init__(self) -> None:
        if self.depth_mm.ndim != 2 or self.depth_mm.dtype != np.uint16:
            raise ValueError(
                f"depth must be a 2-D uint16 array, got {self.depth_mm.shape} {self.depth_mm.dtype}"
            )
        _readonly(self.depth_mm)

    @property
    def width(self) -> int:
        return int(self.depth_mm.shape[1])

    @property
    def height(self) -> int:
        return int(self.depth_mm.shape[0])


@dataclass(frozen=True, slots=True)
class AudioBlock:
    """A block of mono int16 samples; its stamp is the time of its first sample.

    ``first_sample`` is the index of the first sample since the stream opened: it is the
    audio timeline. A block after an overflow (samples lost in the driver) has
    ``overflow=True`` and its ``first_sample`` skips ahead by the number lost when known.
    """

    stamp: Stamp
    samples: npt.NDArray[np.int16]
    rate_hz: int
    first_sample: int
    overflow: bool = False

    def __post_init__(self) -> None:
        if self.samples.ndim != 1 or self.samples.dtype != np.int16:
            raise ValueError(
                f"audio must be 1-D int16 (mono), got {self.samples.shape} {self.samples.dtype}"
            )
        if self.rate_hz <= 0:
            raise ValueError(f"rate_hz must be positive, got {self.rate_hz}")
        _readonly(self.samples)

    @property
    def n_samples(self) -> int:
        return int(self.samples.shape[0])


@dataclass(frozen=True, slots=True)
class CameraMode:
    """The streams a camera delivers: what was asked for, or what a device granted.

    ``has_depth`` is False for a colour-only camera (a webcam): it delivers no
    :class:`DepthFrame`, and its depth fields are 0.
    """

    rgb_width: int = 1280
    rgb_height: int = 720
    rgb_fps: float = 60.0
    depth_width: int = 640
    depth_height: int = 400
    depth_fps: float = 30.0
    has_depth: bool = True

    def __post_init__(self) -> None:
        sizes = ("rgb_width", "rgb_height") + (
            ("depth_width", "depth_height") if self.has_depth else ()
        )
        for name in sizes:
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive")
        if not 0 < self.rgb_fps <= 240 or (self.has_depth and not 0 < self.depth_fps <= 120):
            raise ValueError(f"unsupported frame rates {self.rgb_fps}/{self.depth_fps} fps")


@dataclass(frozen=True, slots=True)
class AudioMode:
    """What a microphone delivers: mono int16 at ``rate_hz``, in blocks of ``block_frames``."""

    rate_hz: int = 16_000
    block_frames: int = 160
    channels: int = 1

    def __post_init__(self) -> None:
        if self.rate_hz <= 0 or self.block_frames <= 0:
            raise ValueError("rate_hz and block_frames must be positive")
        if self.channels != 1:
            raise ValueError("avrig captures mono audio (channels=1)")


@dataclass(frozen=True, slots=True)
class CameraCalibration:
    """Pinhole intrinsics of the RGB camera at ``width`` x ``height``, in pixels.

    Depth is registered to RGB, so this is the calibration of both streams (scale with
    :meth:`scaled` for a depth frame of another size).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = ()
    distortion_model: str = "plumb_bob"

    @property
    def K(self) -> npt.NDArray[np.float64]:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, width: int, height: int) -> CameraCalibration:
        """The same camera at another resolution (same field of view)."""
        sx, sy = width / self.width, height / self.height
        return CameraCalibration(
            width=width,
            height=height,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            distortion=self.distortion,
            distortion_model=self.distortion_model,
        )


@dataclass(frozen=True, slots=True)
class DeviceInfo:
    """What a backend says about the device it opened (or found)."""

    backend: str
    name: str
    serial: str = ""
    details: dict[str, str] = field(default_factory=dict)


CameraMessage = VideoFrame | DepthFrame
