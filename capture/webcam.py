"""Webcam driver (any UVC camera through OpenCV; V4L2 on Linux): colour only, no depth.

Read in data-flow order:

1. :class:`WebcamConfig` says what to ask of the camera (or of a video file or pipe that
   stands in for one, as the tests use).
2. :class:`FrameStamper` turns what OpenCV reports for a frame (its arrival, and
   ``CAP_PROP_POS_MSEC``) into avrig's :class:`~capture.messages.Stamp`.
3. :class:`WebcamCamera` opens the device, reads the granted mode from the first frame and
   hands frames over from a reader thread.
4. :func:`list_webcams` lists V4L2 capture devices from sysfs (opens nothing).

Time. On V4L2 OpenCV's ``CAP_PROP_POS_MSEC`` is the dequeued buffer's ``timestamp`` field
(``struct timeval``) in milliseconds, 0 before the first frame (``cap_v4l.cpp``:
``read_frame_v4l2`` keeps ``buf.timestamp``; ``getProperty`` returns ``1000 * tv_sec +
tv_usec / 1000``). The kernel stamps that buffer on CLOCK_MONOTONIC for nearly every driver
(``V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC``; uvcvideo takes it when the first USB packet of the
frame arrives, i.e. at the end of the exposure of the first rows), but OpenCV does not pass
the buffer's flags on, so avrig checks each stamp instead of trusting it: a stamp counts as a
host-clock buffer time when it lies at most ``max_buffer_age_ns`` before the frame's arrival
in this process and not after it. Then the frame's mid-exposure is that stamp minus half the
exposure (``CAP_PROP_EXPOSURE`` read at open, V4L2 units of 100 us, or half a frame interval
when the driver reports none). Otherwise (another OS back end, a file, a pipe, a driver on
another clock) the frame is stamped at its arrival minus ``latency_ns``: a latency the
operator measured, or by default 1.5 frame intervals for a device (an assumption, not a
measurement) and 0 for a file or pipe stand-in.
Which of the two was used (``time_source``: ``v4l2_buffer`` or ``arrival_minus_latency``)
and the latency go into :attr:`WebcamCamera.info` and so into the take's ``avrig.session``
record. Both give a host-clock stamp (``Stamp.t_host_ns``), so the clock model is fitted
from host stamps like the OAK's.

Sequence numbers: OpenCV does not pass V4L2's ``buf.sequence`` on either; with buffer
stamps a frame that comes more than 1.5 frame intervals after the previous one advances the
sequence number by the frames that fit in the gap, so a frame the driver dropped shows as a
sequence gap; without them frames are counted as they arrive.

OpenCV is imported lazily here (it is also the JPEG codec of ``capture.messages``).
"""

from __future__ import annotations

import logging
import math
import os
import queue
import stat
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from capture.errors import (
    AvrigError,
    ConfigError,
    DeviceDisconnected,
    DeviceNotFound,
    DeviceTimeout,
    EndOfStream,
    MissingBackend,
    ModeMismatch,
)
from capture.messages import (
    CameraCalibration,
    CameraMessage,
    CameraMode,
    DeviceInfo,
    Stamp,
    VideoFrame,
)
from capture.protocols import OpenCloseContext

log = logging.getLogger(__name__)

_MS = 1_000_000
_S = 1_000_000_000
NOT_FOUND_HINT = (
    "Check that it is plugged in and free (`v4l2-ctl --list-devices`), then run `avrig devices`."
)
DEFAULT_HFOV_DEG = 70.0
"""Horizontal field of view assumed for the intrinsics of a camera with no calibration (a
typical laptop webcam); the live path does not use them."""


# --------------------------------------------------------------------------------------------
# 1. What to ask of the camera


@dataclass(frozen=True, slots=True)
class WebcamConfig:
    """What :class:`WebcamCamera` asks of a webcam.

    Attributes:
        source: a V4L2 index (``0`` for /dev/video0), a device path, or a video file or pipe
            (FIFO) that stands in for a camera: a file is delivered at its own frame rate
            (its timestamps paced on the host clock), a pipe as fast as its writer writes.
        width, height: the size to ask for; None takes the camera's current mode. Asked
            for and not granted: :class:`ModeMismatch`.
        fps: the rate to ask for; None takes the camera's. A granted rate further than
            ``fps_tolerance`` (relative) from it: :class:`ModeMismatch`.
        fourcc: the pixel format to ask for (``"MJPG"`` lets most UVC cameras reach 30 fps at
            720p over USB2); None keeps the driver's.
        latency_ns: for frames without a host-clock buffer stamp: arrival minus this is the
            mid-exposure (a figure you measured); None assumes 1.5 frame intervals.
        max_buffer_age_ns: how long before its arrival a buffer stamp may lie and still be
            taken as the host-clock capture time.
        open_timeout_s: how long to wait for the first frame.
        queue_frames: frames held for ``read``; a full queue drops the oldest (counted in
            ``dropped``): a slow reader never holds up the camera.
        loop: a file source starts again at its end (a stand-in that never ends).

    Raises:
        ConfigError: a value out of range.
    """

    source: int | str = 0
    width: int | None = None
    height: int | None = None
    fps: float | None = None
    fourcc: str | None = None
    latency_ns: int | None = None
    max_buffer_age_ns: int = 500 * _MS
    open_timeout_s: float = 5.0
    queue_frames: int = 4
    fps_tolerance: float = 0.1
    loop: bool = False

    def __post_init__(self) -> None:
        if (self.width is None) != (self.height is None):
            raise ConfigError("give both width and height, or neither", hint="E.g. 640x480.")
        if self.width is not None and not (self.width > 0 and self.height and self.height > 0):
            raise ConfigError(f"bad size {self.width}x{self.height}", hint="E.g. 640x480.")
        if self.fps is not None and not 0 < self.fps <= 240:
            raise ConfigError(f"fps {self.fps} is out of range", hint="Use 1-240, e.g. 30.")
        if self.fourcc is not None and len(self.fourcc) != 4:
            raise ConfigError(f"fourcc {self.fourcc!r} is not 4 characters", hint="E.g. MJPG.")
        if self.latency_ns is not None and not 0 <= self.latency_ns <= 2 * _S:
            raise ConfigError("latency_ns must be 0..2 s", hint="Or None to assume one.")
        if self.open_timeout_s <= 0 or self.max_buffer_age_ns <= 0 or self.fps_tolerance <= 0:
            raise ConfigError("timeouts, ages and tolerances must be > 0", hint="Use defaults.")
        if self.queue_frames < 1:
            raise ConfigError("queue_frames must be at least 1", hint="Use 4.")

    @property
    def label(self) -> str:
        return f"/dev/video{self.source}" if isinstance(self.source, int) else str(self.source)


def parse_source(text: str) -> int | str:
    """``--camera`` as given: digits are a V4L2 index, anything else a path."""
    return int(text) if text.isdigit() else text


# --------------------------------------------------------------------------------------------
# 2. Stamps


class FrameStamper:
    """Stamps frames from their arrival and OpenCV's ``CAP_PROP_POS_MSEC`` (module docstring).

    The time source is decided on the first frame and kept; a later frame whose buffer stamp
    is implausible is stamped from its arrival and counted in ``n_bad_stamps``.
    """

    def __init__(
        self,
        *,
        clock_label: str,
        fps: float,
        exposure_ns: int | None,
        latency_ns: int | None,
        max_buffer_age_ns: int,
        latency_note: str | None = None,
    ) -> None:
        self.interval_ns = round(_S / fps)
        # unknown exposure: assume the whole frame interval (auto exposure indoors)
        self.exposure_ns = min(exposure_ns or self.interval_ns, self.interval_ns)
        self.latency_ns = latency_ns if latency_ns is not None else self.interval_ns * 3 // 2
        self.latency_note = latency_note or (
            "assumed (1.5 frame intervals)" if latency_ns is None else "given"
        )
        self.max_buffer_age_ns = max_buffer_age_ns
        self.clock_label = clock_label
        self.time_source: str | None = None
        self.n_bad_stamps = 0
        self._seq = -1
        self._last_buffer_ns: int | None = None

    def buffer_ns(self, pos_msec: float, t_arrival_ns: int) -> int | None:
        """The buffer stamp in host ns if it is a plausible CLOCK_MONOTONIC capture time."""
        if not (pos_msec > 0 and math.isfinite(pos_msec)):
            return None
        t = round(pos_msec * _MS)
        return t if t_arrival_ns - self.max_buffer_age_ns <= t <= t_arrival_ns else None

    def stamp(self, pos_msec: float, t_arrival_ns: int) -> Stamp:
        buf = self.buffer_ns(pos_msec, t_arrival_ns)
        if self.time_source is None:
            self.time_source = "v4l2_buffer" if buf is not None else "arrival_minus_latency"
        if self.time_source == "v4l2_buffer" and buf is not None:
            t_mid = buf - self.exposure_ns // 2
            if self._last_buffer_ns is None:
                self._seq += 1
            else:
                gap = buf - self._last_buffer_ns
                self._seq += max(1, round(gap / self.interval_ns)) if gap > 0 else 1
            self._last_buffer_ns = buf
        else:
            if self.time_source == "v4l2_buffer":
                self.n_bad_stamps += 1
            t_mid = t_arrival_ns - self.latency_ns
            self._seq += 1
        return Stamp(
            t_device_ns=t_mid,
            seq=self._seq,
            clock_id=f"webcam:{self.clock_label}:{self.time_source}",
            t_arrival_ns=t_arrival_ns,
            t_host_ns=t_mid,
        )

    def details(self) -> dict[str, str]:
        d = {"time_source": self.time_source or "unknown"}
        if self.time_source == "v4l2_buffer":
            d["exposure_offset_ns"] = str(self.exposure_ns // 2)
        else:
            d["latency_ns"] = str(self.latency_ns)
            d["latency"] = self.latency_note
        return d


# --------------------------------------------------------------------------------------------
# 3. The camera


def _require_cv2() -> Any:
    try:
        import cv2
    except ImportError:
        raise MissingBackend(
            "opencv", hint="pip install opencv-contrib-python-headless (avrig's dependency)"
        ) from None
    return cv2


def _source_kind(source: int | str) -> str:
    """ "device", "file" or "pipe"."""
    if isinstance(source, int) or str(source).startswith("/dev/video"):
        return "device"
    try:
        mode = os.stat(source).st_mode
    except OSError:
        raise DeviceNotFound(f"No camera or file at {source!r}.", hint=NOT_FOUND_HINT) from None
    if stat.S_ISFIFO(mode):
        return "pipe"
    if stat.S_ISCHR(mode):
        return "device"
    return "file"


def default_calibration(
    width: int, height: int, hfov_deg: float = DEFAULT_HFOV_DEG
) -> CameraCalibration:
    """Pinhole intrinsics for a camera without a calibration: ``hfov_deg`` across, square
    pixels, the principal point in the middle."""
    f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    return CameraCalibration(width, height, f, f, (width - 1) / 2.0, (height - 1) / 2.0)


class WebcamCamera(OpenCloseContext):
    """A colour-only camera (``mode.has_depth`` is False): ``read`` returns VideoFrames.

    ``open`` opens the device (V4L2 for an index or /dev/video path), asks for the
    configured mode, reads the first frame (the granted size comes from it, the rate from
    the driver), checks it against what was asked and starts a reader thread that stamps
    each frame as it is dequeued. A failure in ``open`` releases the device.

    Raises (from ``open``/``__enter__``): MissingBackend, DeviceNotFound, ModeMismatch,
    DeviceTimeout. From ``read``: DeviceTimeout, DeviceDisconnected, EndOfStream (a file or
    pipe that ended).
    """

    def __init__(self, config: WebcamConfig | None = None) -> None:
        self.config = config or WebcamConfig()
        self._cap: Any = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._queue: queue.Queue[VideoFrame | BaseException] = queue.Queue(self.config.queue_frames)
        self._mode: CameraMode | None = None
        self._info: DeviceInfo | None = None
        self._stamper: FrameStamper | None = None
        self.dropped = 0
        self.received = 0

    # -- lifetime -----------------------------------------------------------------------

    def open(self) -> None:
        """Open and start streaming (see the class docstring).

        Raises:
            MissingBackend: OpenCV is missing.
            DeviceNotFound: nothing opens at ``source``.
            ModeMismatch: the camera granted another size or rate than asked.
            DeviceTimeout: no first frame within ``open_timeout_s``.
        """
        if self._thread is not None:
            return
        cv2 = _require_cv2()
        cfg = self.config
        kind = _source_kind(cfg.source)
        try:
            api = cv2.CAP_V4L2 if kind == "device" else cv2.CAP_FFMPEG
            cap = cv2.VideoCapture(cfg.source, api)
            self._cap = cap
            if not cap.isOpened():
                raise DeviceNotFound(f"Cannot open the camera {cfg.label}.", hint=NOT_FOUND_HINT)
            if kind == "device":
                self._ask_mode(cv2, cap)
            first = self._grab_first(cv2, cap)
            self._start(cv2, cap, kind, first)
        except BaseException:
            self.close()
            raise

    def _ask_mode(self, cv2: Any, cap: Any) -> None:
        cfg = self.config
        if cfg.fourcc is not None:
            cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*cfg.fourcc))
        if cfg.width is not None and cfg.height is not None:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, cfg.width)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, cfg.height)
        if cfg.fps is not None:
            cap.set(cv2.CAP_PROP_FPS, cfg.fps)

    def _grab_first(self, cv2: Any, cap: Any) -> tuple[npt.NDArray[np.uint8], int, float]:
        """The first frame, its arrival and POS_MSEC (on a helper thread: a camera that
        never delivers must not hang ``open``)."""
        box: list[Any] = []

        def grab() -> None:
            ok = cap.grab()
            t = time.monotonic_ns()
            pos = float(cap.get(cv2.CAP_PROP_POS_MSEC))
            ok2, img = cap.retrieve() if ok else (False, None)
            box.append((ok and ok2, img, t, pos))

        th = threading.Thread(target=grab, name="webcam-open", daemon=True)
        th.start()
        th.join(self.config.open_timeout_s)
        if th.is_alive():
            # still inside grab(): releasing the capture under it could crash OpenCV, so
            # this one is left to the helper thread (it ends when the driver gives up)
            self._cap = None
        if not box:
            raise DeviceTimeout(
                f"{self.config.label} delivered no frame within {self.config.open_timeout_s:g} s.",
                hint="Close other programs using the camera, replug it, then run `avrig devices`.",
            )
        ok, img, t, pos = box[0]
        if not ok or img is None:
            raise DeviceNotFound(
                f"{self.config.label} opened but gave no frame.", hint=NOT_FOUND_HINT
            )
        return np.ascontiguousarray(img, dtype=np.uint8), t, pos

    def _start(
        self, cv2: Any, cap: Any, kind: str, first: tuple[npt.NDArray[np.uint8], int, float]
    ) -> None:
        cfg = self.config
        img, t0, pos0 = first
        h, w = img.shape[:2]
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        if not 0 < fps <= 240:
            fps = cfg.fps or 30.0
        diffs = []
        if cfg.width is not None and (w, h) != (cfg.width, cfg.height):
            diffs.append(f"size {w}x{h} (asked {cfg.width}x{cfg.height})")
        if (
            cfg.fps is not None
            and kind == "device"
            and abs(fps - cfg.fps) > cfg.fps_tolerance * cfg.fps
        ):
            diffs.append(f"{fps:g} fps (asked {cfg.fps:g})")
        if diffs:
            raise ModeMismatch(
                f"{cfg.label} granted another mode: " + "; ".join(diffs) + ".",
                hint="Ask for a mode it lists (`v4l2-ctl -d DEV --list-formats-ext`), or leave "
                "--size/--fps out to take its own.",
            )
        exposure = float(cap.get(cv2.CAP_PROP_EXPOSURE)) if kind == "device" else 0.0
        # V4L2_CID_EXPOSURE_ABSOLUTE is in units of 100 us; other values mean "not reported"
        exposure_ns = round(exposure * 100_000) if exposure > 0 else None
        self._stamper = FrameStamper(
            clock_label=cfg.label,
            fps=fps,
            exposure_ns=exposure_ns,
            latency_ns=cfg.latency_ns if kind == "device" or cfg.latency_ns is not None else 0,
            max_buffer_age_ns=cfg.max_buffer_age_ns,
            latency_note=None
            if kind == "device" or cfg.latency_ns is not None
            else f"0 ({kind} stand-in: stamped as it is read)",
        )
        self._mode = CameraMode(
            rgb_width=w, rgb_height=h, rgb_fps=fps, depth_width=0, depth_height=0,
            depth_fps=0.0, has_depth=False,
        )  # fmt: skip
        self._stop.clear()
        # the first frame is stamped here: the time source is known once open returns (the
        # take's session record is written from ``info`` right after)
        self._put(self._frame(img, self._stamper.stamp(pos0, t0)))
        self._thread = threading.Thread(
            target=self._read_loop,
            args=(cv2, cap, kind, t0 - round(pos0 * _MS)),
            name="webcam-read",
            daemon=True,
        )
        self._thread.start()
        backend = cap.getBackendName() if hasattr(cap, "getBackendName") else "?"
        self._info = DeviceInfo(
            backend="webcam",
            name=cfg.label,
            details={
                "source_kind": kind,
                "opencv_backend": str(backend),
                "opencv": cv2.__version__,
            },
        )
        log.info("webcam %s (%s): %dx%d@%g fps granted", cfg.label, backend, w, h, fps)

    def _read_loop(self, cv2: Any, cap: Any, kind: str, pace_t0: int | None) -> None:
        """Grab, stamp and queue frames until ``close`` (a file: at its own times, from
        ``pace_t0``, the host time of its zero)."""
        stamper = self._stamper
        assert stamper is not None
        try:
            while not self._stop.is_set():
                ok = cap.grab()
                pos = float(cap.get(cv2.CAP_PROP_POS_MSEC))
                if ok and kind == "file" and pace_t0 is not None:
                    # deliver a file at its own presentation times, on the host clock
                    wait = pace_t0 + round(pos * _MS) - time.monotonic_ns()
                    if wait > 0:
                        self._stop.wait(wait / 1e9)
                t = time.monotonic_ns()
                if not ok:
                    if kind == "file" and self.config.loop:
                        cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                        pace_t0 = None
                        continue
                    raise EndOfStream(f"{self.config.label} ended.")
                ok, img = cap.retrieve()
                if not ok or img is None:
                    raise DeviceDisconnected(
                        f"{self.config.label} stopped delivering frames.", hint=NOT_FOUND_HINT
                    )
                if kind == "file" and pace_t0 is None:
                    pace_t0 = t - round(pos * _MS)
                self._put(
                    self._frame(np.ascontiguousarray(img, dtype=np.uint8), stamper.stamp(pos, t))
                )
        except BaseException as e:  # handed to read(): the reader's failure is the caller's
            self._put(
                e
                if isinstance(e, AvrigError)
                else DeviceDisconnected(f"{self.config.label}: {e}", hint=NOT_FOUND_HINT)
            )

    def _frame(self, img: npt.NDArray[np.uint8], st: Stamp) -> VideoFrame:
        if img.ndim == 2:
            img = np.repeat(img[:, :, None], 3, axis=2)
        h, w = img.shape[:2]
        return VideoFrame(stamp=st, width=w, height=h, image=img)

    def _put(self, item: VideoFrame | BaseException) -> None:
        self.received += isinstance(item, VideoFrame)
        while True:
            try:
                self._queue.put_nowait(item)
                return
            except queue.Full:
                try:
                    old = self._queue.get_nowait()
                    if isinstance(old, BaseException):  # never drop the end
                        self._queue.put_nowait(old)
                        return
                    self.dropped += 1
                except queue.Empty:
                    pass

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._cap is not None:
            self._cap.release()
            self._cap = None
        self._queue = queue.Queue(self.config.queue_frames)

    # -- the protocol ---------------------------------------------------------------------

    @property
    def mode(self) -> CameraMode:
        if self._mode is None:
            raise DeviceNotFound("the webcam is not open", hint="Open it first (with camera:).")
        return self._mode

    @property
    def calibration(self) -> CameraCalibration:
        m = self.mode
        return default_calibration(m.rgb_width, m.rgb_height)

    @property
    def info(self) -> DeviceInfo:
        if self._info is None:
            return DeviceInfo(backend="webcam", name=self.config.label)
        details = dict(self._info.details)
        if self._stamper is not None:
            details.update(self._stamper.details())
            details["bad_stamps"] = str(self._stamper.n_bad_stamps)
        details["dropped_by_queue"] = str(self.dropped)
        return DeviceInfo(self._info.backend, self._info.name, self._info.serial, details)

    def read(self, timeout_s: float) -> CameraMessage:
        """The next frame.

        Raises:
            DeviceTimeout: none within ``timeout_s``.
            DeviceDisconnected: the camera stopped delivering.
            EndOfStream: a file or pipe source ended.
        """
        try:
            item = self._queue.get(timeout=timeout_s)
        except queue.Empty:
            raise DeviceTimeout(
                f"{self.config.label} delivered no frame for {timeout_s:g} s.",
                hint="Check the cable, close other programs using it, then run `avrig devices`.",
            ) from None
        if isinstance(item, BaseException):
            self._queue.put_nowait(item)  # every later read ends the same way
            raise item
        return item


# --------------------------------------------------------------------------------------------
# 4. Listing


def list_webcams(sysfs: Path = Path("/sys/class/video4linux")) -> list[dict[str, Any]]:
    """V4L2 video devices from sysfs (name, /dev path, index), without opening them. A UVC
    camera makes two nodes (``index`` 0 captures, 1 carries metadata): only index-0 nodes
    are listed."""
    out: list[dict[str, Any]] = []
    if not sysfs.is_dir():
        return out
    for node in sorted(
        sysfs.glob("video*"), key=lambda p: int(p.name[5:] or 0) if p.name[5:].isdigit() else 0
    ):
        try:
            name = (node / "name").read_text().strip()
            index = (node / "index").read_text().strip() if (node / "index").exists() else "0"
        except OSError:
            continue
        if index != "0":
            continue
        out.append({"device": f"/dev/{node.name}", "index": int(node.name[5:]), "name": name})
    return out


__all__ = [
    "FrameStamper",
    "WebcamCamera",
    "WebcamConfig",
    "default_calibration",
    "list_webcams",
    "parse_source",
]
