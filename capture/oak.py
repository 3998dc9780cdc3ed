"""OAK-D driver (depthai 3.x): RGB at mid-exposure, depth registered to RGB, on-device MJPEG.

Read in data-flow order:

1. :class:`OakConfig` says what to ask of the camera.
2. Conversions (:func:`timedelta_to_ns`, :func:`stamp_from_frame`,
   :func:`video_frame_from_encoded`, :func:`video_frame_from_image`,
   :func:`depth_frame_from_imgframe`, :class:`SequenceCounter`, :class:`RgbPairer`) turn
   depthai messages into avrig's messages. They take real depthai objects but no device, so
   the unit tests drive them from a host-only ``dai.Pipeline(False)``.
3. Checks (:func:`check_usb_link`, :func:`check_mode`, :func:`calibration_from_handler`,
   :func:`translate_error`) decide, from values a device reports, whether to go on.
4. :class:`OakStreams` reads a set of depthai output queues in arrival order; it is the part
   of the live path that does not need hardware.
5. :class:`OakCamera` finds the device, builds and starts the pipeline graph, checks what the
   device granted and hands reading to :class:`OakStreams`.

Time: depthai stamps a camera frame at the *end* of its exposure; ``getTimestamp(offset)``
and ``getTimestampDevice(offset)`` move the stamp to START (``end - exposure``) or MIDDLE
(``end - exposure // 2``, whole microseconds, so an odd exposure lands half a microsecond
after the true middle). ``getTimestamp`` is already on the host's steady clock
(``time.monotonic``); ``getTimestampDevice`` is the raw device clock. The Python binding hands
both over as ``datetime.timedelta``, i.e. microsecond resolution: the ns values here are exact
multiples of 1000, converted with integer arithmetic (a float ``total_seconds() * 1e9`` is
already off by nanoseconds once the host clock has run for a few weeks).

depthai is imported lazily here and nowhere else. ``DEPTHAI_TELEMETRY`` is set to ``0`` before
the import, which otherwise looks up a telemetry host. Device discovery broadcasts on the
network (UDP port 11491), so nothing in this module searches for a device at import or from the
conversion and check functions: only :meth:`OakCamera.open` does.
"""

from __future__ import annotations

import collections
import datetime as dt
import logging
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from capture.errors import (
    AvrigError,
    ConfigError,
    DeviceBusy,
    DeviceDisconnected,
    DeviceNotFound,
    DevicePermissionDenied,
    DeviceTimeout,
    MissingBackend,
    ModeMismatch,
    UsbLinkTooSlow,
)
from capture.messages import (
    CameraCalibration,
    CameraMessage,
    CameraMode,
    DepthFrame,
    DeviceInfo,
    Stamp,
    VideoFrame,
)
from capture.protocols import OpenCloseContext

if TYPE_CHECKING:
    import depthai as dai

    from capture.protocols import RGBDCamera

log = logging.getLogger(__name__)

OAK_USB_VENDOR_ID = 0x03E7
"""Luxonis/Movidius USB vendor id; the product id changes while the device boots."""

USB2_BUDGET_MBYTES_S = 30.0
"""What XLink carries over a USB2 High-Speed link in practice, MB/s (480 Mbit/s nominal)."""

USB1_BUDGET_MBYTES_S = 1.0
"""USB 1.x Full Speed (12 Mbit/s): too slow for any stream."""

JPEG_BYTES_PER_PIXEL = 0.3
"""Conservative size of one MJPEG frame per pixel at quality 90-95 on a detailed scene."""

NV12_BYTES_PER_PIXEL = 1.5
DEPTH_BYTES_PER_PIXEL = 2

STEREO_PRESETS = (
    "DEFAULT",
    "FACE",
    "HIGH_DETAIL",
    "ROBOTICS",
    "FAST_ACCURACY",
    "FAST_DENSITY",
    "DENSITY",
    "ACCURACY",
)

NOT_FOUND_HINT = "Check the cable and udev rules, then run `avrig devices`."
UDEV_HINT = (
    'Install the udev rule: echo \'SUBSYSTEM=="usb", ATTRS{idVendor}=="03e7", MODE="0666"\' '
    "| sudo tee /etc/udev/rules.d/80-movidius.rules && sudo udevadm control --reload-rules "
    "&& sudo udevadm trigger; then unplug and replug the OAK."
)
BUSY_HINT = (
    "Close the other program that uses the OAK (another avrig, depthai viewer, a ROS node), "
    "or pick another camera with its device id; then run `avrig devices`."
)
DISCONNECTED_HINT = (
    "Check the USB cable and port (a USB3 cable straight into the computer, no passive hub), "
    "and the camera's power; then open the camera again."
)


# --------------------------------------------------------------------------------------------
# 1. What to ask of the camera


@dataclass(frozen=True, slots=True)
class OakConfig:
    """What :class:`OakCamera` asks of an OAK-D.

    Attributes:
        rgb_width, rgb_height, rgb_fps: the colour stream from ``rgb_socket`` (CAM_A), scaled
            to this size by the device's ISP. A host too slow for 1280x720 (the live path
            decodes and tracks every frame; bench/bench_oak_size.py) asks for 640x360.
        depth_width, depth_height, depth_fps: the stereo pair's resolution and rate; the depth
            output has this size and is registered to the RGB camera (``setDepthAlign``).
        rgb_socket: the board socket of the colour camera ("CAM_A").
        record_jpeg: encode RGB on the device (VideoEncoder, MJPEG) and hand over the JPEG
            bytes as they are: what a recording stores.
        live_frames: also hand over the unencoded frames (NV12 on the link, BGR here), for
            live use without decoding; pairs with the JPEG of the same sequence number.
        jpeg_quality: MJPEG quality, 1-100.
        stereo_preset: a ``dai.node.StereoDepth.PresetMode`` name ("FACE" for a face at
            arm's length).
        device_id: the device id (mxid, e.g. "1844301041C7D90F00") or name ("1.3", an IP) of
            the OAK to open; ``None`` takes the first one found.
        search_timeout_s: how long to look for a device.
        open_timeout_s: how long to wait, after starting, for the first frames (the granted
            mode is read from them).
        queue_size: depth of each host-side output queue; a full queue drops the oldest
            frame (a sequence gap), it never blocks the device.
        allow_usb2: on a USB2 link, drop to a mode USB2 carries (see
            :func:`usb2_fallback`) instead of raising :class:`UsbLinkTooSlow`.
        fps_tolerance: relative difference between asked and granted fps accepted.
    """

    rgb_width: int = 1280
    rgb_height: int = 720
    rgb_fps: float = 60.0
    depth_width: int = 640
    depth_height: int = 400
    depth_fps: float = 30.0
    rgb_socket: str = "CAM_A"
    record_jpeg: bool = True
    live_frames: bool = False
    jpeg_quality: int = 92
    stereo_preset: str = "FACE"
    device_id: str | None = None
    search_timeout_s: float = 5.0
    open_timeout_s: float = 5.0
    queue_size: int = 8
    allow_usb2: bool = False
    fps_tolerance: float = 0.02

    def __post_init__(self) -> None:
        try:
            self.mode  # noqa: B018 - CameraMode validates sizes and rates
        except ValueError as e:
            raise ConfigError(str(e), hint="Pick sizes > 0 and rates the sensors offer.") from e
        if not (self.record_jpeg or self.live_frames):
            raise ConfigError(
                "OakConfig asks for no RGB output.", hint="Set record_jpeg or live_frames."
            )
        if not 1 <= self.jpeg_quality <= 100:
            raise ConfigError(
                f"jpeg_quality {self.jpeg_quality} is out of range.", hint="Use 1-100."
            )
        if self.stereo_preset not in STEREO_PRESETS:
            raise ConfigError(
                f"Unknown stereo preset {self.stereo_preset!r}.",
                hint=f"Use one of {', '.join(STEREO_PRESETS)}.",
            )
        if self.rgb_socket not in ("CAM_A", "CAM_B", "CAM_C", "CAM_D"):
            raise ConfigError(
                f"Unknown board socket {self.rgb_socket!r}.", hint="Use CAM_A (the OAK-D's RGB)."
            )
        for name in ("search_timeout_s", "open_timeout_s", "fps_tolerance"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"{name} must be positive.", hint="Use a value > 0.")
        if self.queue_size < 1:
            raise ConfigError("queue_size must be at least 1.", hint="Use 4-16.")
        if self.rgb_width % 2 or self.rgb_height % 2:
            raise ConfigError(
                f"RGB size {self.rgb_width}x{self.rgb_height} is odd.",
                hint="NV12 and the MJPEG encoder need even sizes, e.g. 1280x720.",
            )

    @property
    def mode(self) -> CameraMode:
        """The mode this config asks for."""
        return CameraMode(
            rgb_width=self.rgb_width,
            rgb_height=self.rgb_height,
            rgb_fps=self.rgb_fps,
            depth_width=self.depth_width,
            depth_height=self.depth_height,
            depth_fps=self.depth_fps,
        )


# --------------------------------------------------------------------------------------------
# depthai, lazily


def require_depthai() -> None:
    """Import depthai once, with telemetry off.

    Call it before any ``import depthai`` in this module's functions: the import there then
    only binds the already loaded module (and keeps mypy's view of depthai's stubs).

    Raises:
        MissingBackend: depthai is not installed (or its native library does not load).
    """
    os.environ.setdefault("DEPTHAI_TELEMETRY", "0")
    try:
        import depthai  # noqa: F401
    except ImportError as e:
        raise MissingBackend("depthai", hint="pip install depthai") from e


# --------------------------------------------------------------------------------------------
# 2. Conversions: depthai messages -> avrig messages


def timedelta_to_ns(td: dt.timedelta) -> int:
    """A ``datetime.timedelta`` as integer nanoseconds, exactly (no float on the way)."""
    return ((td.days * 86_400 + td.seconds) * 1_000_000 + td.microseconds) * 1_000


def stamp_from_frame(frame: dai.ImgFrame, *, clock_id: str, t_arrival_ns: int) -> Stamp:
    """The mid-exposure :class:`Stamp` of a depthai frame.

    ``t_host_ns`` is depthai's host-synced time (host steady clock = ``time.monotonic``),
    ``t_device_ns`` the device's own monotonic clock, both at ``CameraExposureOffset.MIDDLE``.
    """
    require_depthai()
    import depthai as dai

    middle = dai.CameraExposureOffset.MIDDLE
    return Stamp(
        # depthai's stub lists only the no-argument overload; the binding takes the offset.
        t_device_ns=timedelta_to_ns(frame.getTimestampDevice(middle)),  # type: ignore[call-arg]
        seq=int(frame.getSequenceNum()),
        clock_id=clock_id,
        t_arrival_ns=t_arrival_ns,
        t_host_ns=timedelta_to_ns(frame.getTimestamp(middle)),
    )


def exposure_us(frame: dai.ImgFrame) -> int:
    """The frame's exposure time in whole microseconds (depthai keeps it in microseconds)."""
    return timedelta_to_ns(frame.getExposureTime()) // 1_000


def video_frame_from_encoded(
    msg: dai.EncodedFrame | dai.ImgFrame,
    *,
    clock_id: str,
    t_arrival_ns: int,
    width: int | None = None,
    height: int | None = None,
) -> VideoFrame:
    """A JPEG :class:`VideoFrame` from the MJPEG encoder's output, bytes kept as they are.

    ``VideoEncoder.out`` gives a ``dai.EncodedFrame`` (which knows its size; its timestamps
    take no exposure offset, so they are read from ``getImgFrameMeta()``);
    ``VideoEncoder.bitstream`` gives a ``dai.ImgFrame`` of type BITSTREAM, which does not know
    its size: pass ``width`` and ``height``.

    Raises:
        ModeMismatch: the frame is not JPEG (an H.264/H.265 encoder, or an unencoded frame).
    """
    require_depthai()
    import depthai as dai

    if isinstance(msg, dai.EncodedFrame):
        if msg.getProfile() != dai.EncodedFrame.Profile.JPEG:
            raise ModeMismatch(
                f"The encoder sent {msg.getProfile().name}, not JPEG.",
                hint="Build the VideoEncoder with Profile.MJPEG.",
            )
        meta = msg.getImgFrameMeta()
        w, h = int(msg.getWidth()), int(msg.getHeight())
    else:
        if msg.getType() != dai.ImgFrame.Type.BITSTREAM:
            raise ModeMismatch(
                f"Expected an encoded (BITSTREAM) frame, got {msg.getType().name}.",
                hint="Link VideoEncoder.out or .bitstream to the JPEG queue.",
            )
        meta = msg
        w, h = int(msg.getWidth()), int(msg.getHeight())
        if w <= 0 or h <= 0:
            if width is None or height is None:
                raise ValueError("a BITSTREAM ImgFrame carries no size: pass width and height")
            w, h = width, height
    jpeg = bytes(msg.getData())
    if jpeg[:2] != b"\xff\xd8":
        raise ModeMismatch(
            f"Frame {meta.getSequenceNum()} does not start with a JPEG marker.",
            hint="Build the VideoEncoder with Profile.MJPEG.",
        )
    return VideoFrame(
        stamp=stamp_from_frame(meta, clock_id=clock_id, t_arrival_ns=t_arrival_ns),
        width=w,
        height=h,
        jpeg=jpeg,
        exposure_us=exposure_us(meta),
    )


def video_frame_from_image(
    frame: dai.ImgFrame, *, clock_id: str, t_arrival_ns: int, jpeg: bytes | None = None
) -> VideoFrame:
    """A BGR :class:`VideoFrame` from an unencoded frame (NV12, BGR888i, ...).

    ``getCvFrame`` converts any colour type depthai knows to BGR (NV12 through OpenCV).
    ``jpeg``, when given, is the encoder's JPEG of the same frame.

    Raises:
        ModeMismatch: the frame is not a colour image (RAW16 depth, a bitstream).
    """
    require_depthai()
    import depthai as dai

    t = dai.ImgFrame.Type
    colour = (t.NV12, t.NV21, t.BGR888i, t.RGB888i, t.BGR888p, t.RGB888p, t.YUV420p, t.YUV422i)
    if frame.getType() not in colour:
        raise ModeMismatch(
            f"Expected a colour frame, got {frame.getType().name}.",
            hint="Request the RGB output as NV12 or BGR888i.",
        )
    image = np.ascontiguousarray(frame.getCvFrame(), dtype=np.uint8)
    return VideoFrame(
        stamp=stamp_from_frame(frame, clock_id=clock_id, t_arrival_ns=t_arrival_ns),
        width=int(frame.getWidth()),
        height=int(frame.getHeight()),
        image=image,
        jpeg=jpeg,
        exposure_us=exposure_us(frame),
    )


DEPTH_UNIT_TO_MM = {"MILLIMETER": 1, "CENTIMETER": 10, "METER": 1000}
"""Integer factors from a StereoDepth ``LengthUnit`` to millimetres (uint16 stays exact)."""


def depth_frame_from_imgframe(
    frame: dai.ImgFrame,
    *,
    clock_id: str,
    t_arrival_ns: int,
    depth_unit: str = "MILLIMETER",
    registered: bool = True,
) -> DepthFrame:
    """A :class:`DepthFrame` in millimetres from StereoDepth's ``depth`` output.

    The ``depth`` output is RAW16 in the StereoDepth config's depth unit (millimetres unless
    someone changed ``setDepthUnit``); ``disparity`` is RAW8 (or RAW16 with subpixel) in
    disparity steps, not a distance: only ``depth`` may come here. Values that would not fit
    in uint16 after scaling to millimetres become 0 (no measurement).

    Raises:
        ModeMismatch: the frame is not RAW16 (a disparity map, a colour frame).
        ConfigError: ``depth_unit`` has no exact millimetre factor.
    """
    require_depthai()
    import depthai as dai

    if frame.getType() != dai.ImgFrame.Type.RAW16:
        raise ModeMismatch(
            f"Depth frame {frame.getSequenceNum()} is {frame.getType().name}, not RAW16 depth.",
            hint="Link StereoDepth.depth (not .disparity) to the depth queue.",
        )
    factor = DEPTH_UNIT_TO_MM.get(depth_unit)
    if factor is None:
        raise ConfigError(
            f"Depth unit {depth_unit} has no exact millimetre factor.",
            hint="Set the StereoDepth depth unit to MILLIMETER.",
        )
    raw = np.asarray(frame.getFrame())
    if raw.dtype != np.uint16 or raw.shape != (frame.getHeight(), frame.getWidth()):
        raise ModeMismatch(
            f"Depth frame {frame.getSequenceNum()} has shape {raw.shape} {raw.dtype}, "
            f"expected {frame.getHeight()}x{frame.getWidth()} uint16.",
            hint="Link StereoDepth.depth to the depth queue.",
        )
    if factor == 1:
        depth_mm = np.array(raw, dtype=np.uint16, copy=True)
    else:
        wide = raw.astype(np.uint32) * factor
        wide[wide > np.iinfo(np.uint16).max] = 0
        depth_mm = wide.astype(np.uint16)
    return DepthFrame(
        stamp=stamp_from_frame(frame, clock_id=clock_id, t_arrival_ns=t_arrival_ns),
        depth_mm=depth_mm,
        exposure_us=exposure_us(frame),
        registered=registered,
    )


@dataclass(slots=True)
class SequenceCounter:
    """Counts what a stream's device sequence numbers say was lost.

    ``missing`` is the number of sequence numbers skipped (frames the device made that never
    reached us: a full queue, a busy link); ``out_of_order`` counts numbers at or below the
    last one seen (a reordering or a device restart), which are not counted as missing.
    """

    received: int = 0
    missing: int = 0
    out_of_order: int = 0
    last_seq: int | None = None

    def update(self, seq: int) -> int:
        """Record ``seq``; return how many numbers were skipped just before it."""
        self.received += 1
        gap = 0
        if self.last_seq is not None:
            if seq > self.last_seq:
                gap = seq - self.last_seq - 1
                self.missing += gap
            else:
                self.out_of_order += 1
                return 0
        self.last_seq = seq
        return gap


@dataclass(slots=True)
class RgbPairer:
    """Joins the unencoded frame and the JPEG of the same sequence number into one frame.

    Both come from the same ISP frame, so they share the sequence number and timestamps. Each
    queue is first-in first-out, so once one side has delivered sequence number ``s``, it
    will never deliver an older one: a frame of the other side older than ``s`` (waiting, or
    arriving late) lost its partner to a full queue and goes out alone. So does a half with
    more than ``max_pending`` frames of its own side waiting behind it. ``unpaired`` counts
    those.
    """

    max_pending: int = 8
    unpaired: int = 0
    _images: dict[int, VideoFrame] = field(default_factory=dict)
    _jpegs: dict[int, VideoFrame] = field(default_factory=dict)
    _last_seq: dict[bool, int] = field(default_factory=dict)  # by side: is_image

    def add(self, frame: VideoFrame) -> list[VideoFrame]:
        """Add one half; return the frames that are complete (or given up on), oldest first."""
        seq = frame.stamp.seq
        is_image = frame.image is not None
        mine, other = (self._images, self._jpegs) if is_image else (self._jpegs, self._images)
        out: list[VideoFrame] = []
        partner = other.pop(seq, None)
        if partner is not None:
            image_half, jpeg_half = (frame, partner) if is_image else (partner, frame)
            out.append(replace(image_half, jpeg=jpeg_half.jpeg))
        elif self._last_seq.get(not is_image, -1) > seq:
            out.append(frame)  # the other side is already past this frame: no partner coming
            self.unpaired += 1
        else:
            mine[seq] = frame
        self._last_seq[is_image] = max(seq, self._last_seq.get(is_image, -1))
        for orphan in [s for s in other if s < seq]:
            out.append(other.pop(orphan))
            self.unpaired += 1
        while len(mine) > self.max_pending:
            out.append(mine.pop(min(mine)))
            self.unpaired += 1
        out.sort(key=lambda f: f.stamp.seq)
        return out


# --------------------------------------------------------------------------------------------
# 3. Checks on what the device reports


def link_demand_mbytes_s(cfg: OakConfig) -> dict[str, float]:
    """Estimated bytes per second each stream needs on the USB link, MB/s (1e6 bytes)."""
    rgb_px = cfg.rgb_width * cfg.rgb_height
    demand: dict[str, float] = {}
    if cfg.record_jpeg:
        demand["rgb MJPEG"] = rgb_px * JPEG_BYTES_PER_PIXEL * cfg.rgb_fps / 1e6
    if cfg.live_frames:
        demand["rgb NV12 (live_frames)"] = rgb_px * NV12_BYTES_PER_PIXEL * cfg.rgb_fps / 1e6
    demand["depth"] = (
        cfg.depth_width * cfg.depth_height * DEPTH_BYTES_PER_PIXEL * cfg.depth_fps / 1e6
    )
    return demand


def usb2_fallback(cfg: OakConfig) -> OakConfig:
    """The mode a USB2 link can carry: RGB at 30 fps, no unencoded frames (decode the JPEG)."""
    return replace(
        cfg,
        rgb_fps=min(cfg.rgb_fps, 30.0),
        live_frames=False,
        record_jpeg=True,
        allow_usb2=False,
    )


def _describe(demand: Mapping[str, float]) -> str:
    return ", ".join(f"{name} {mb:.1f} MB/s" for name, mb in demand.items())


def check_usb_link(speed: dai.UsbSpeed, cfg: OakConfig) -> OakConfig:
    """The config to open with on a link of ``speed`` (``device.getUsbSpeed()``).

    USB3 (SUPER, SUPER_PLUS) and links that report no USB speed (UNKNOWN: PoE models) carry
    the config as it is. A USB2 (HIGH) link carries about :data:`USB2_BUDGET_MBYTES_S`; when
    the config needs more, this raises, or with ``allow_usb2`` returns :func:`usb2_fallback`'s
    config. USB 1 (FULL, LOW) carries nothing useful.

    Raises:
        UsbLinkTooSlow: the streams do not fit the link (and the fallback was not allowed or
            does not fit either); the message names what does not fit.
    """
    name = speed.name
    if name in ("SUPER", "SUPER_PLUS", "UNKNOWN"):
        return cfg
    budget = USB2_BUDGET_MBYTES_S if name == "HIGH" else USB1_BUDGET_MBYTES_S
    label = "USB2 (480 Mbit/s)" if name == "HIGH" else f"USB 1 ({name})"
    demand = link_demand_mbytes_s(cfg)
    total = sum(demand.values())
    if total <= budget:
        return cfg
    cannot = (
        f"The OAK is on a {label} link, which carries about {budget:.0f} MB/s; "
        f"{cfg.rgb_width}x{cfg.rgb_height} at {cfg.rgb_fps:g} fps + depth "
        f"{cfg.depth_width}x{cfg.depth_height} at {cfg.depth_fps:g} fps needs about "
        f"{total:.0f} MB/s ({_describe(demand)})."
    )
    if name == "HIGH" and cfg.allow_usb2:
        degraded = usb2_fallback(cfg)
        if sum(link_demand_mbytes_s(degraded).values()) <= budget:
            log.warning(
                "%s Falling back to RGB at %g fps without unencoded frames (allow_usb2).",
                cannot,
                degraded.rgb_fps,
            )
            return degraded
    usb3 = "Plug the OAK into a USB3 port (blue, SS) with a USB3 cable, no passive hub"
    if name == "HIGH":
        hint = f"{usb3}, or allow a reduced mode (RGB 30 fps, JPEG only) with allow_usb2."
    else:
        hint = f"{usb3}."
    raise UsbLinkTooSlow(cannot, hint=hint)


def check_mode(asked: CameraMode, granted: CameraMode, *, fps_tolerance: float = 0.02) -> None:
    """Compare what the device granted with what was asked.

    Raises:
        ModeMismatch: a size differs, or a rate differs by more than ``fps_tolerance``
            (relative); the message lists each difference.
    """
    diffs: list[str] = []
    for stream in ("rgb", "depth"):
        aw, ah = getattr(asked, f"{stream}_width"), getattr(asked, f"{stream}_height")
        gw, gh = getattr(granted, f"{stream}_width"), getattr(granted, f"{stream}_height")
        if (aw, ah) != (gw, gh):
            diffs.append(f"{stream} size {gw}x{gh} (asked {aw}x{ah})")
        af, gf = getattr(asked, f"{stream}_fps"), getattr(granted, f"{stream}_fps")
        if abs(gf - af) > fps_tolerance * af:
            diffs.append(f"{stream} {gf:g} fps (asked {af:g})")
    if diffs:
        raise ModeMismatch(
            "The OAK granted another mode: " + "; ".join(diffs) + ".",
            hint=(
                "Ask for a mode the sensors offer (OAK-D: RGB 1280x720 or 1920x1080 at up to "
                "60 fps; stereo 640x400 or 1280x800), check the USB link with `avrig devices`, "
                "and replug the camera if it persists."
            ),
        )


def calibration_from_handler(
    handler: dai.CalibrationHandler, socket: dai.CameraBoardSocket, width: int, height: int
) -> CameraCalibration:
    """The pinhole intrinsics of ``socket`` at ``width`` x ``height`` from the device EEPROM.

    depthai scales the factory intrinsics to the requested size, cropping to its aspect ratio
    from the centre as the Camera node's default CROP resize does. OAK cameras store OpenCV's
    14-coefficient model (k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4 tx ty); when the last six are
    zero it is OpenCV's rational model ("rational_polynomial", 8 numbers), else all 14 are kept
    ("opencv14").

    Raises:
        ModeMismatch: the calibration is not a perspective (pinhole) model.
    """
    require_depthai()
    import depthai as dai

    model = handler.getDistortionModel(socket)
    if model != dai.CameraModel.Perspective:
        raise ModeMismatch(
            f"The {socket.name} calibration is a {model.name} model, not a pinhole camera.",
            hint="Use an OAK-D with the standard (non-fisheye) RGB camera.",
        )
    k = handler.getCameraIntrinsics(socket, width, height)
    coeffs = [float(c) for c in handler.getDistortionCoefficients(socket)]
    if len(coeffs) >= 8 and not any(coeffs[8:]):
        distortion, dist_model = tuple(coeffs[:8]), "rational_polynomial"
    elif len(coeffs) == 5:
        distortion, dist_model = tuple(coeffs), "plumb_bob"
    else:
        distortion, dist_model = tuple(coeffs), "opencv14"
    return CameraCalibration(
        width=width,
        height=height,
        fx=float(k[0][0]),
        fy=float(k[1][1]),
        cx=float(k[0][2]),
        cy=float(k[1][2]),
        distortion=distortion,
        distortion_model=dist_model,
    )


_NOT_FOUND = (
    "no available devices",
    "x_link_device_not_found",
    "cannot find any device",
    "failed to find device",
    "no actual device found",
)
_PERMISSION = ("insufficient_permissions", "insufficient permissions", "permission denied")
_BUSY = ("already_in_use", "already in use", "x_link_already_open", "device is busy")
_TIMEOUT = ("x_link_timeout", "timed out", "timeout")
_DISCONNECTED = (
    "couldn't read data from stream",
    "couldn't write data to stream",
    "communication exception",
    "x_link_error",
    "x_link_communication",
    "messagequeue was closed",
    "device was disconnected",
    "device already closed",
    "connection is closed",
)


def translate_error(
    exc: BaseException, *, device_id: str | None = None, streaming: bool = False
) -> AvrigError:
    """Our error type for a depthai/XLink exception, keeping its message as the detail.

    ``streaming`` says whether the device had been opened: then a broken link or a closed
    queue means the device went away (DeviceDisconnected), and an unknown depthai error is
    treated the same way.
    """
    if isinstance(exc, AvrigError):
        return exc
    text = str(exc).strip() or type(exc).__name__
    low = text.lower()
    which = f"OAK {device_id}" if device_id else "OAK"
    if any(s in low for s in _PERMISSION):
        return DevicePermissionDenied(
            f"No permission to open the {which} (USB vendor 03e7): {text}", hint=UDEV_HINT
        )
    if any(s in low for s in _BUSY):
        return DeviceBusy(f"The {which} is in use by another process: {text}", hint=BUSY_HINT)
    if not streaming and any(s in low for s in _NOT_FOUND):
        if device_id:
            return DeviceNotFound(
                f"No OAK with id or name {device_id!r} found (USB vendor 03e7).",
                hint=NOT_FOUND_HINT,
            )
        return DeviceNotFound("No OAK found (USB vendor 03e7).", hint=NOT_FOUND_HINT)
    if any(s in low for s in _DISCONNECTED) or (streaming and any(s in low for s in _NOT_FOUND)):
        return DeviceDisconnected(f"The {which} went away: {text}", hint=DISCONNECTED_HINT)
    if any(s in low for s in _TIMEOUT):
        return DeviceTimeout(
            f"The {which} did not answer in time: {text}",
            hint="Replug the camera; if it repeats, use a powered USB3 port.",
        )
    if streaming:
        return DeviceDisconnected(
            f"The {which} failed while streaming: {text}", hint=DISCONNECTED_HINT
        )
    return AvrigError(
        f"The {which} could not be opened: {text}",
        hint="Run `avrig devices`, replug the camera and try again; report it if it repeats.",
    )


# --------------------------------------------------------------------------------------------
# 4. Reading depthai queues in arrival order

RGB_JPEG = "rgb_jpeg"
RGB_LIVE = "rgb_live"
DEPTH = "depth"


class OakStreams:
    """Turns depthai output queues into avrig messages, in arrival order.

    ``queues`` maps stream names (:data:`RGB_JPEG`, :data:`RGB_LIVE`, :data:`DEPTH`) to
    ``dai.MessageQueue`` objects: the device's output queues in :class:`OakCamera`, a host-only
    pipeline's in the tests. Each message is stamped ``t_arrival_ns`` when it leaves its
    queue; messages that arrive together are handed out in host-time order. With both RGB
    queues, an image and its JPEG become one :class:`VideoFrame` (see :class:`RgbPairer`;
    ``pair_window`` is its ``max_pending``).
    """

    def __init__(
        self,
        queues: Mapping[str, dai.MessageQueue],
        *,
        clock_id: str,
        rgb_size: tuple[int, int],
        device_id: str | None = None,
        depth_unit: str = "MILLIMETER",
        pair_window: int = 8,
    ) -> None:
        unknown = set(queues) - {RGB_JPEG, RGB_LIVE, DEPTH}
        if unknown:
            raise ValueError(f"unknown stream names {sorted(unknown)}")
        self._queues = dict(queues)
        self.clock_id = clock_id
        self._rgb_size = rgb_size
        self._device_id = device_id
        self._depth_unit = depth_unit
        self._ready: collections.deque[CameraMessage] = collections.deque()
        both = RGB_JPEG in queues and RGB_LIVE in queues
        self._pairer = RgbPairer(max_pending=pair_window) if both else None
        self.counters: dict[str, SequenceCounter] = {name: SequenceCounter() for name in queues}
        self.reported_fps: dict[str, float] = {}

    @property
    def unpaired(self) -> int:
        """RGB frames that went out with only their JPEG or only their image."""
        return self._pairer.unpaired if self._pairer else 0

    def peek(self) -> CameraMessage | None:
        """The next frame :meth:`read` will return, if one is already here."""
        return self._ready[0] if self._ready else None

    def read(self, timeout_s: float) -> CameraMessage:
        """The next frame, waiting up to ``timeout_s``.

        Raises:
            DeviceTimeout: nothing arrived within ``timeout_s``.
            DeviceDisconnected: a queue was closed (the device went away).
        """
        deadline_ns = time.monotonic_ns() + int(timeout_s * 1e9)
        while not self._ready:
            remaining_ns = deadline_ns - time.monotonic_ns()
            if remaining_ns <= 0:
                raise DeviceTimeout(
                    f"No frame from the OAK within {timeout_s:g} s.",
                    hint="Check that the camera is streaming (`avrig devices`) and replug it.",
                )
            self._poll(remaining_ns)
        return self._ready.popleft()

    def granted_mode(self, timeout_s: float) -> CameraMode:
        """The mode the first frames show, waiting up to ``timeout_s`` for two of each kind.

        Sizes are the frames' own; a rate is the one the frames report (``getFps()``, the
        sensor's configured rate), or where they report none, the one their device timestamps
        and sequence numbers show. The frames stay queued for :meth:`read`.

        Raises:
            DeviceTimeout: a stream sent fewer than two frames within ``timeout_s``.
        """
        deadline_ns = time.monotonic_ns() + int(timeout_s * 1e9)
        while True:
            seen: dict[str, list[CameraMessage]] = {"rgb": [], "depth": []}
            for m in self._ready:
                seen["depth" if isinstance(m, DepthFrame) else "rgb"].append(m)
            if all(len(v) >= 2 for v in seen.values()):
                break
            remaining_ns = deadline_ns - time.monotonic_ns()
            if remaining_ns <= 0:
                short = sorted(k for k, v in seen.items() if len(v) < 2)
                raise DeviceTimeout(
                    f"The OAK sent no steady {' or '.join(short)} stream within {timeout_s:g} s.",
                    hint="Replug the camera; check that all three cameras show in `avrig devices`.",
                )
            self._poll(remaining_ns)

        def fps(kind: str) -> float:
            reported = self.reported_fps.get(kind, 0.0)
            if reported > 0:
                return reported
            a, b = seen[kind][0].stamp, seen[kind][-1].stamp
            return (b.seq - a.seq) * 1e9 / max(1, b.t_device_ns - a.t_device_ns)

        rgb, depth = seen["rgb"][0], seen["depth"][0]
        assert isinstance(rgb, VideoFrame) and isinstance(depth, DepthFrame)
        return CameraMode(
            rgb_width=rgb.width,
            rgb_height=rgb.height,
            rgb_fps=fps("rgb"),
            depth_width=depth.width,
            depth_height=depth.height,
            depth_fps=fps("depth"),
        )

    def _poll(self, timeout_ns: int) -> None:
        require_depthai()
        import depthai as dai

        try:
            got = dai.MessageQueue.getAny(
                self._queues, dt.timedelta(microseconds=max(1, timeout_ns // 1_000))
            )
        except dai.MessageQueue.QueueException as e:
            raise translate_error(e, device_id=self._device_id, streaming=True) from e
        except RuntimeError as e:
            raise translate_error(e, device_id=self._device_id, streaming=True) from e
        t_arrival_ns = time.monotonic_ns()
        if not any(m is not None for m in got.values()) and any(
            q.isClosed() for q in self._queues.values()
        ):
            # getAny returns nothing, without an error, once a queue is closed: the pipeline
            # was torn down under us (the device went away)
            raise translate_error(
                RuntimeError("MessageQueue was closed"), device_id=self._device_id, streaming=True
            )
        batch: list[CameraMessage] = []
        for name, msg in got.items():
            if msg is None:
                continue
            batch.extend(self._convert(name, msg, t_arrival_ns))
        batch.sort(key=lambda m: m.stamp.t_host_ns or 0)
        self._ready.extend(batch)

    def _convert(self, name: str, msg: object, t_arrival_ns: int) -> list[CameraMessage]:
        require_depthai()
        import depthai as dai

        clock_id = self.clock_id
        if name == DEPTH:
            if not isinstance(msg, dai.ImgFrame):
                raise ModeMismatch(
                    f"The depth queue sent {type(msg).__name__}.", hint="Link StereoDepth.depth."
                )
            depth = depth_frame_from_imgframe(
                msg, clock_id=clock_id, t_arrival_ns=t_arrival_ns, depth_unit=self._depth_unit
            )
            self._count(DEPTH, depth.stamp.seq, float(msg.getFps()))
            return [depth]
        if name == RGB_JPEG:
            if not isinstance(msg, dai.EncodedFrame | dai.ImgFrame):
                raise ModeMismatch(
                    f"The JPEG queue sent {type(msg).__name__}.", hint="Link VideoEncoder.out."
                )
            w, h = self._rgb_size
            frame = video_frame_from_encoded(
                msg, clock_id=clock_id, t_arrival_ns=t_arrival_ns, width=w, height=h
            )
        else:
            if not isinstance(msg, dai.ImgFrame):
                raise ModeMismatch(
                    f"The live RGB queue sent {type(msg).__name__}.",
                    hint="Link the Camera output to the live queue.",
                )
            frame = video_frame_from_image(msg, clock_id=clock_id, t_arrival_ns=t_arrival_ns)
        self._count(name, frame.stamp.seq, float(msg.getFps()))
        if self._pairer is not None:
            return list(self._pairer.add(frame))
        return [frame]

    def _count(self, name: str, seq: int, reported_fps: float) -> None:
        self.counters[name].update(seq)
        if reported_fps > 0:  # the sensor's configured rate; depthai leaves it <= 0 when unset
            self.reported_fps["depth" if name == DEPTH else "rgb"] = reported_fps


# --------------------------------------------------------------------------------------------
# 5. The device


class OakCamera(OpenCloseContext):
    """An OAK-D as an :class:`~capture.protocols.RGBDCamera`.

    ``open`` finds the device, checks its USB link, builds the depthai v3 graph (Camera nodes
    with ``build``/``requestOutput``, StereoDepth aligned to the RGB camera, a VideoEncoder in
    MJPEG), starts it, waits for the first frames and checks the mode they show against the
    config, and reads the RGB calibration. A failure anywhere in ``open`` releases the device.

    When the device drops off the bus (a bumped cable, a reset), ``read`` raises
    DeviceDisconnected; :meth:`reconnect` then reopens the same device by serial number,
    with the same mode, and says what it saw (an OAK that went away reboots: its device
    clock and sequence numbers start again from zero).

    Raises (from ``open``/``__enter__``): MissingBackend, DeviceNotFound, DeviceBusy,
    DevicePermissionDenied, UsbLinkTooSlow, ModeMismatch, DeviceTimeout. From ``read``:
    DeviceTimeout, DeviceDisconnected.
    """

    def __init__(self, config: OakConfig | None = None) -> None:
        self.config = config or OakConfig()
        self._opened = self.config  # the config actually opened with (USB2 fallback)
        self._device: dai.Device | None = None
        self._pipeline: dai.Pipeline | None = None
        self._streams: OakStreams | None = None
        self._mode: CameraMode | None = None
        self._calibration: CameraCalibration | None = None
        self._info: DeviceInfo | None = None
        self._last: tuple[int, int] | None = None  # (device ns, seq) of the last RGB frame
        self._serial: str | None = None  # of the device opened, to reopen the same one
        self._granted: CameraMode | None = None  # the mode it granted, to ask again

    # -- lifetime -----------------------------------------------------------------------

    def open(self) -> None:
        """Open the device and start streaming (see the class docstring for what is checked).

        Raises:
            MissingBackend: depthai is not installed.
            DeviceNotFound: no OAK (or none with ``device_id``) answered.
            DeviceBusy: the OAK is held by another process.
            DevicePermissionDenied: the udev rule is missing.
            UsbLinkTooSlow: the USB link cannot carry the streams.
            ModeMismatch: the device delivers another size or rate than asked.
            DeviceTimeout: no first frames within ``open_timeout_s``.
        """
        if self._streams is not None:
            return
        self._open(self.config)

    def _open(self, cfg: OakConfig) -> None:
        self._mode = self._calibration = self._info = None
        require_depthai()
        import depthai as dai

        try:
            device = self._connect(cfg)
            self._device = device
            device_id = device.getDeviceId()
            speed = device.getUsbSpeed()
            cfg = check_usb_link(speed, cfg)
            self._opened = cfg
            pipeline = self._make_pipeline(device)
            self._pipeline = pipeline
            queues = self._build_graph(pipeline, cfg)
            pipeline.start()
            self._streams = OakStreams(
                queues,
                clock_id=f"oak:{device_id}:device",
                rgb_size=(cfg.rgb_width, cfg.rgb_height),
                device_id=device_id,
            )
            self._mode = self._streams.granted_mode(cfg.open_timeout_s)
            check_mode(cfg.mode, self._mode, fps_tolerance=cfg.fps_tolerance)
            socket = getattr(dai.CameraBoardSocket, cfg.rgb_socket)
            self._calibration = calibration_from_handler(
                device.readCalibration(), socket, cfg.rgb_width, cfg.rgb_height
            )
            self._info = DeviceInfo(
                backend="oak",
                name=str(device.getDeviceName()),
                serial=device_id,
                details={
                    "usb_speed": speed.name,
                    "product": str(device.getProductName()),
                    "depthai": dai.__version__,
                },
            )
            self._serial, self._granted = device_id, self._mode
        except BaseException as e:
            self.close()
            if isinstance(e, AvrigError | KeyboardInterrupt):
                raise
            if isinstance(e, RuntimeError | dai.MessageQueue.QueueException):
                raise translate_error(e, device_id=cfg.device_id) from e
            raise
        log.info(
            "OAK %s (%s): rgb %dx%d@%g fps, depth %dx%d@%g fps",
            self._info.serial,
            self._info.details["usb_speed"],
            self._mode.rgb_width,
            self._mode.rgb_height,
            self._mode.rgb_fps,
            self._mode.depth_width,
            self._mode.depth_height,
            self._mode.depth_fps,
        )

    def reconnect(self, timeout_s: float) -> str:
        """Reopen the device after it went away: the same serial number, the same mode.

        Returns:
            ``"device reset"`` when its first frames show the device clock or the sequence
            numbers started again (what an OAK does after dropping off the bus: it reboots),
            else ``"reopened"``.

        Raises:
            DeviceNotFound: it is not (yet) back on the bus within ``timeout_s``.
            DeviceBusy, DevicePermissionDenied, UsbLinkTooSlow, DeviceTimeout: as ``open``.
            ModeMismatch: it came back with another mode than before.
            RuntimeError: it was never opened.
        """
        serial = self._serial
        if serial is None:
            raise RuntimeError("OakCamera.reconnect: the camera was never opened")
        before, last = self._granted, self._last
        self.close()
        cfg = replace(
            self._opened,
            device_id=serial,
            search_timeout_s=max(0.1, timeout_s),
        )
        self._open(cfg)
        if before is not None and self._mode is not None:
            try:
                check_mode(before, self._mode, fps_tolerance=cfg.fps_tolerance)
            except ModeMismatch:
                self.close()
                raise
        assert self._streams is not None
        first = self._streams.peek()
        if last is None or first is None:
            return "reopened"
        restarted = first.stamp.t_device_ns < last[0] or first.stamp.seq < last[1]
        return "device reset" if restarted else "reopened"

    @staticmethod
    def _make_pipeline(device: dai.Device) -> dai.Pipeline:
        require_depthai()
        import depthai as dai

        return dai.Pipeline(device)

    def _connect(self, cfg: OakConfig) -> dai.Device:
        """Find and connect to the device ``cfg`` names (the only place that searches).

        Raises:
            DeviceNotFound, DeviceBusy, DevicePermissionDenied.
        """
        require_depthai()
        import depthai as dai

        deadline = time.monotonic() + cfg.search_timeout_s
        try:
            while True:
                if cfg.device_id is not None:
                    found, info = dai.Device.getDeviceByIdOrName(cfg.device_id)
                else:
                    remaining_s = max(0.1, deadline - time.monotonic())
                    found, info = dai.Device.getAnyAvailableDevice(
                        dt.timedelta(seconds=remaining_s)
                    )
                if found or time.monotonic() >= deadline:
                    break
            if not found:
                booted = [
                    d
                    for d in dai.Device.getAllConnectedDevices()
                    if d.state == dai.XLinkDeviceState.X_LINK_BOOTED
                    and cfg.device_id in (None, d.deviceId, d.name)
                ]
                if booted:
                    raise DeviceBusy(
                        f"The OAK {booted[0].deviceId} is already running a pipeline.",
                        hint=BUSY_HINT,
                    )
                raise translate_error(RuntimeError("No available devices"), device_id=cfg.device_id)
            if info.status == dai.XLinkError_t.X_LINK_INSUFFICIENT_PERMISSIONS:
                raise DevicePermissionDenied(
                    f"No permission to open the OAK {info.name or info.deviceId} "
                    "(USB vendor 03e7).",
                    hint=UDEV_HINT,
                )
            return dai.Device(info)
        except RuntimeError as e:
            raise translate_error(e, device_id=cfg.device_id) from e

    @staticmethod
    def _build_graph(pipeline: dai.Pipeline, cfg: OakConfig) -> dict[str, dai.MessageQueue]:
        """The depthai v3 graph; returns the host-side output queues by stream name."""
        require_depthai()
        import depthai as dai

        rgb = pipeline.create(dai.node.Camera).build(
            getattr(dai.CameraBoardSocket, cfg.rgb_socket), sensorFps=cfg.rgb_fps
        )
        # The ISP scales to the asked size on the device (640x360 is a quarter of 1280x720's
        # pixels: bench/bench_oak_size.py). CROP (centre, to the asked aspect) is what
        # calibration_from_handler's intrinsics assume; STRETCH or LETTERBOX would break them.
        rgb_out = rgb.requestOutput(
            (cfg.rgb_width, cfg.rgb_height),
            type=dai.ImgFrame.Type.NV12,
            resizeMode=dai.ImgResizeMode.CROP,
            fps=cfg.rgb_fps,
        )
        queues: dict[str, dai.MessageQueue] = {}
        if cfg.record_jpeg:
            encoder = pipeline.create(dai.node.VideoEncoder).build(
                rgb_out,
                frameRate=cfg.rgb_fps,
                profile=dai.VideoEncoderProperties.Profile.MJPEG,
                quality=cfg.jpeg_quality,
            )
            queues[RGB_JPEG] = encoder.out.createOutputQueue(maxSize=cfg.queue_size, blocking=False)
        if cfg.live_frames:
            queues[RGB_LIVE] = rgb_out.createOutputQueue(maxSize=cfg.queue_size, blocking=False)

        stereo_size = (cfg.depth_width, cfg.depth_height)
        left = pipeline.create(dai.node.Camera).build(
            dai.CameraBoardSocket.CAM_B, sensorFps=cfg.depth_fps
        )
        right = pipeline.create(dai.node.Camera).build(
            dai.CameraBoardSocket.CAM_C, sensorFps=cfg.depth_fps
        )
        stereo = pipeline.create(dai.node.StereoDepth).build(
            left.requestOutput(stereo_size, fps=cfg.depth_fps),
            right.requestOutput(stereo_size, fps=cfg.depth_fps),
            presetMode=getattr(dai.node.StereoDepth.PresetMode, cfg.stereo_preset),
        )
        # Register depth to the RGB camera, so one calibration serves both streams.
        stereo.setDepthAlign(getattr(dai.CameraBoardSocket, cfg.rgb_socket))
        stereo.setOutputSize(cfg.depth_width, cfg.depth_height)
        stereo.setLeftRightCheck(True)
        stereo.initialConfig.setDepthUnit(dai.LengthUnit.MILLIMETER)
        queues[DEPTH] = stereo.depth.createOutputQueue(maxSize=cfg.queue_size, blocking=False)
        return queues

    def close(self) -> None:
        """Stop the pipeline and release the device; safe to call twice or after a failed open."""
        pipeline, device = self._pipeline, self._device
        self._pipeline = self._device = None
        self._streams = None
        if pipeline is not None:
            try:
                pipeline.stop()
            except RuntimeError as e:  # a device that went away cannot be stopped cleanly
                log.debug("pipeline.stop: %s", e)
        if device is not None:
            try:
                device.close()
            except RuntimeError as e:
                log.debug("device.close: %s", e)

    # -- the RGBDCamera interface -------------------------------------------------------

    @property
    def mode(self) -> CameraMode:
        """The mode the device granted (read back from its first frames); before ``open``,
        the mode the config asks for."""
        return self._mode if self._mode is not None else self.config.mode

    @property
    def calibration(self) -> CameraCalibration:
        """RGB intrinsics at the RGB size, from the device; depth is registered to RGB.

        Raises:
            AttributeError: the camera has not been opened (the calibration lives on the
                device), so ``isinstance(camera, RGBDCamera)`` is false until ``open``.
        """
        if self._calibration is None:
            raise AttributeError("OakCamera.calibration is read from the device: open() it first")
        return self._calibration

    @property
    def info(self) -> DeviceInfo:
        """What the opened device says about itself; before ``open``, what the config names."""
        if self._info is not None:
            return self._info
        return DeviceInfo(
            backend="oak", name="OAK-D (not open)", serial=self.config.device_id or ""
        )

    @property
    def opened_config(self) -> OakConfig:
        """The config the device runs with (differs from ``config`` after a USB2 fallback)."""
        return self._opened

    @property
    def counters(self) -> dict[str, SequenceCounter]:
        """Per stream: frames received, sequence numbers missing, out of order."""
        return dict(self._streams.counters) if self._streams is not None else {}

    @property
    def unpaired(self) -> int:
        """RGB frames handed out with only their image or only their JPEG (live_frames)."""
        return self._streams.unpaired if self._streams is not None else 0

    def read(self, timeout_s: float) -> CameraMessage:
        """The next VideoFrame or DepthFrame, in arrival order.

        Raises:
            DeviceTimeout: nothing arrived within ``timeout_s``.
            DeviceDisconnected: the device went away.
        """
        if self._streams is None:
            if self._serial is None:
                raise RuntimeError("OakCamera is not open")
            raise DeviceDisconnected(
                f"The OAK {self._serial} is not open (it went away).",
                hint="Reopen it (the recorder does so by itself) or replug it.",
            )
        msg = self._streams.read(timeout_s)
        if isinstance(msg, VideoFrame):
            self._last = (msg.stamp.t_device_ns, msg.stamp.seq)
        return msg


if TYPE_CHECKING:

    def _satisfies_protocol(camera: OakCamera) -> RGBDCamera:
        return camera  # mypy checks OakCamera against the RGBDCamera protocol here
