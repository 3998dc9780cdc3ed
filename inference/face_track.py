"""Face tracking for the network's input: a stable square box per frame and its 128x128 grey crop.

The same code makes the crops of the training set (``inference`` dataset builder) and of live
inference, so the network sees the same framing in both. Stages per frame, in data-flow order:

1. grey + downscale: BGR -> grey at full size (the crop's source), and a working copy
   ``work_width_px`` wide where detection and tracking run (cheap: about 4x fewer pixels);
2. detect, rarely: on the first frame, every ``redetect_every_frames`` frames, and when
   tracking is weak. OpenCV's Haar frontal-face cascade by default (it ships with OpenCV;
   tens of ms even on the working copy, so it must be rare), or MediaPipe's Face Landmarker
   (``detector="mediapipe"``, through :class:`fitting.landmarks.MediaPipeLandmarks`);
3. track, every frame: pyramidal Lucas-Kanade optical flow of corner features inside the
   box, checked forwards-backwards, and a robust similarity (shift + scale) fitted to them
   moves the box. A periodic detection that agrees with the tracked box only nudges it
   (``detect_pull``), so re-detection does not make the box jump;
4. smooth: a One-Euro filter on the box centre and side (little lag when moving, almost no
   jitter when still);
5. crop: an affine warp of the full-size grey image, sub-pixel, so a box that moves by
   0.3 px moves the crop by 0.3 px; parts of the box outside the image repeat the edge
   pixels (the box stays square and the face stays centred at the image edges).

Crop framing: a square whose side is ``box_scale`` times the detected face's width, centred
``box_shift_down`` of the side below the detection's centre. The Haar box runs from about
the eyebrows to just below the mouth; x1.6 and 0.06 down take in the chin and the brows
with margin, and a little hair and background, the framing the network is trained on.
For MediaPipe the box is fitted to the 68 landmarks (jaw line to brows) the same way.

Face lost: ``found=False``; the last box (and its crop) is kept for ``lost_hold_frames``
frames, then ``box`` and ``crop`` are None. While lost, the detector runs every
``lost_detect_every_frames`` frames.
"""

from __future__ import annotations

import importlib
import math
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

import numpy as np
import numpy.typing as npt

from capture.errors import ConfigError, MissingBackend

CROP_PX = 128
_OPENCV_LOCK = threading.Lock()
_OPENCV_WAIT_S = 10.0


def opencv() -> ModuleType:
    """The ``cv2`` package, fully loaded, whichever thread imported it first.

    OpenCV's loader (``cv2/__init__.py``) takes the package out of ``sys.modules``, imports
    the native extension under the same name, and only then puts the package back and adds
    its Python submodules (``cv2.data``, the Haar cascades' folder). A second thread that
    imports cv2 in that window (the replay thread decoding its first JPEG while the tracker
    starts) is handed the native extension: it has the functions but no ``cv2.data``, hence
    "module 'cv2' has no attribute 'data'" once in a few runs. The window closes when the
    first import puts the package back, after which another import waits on the module lock
    until the loader is done; so: import again until the package is the one we get.

    Raises:
        MissingBackend: OpenCV is not installed, or its loader never finishes.
    """
    with _OPENCV_LOCK:
        deadline = time.monotonic() + _OPENCV_WAIT_S
        while True:
            try:
                cv2 = importlib.import_module("cv2")
            except ImportError as e:
                raise MissingBackend(
                    "opencv", hint=f"pip install opencv-contrib-python-headless ({e})"
                ) from None
            if hasattr(cv2, "data") and sys.modules.get("cv2") is cv2:
                return cv2
            if time.monotonic() > deadline:
                raise MissingBackend(
                    "opencv",
                    hint="cv2 did not finish loading (no cv2.data): reinstall "
                    "opencv-contrib-python-headless.",
                )
            time.sleep(0.001)


Box = tuple[float, float, float, float]  # x0, y0, x1, y1 in full-size pixels
DETECTORS = ("haar", "mediapipe")


@dataclass(frozen=True)
class FaceTrackConfig:
    """How to find, follow and frame the face.

    Raises:
        ConfigError: a value out of range or an unknown detector.
    """

    crop_px: int = CROP_PX
    detector: str = "haar"
    mediapipe_model: Path | None = None
    work_width_px: int = 320
    redetect_every_frames: int = 60
    lost_detect_every_frames: int = 3
    lost_hold_frames: int = 5
    misses_before_lost: int = 2
    min_face_frac: float = 0.12  # smallest face the detector looks for, of the image height
    box_scale: float = 1.6
    box_shift_down: float = 0.06
    detect_pull: float = 0.25
    max_features: int = 60
    min_features: int = 10
    fb_error_px: float = 1.0  # forward-backward error allowed, in working-copy pixels
    min_cutoff_hz: float = 1.5  # One-Euro filter: cut-off when still
    beta: float = 0.05  # One-Euro filter: how fast the cut-off rises with speed (per px/s)

    def __post_init__(self) -> None:
        if self.detector not in DETECTORS:
            raise ConfigError(
                f"unknown face detector {self.detector!r}", hint=f"Use one of {DETECTORS}."
            )
        checks = {
            "crop_px": 16 <= self.crop_px <= 1024,
            "work_width_px": 80 <= self.work_width_px <= 4096,
            "redetect_every_frames": self.redetect_every_frames >= 1,
            "lost_detect_every_frames": self.lost_detect_every_frames >= 1,
            "lost_hold_frames": self.lost_hold_frames >= 0,
            "misses_before_lost": self.misses_before_lost >= 1,
            "min_face_frac": 0.02 <= self.min_face_frac <= 1.0,
            "box_scale": 1.0 <= self.box_scale <= 4.0,
            "box_shift_down": -0.5 <= self.box_shift_down <= 0.5,
            "detect_pull": 0.0 <= self.detect_pull <= 1.0,
            "features": 4 <= self.min_features <= self.max_features,
            "fb_error_px": self.fb_error_px > 0,
            "min_cutoff_hz": self.min_cutoff_hz > 0,
            "beta": self.beta >= 0,
        }
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise ConfigError(
                f"FaceTrackConfig values out of range: {', '.join(bad)}",
                hint="See inference/face_track.py for the ranges.",
            )


@dataclass(frozen=True, eq=False)
class Track:
    """The tracker's result for one frame.

    Attributes:
        t_host_ns: the frame's host time.
        box: square crop box (x0, y0, x1, y1), full-size pixels, float; None when lost for
            longer than ``lost_hold_frames``.
        crop: (crop_px, crop_px) uint8 grey crop of ``box``; None with it.
        found: the face is tracked in this frame.
        lost_for_frames: frames since the face was last tracked (0 while found).
        detected: the detector ran on this frame (for timing and tests).
    """

    t_host_ns: int
    box: Box | None
    crop: npt.NDArray[np.uint8] | None
    found: bool
    lost_for_frames: int
    detected: bool = False


def square_box(cx: float, cy: float, side: float) -> Box:
    h = side / 2.0
    return (cx - h, cy - h, cx + h, cy + h)


def crop_box(
    grey: npt.NDArray[np.uint8], box: Box, crop_px: int = CROP_PX
) -> npt.NDArray[np.uint8]:
    """The ``crop_px`` square grey crop of ``box`` (sub-pixel; outside the image the edge
    pixels repeat). Downscaling beyond 2x goes through an image pyramid first, so the crop
    is not aliased."""
    import cv2

    x0, y0, x1, _ = box
    side = x1 - x0
    src = grey
    level_scale = 1.0
    # Halve the image while the warp would still shrink by more than 2x (anti-aliasing).
    while side / level_scale > 2.0 * crop_px and min(src.shape) >= 2 * crop_px:
        src = cv2.pyrDown(src)
        level_scale *= 2.0
    s = crop_px / (side / level_scale)
    # Pixel centres: output pixel (i + 0.5) maps to input (x0 + (i + 0.5) / s') - 0.5.
    tx = -(x0 / level_scale) * s + 0.5 * s - 0.5
    ty = -(y0 / level_scale) * s + 0.5 * s - 0.5
    m = np.array([[s, 0.0, tx], [0.0, s, ty]])
    return cv2.warpAffine(
        src, m, (crop_px, crop_px), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )


def jitter_box(
    box: Box, rng: np.random.Generator, shift_frac: float = 0.05, scale_frac: float = 0.05
) -> Box:
    """A randomly shifted and scaled copy of a square box, for training-time augmentation:
    the centre moves by up to ``shift_frac`` of the side in x and y, the side by a factor in
    ``[1 - scale_frac, 1 + scale_frac]`` (uniform), so the network learns to tolerate the
    tracker's framing error."""
    x0, y0, x1, y1 = box
    side = x1 - x0
    cx, cy = (x0 + x1) / 2.0, (y0 + y1) / 2.0
    dx, dy = rng.uniform(-shift_frac, shift_frac, size=2) * side
    k = rng.uniform(1.0 - scale_frac, 1.0 + scale_frac)
    return square_box(cx + dx, cy + dy, side * k)


class _OneEuro:
    """One-Euro filter (Casiez et al., CHI 2012) on a vector, time in seconds."""

    def __init__(self, min_cutoff_hz: float, beta: float, d_cutoff_hz: float = 1.0) -> None:
        self.min_cutoff = min_cutoff_hz
        self.beta = beta
        self.d_cutoff = d_cutoff_hz
        self.x: npt.NDArray[np.float64] | None = None
        self.dx = np.zeros(0)
        self.t_s = 0.0

    @staticmethod
    def _alpha(cutoff_hz: float, dt_s: float) -> float:
        tau = 1.0 / (2.0 * math.pi * cutoff_hz)
        return 1.0 / (1.0 + tau / dt_s)

    def reset(self, x: npt.NDArray[np.float64], t_s: float) -> None:
        self.x = x.astype(np.float64).copy()
        self.dx = np.zeros_like(self.x)
        self.t_s = t_s

    def __call__(self, x: npt.NDArray[np.float64], t_s: float) -> npt.NDArray[np.float64]:
        if self.x is None:
            self.reset(x, t_s)
            assert self.x is not None
            return self.x.copy()
        dt = max(t_s - self.t_s, 1e-4)
        self.t_s = t_s
        dx = (x - self.x) / dt
        a_d = self._alpha(self.d_cutoff, dt)
        self.dx = a_d * dx + (1.0 - a_d) * self.dx
        cutoff = self.min_cutoff + self.beta * np.abs(self.dx)
        a = 1.0 / (1.0 + 1.0 / (2.0 * math.pi * cutoff * dt))
        self.x = a * x + (1.0 - a) * self.x
        return self.x.copy()


class FaceTracker:
    """Follows one face through a video and frames it for the network.

    ``update`` must see the frames in order; one tracker per video stream.

    Raises:
        ConfigError: a bad config.
        MissingBackend: ``detector="mediapipe"`` without the mediapipe package.
        fitting.landmarks.LandmarkError: ``detector="mediapipe"`` without its model file.
    """

    def __init__(self, config: FaceTrackConfig | None = None) -> None:
        cv2 = opencv()
        self.config = config if config is not None else FaceTrackConfig()
        self._cv2 = cv2
        self._haar = None
        self._mediapipe = None
        if self.config.detector == "mediapipe":
            from fitting.landmarks import MediaPipeLandmarks

            self._mediapipe = MediaPipeLandmarks(self.config.mediapipe_model, video=False)
        else:
            path = Path(cv2.data.haarcascades) / "haarcascade_frontalface_default.xml"
            self._haar = cv2.CascadeClassifier(str(path))
            if self._haar.empty():
                raise MissingBackend(
                    "opencv haar cascade",
                    hint=f"{path} is missing: reinstall opencv-contrib-python-headless.",
                )
        self._filter = _OneEuro(self.config.min_cutoff_hz, self.config.beta)
        self.reset()

    def reset(self) -> None:
        """Forget the face (a new take or a cut in the video)."""
        self._raw: npt.NDArray[np.float64] | None = None  # cx, cy, side (full-size px)
        self._box: Box | None = None  # the last output box
        self._prev_work: npt.NDArray[np.uint8] | None = None
        self._points: npt.NDArray[np.float32] | None = None  # (N, 1, 2) working-copy px
        self._since_detect = 0
        self._misses = 0
        self._lost_for = 0
        self._frames = 0
        self.n_detections = 0
        self._filter.x = None

    def close(self) -> None:
        if self._mediapipe is not None:
            self._mediapipe.close()

    def __enter__(self) -> FaceTracker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- detection ------------------------------------------------------------------------

    def _detect(
        self, bgr: npt.NDArray[np.uint8], work: npt.NDArray[np.uint8], scale: float, t_ms: int
    ) -> npt.NDArray[np.float64] | None:
        """(cx, cy, side) of the crop box around the detected face (full-size px), or None.
        With several faces, the one nearest the current box (else the largest) wins."""
        cfg = self.config
        faces: list[tuple[float, float, float]] = []  # cx, cy, width, full-size px
        if self._mediapipe is not None:
            if bgr.ndim == 2:
                bgr = self._cv2.cvtColor(bgr, self._cv2.COLOR_GRAY2BGR)
            lm = self._mediapipe.detect(bgr, t_ms)
            if lm is not None:
                p = lm.points_px
                lo, hi = p.min(axis=0), p.max(axis=0)
                # 68 points span jaw line to brows: fit a Haar-like box (brows to mouth)
                # to them so box_scale means the same framing for both detectors.
                width = float(hi[0] - lo[0]) / 1.15
                faces.append(((lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0 - 0.12 * width, width))
        else:
            assert self._haar is not None
            min_px = max(20, int(cfg.min_face_frac * work.shape[0]))
            found = self._haar.detectMultiScale(
                work, scaleFactor=1.1, minNeighbors=5, minSize=(min_px, min_px)
            )
            for x, y, w, h in np.asarray(found).reshape(-1, 4):
                faces.append(((x + w / 2.0) / scale, (y + h / 2.0) / scale, w / scale))
        self.n_detections += 1
        if not faces:
            return None
        if self._raw is not None:
            cx, cy = self._raw[0], self._raw[1]
            best = min(faces, key=lambda f: (f[0] - cx) ** 2 + (f[1] - cy) ** 2)
        else:
            best = max(faces, key=lambda f: f[2])
        side = cfg.box_scale * best[2]
        return np.array([best[0], best[1] + cfg.box_shift_down * side, side])

    # -- tracking -------------------------------------------------------------------------

    def _seed(
        self, work: npt.NDArray[np.uint8], raw: npt.NDArray[np.float64], scale: float
    ) -> None:
        """Corner features inside the inner part of the box (the face, not the background)."""
        cv2 = self._cv2
        cx, cy, side = raw * scale
        mask = np.zeros_like(work)
        half = 0.3 * side
        x0, y0 = int(max(0, cx - half)), int(max(0, cy - half))
        x1, y1 = int(min(work.shape[1], cx + half)), int(min(work.shape[0], cy + half))
        if x1 - x0 < 4 or y1 - y0 < 4:
            self._points = None
            return
        mask[y0:y1, x0:x1] = 255
        pts = cv2.goodFeaturesToTrack(
            work, self.config.max_features, qualityLevel=0.01, minDistance=3, mask=mask
        )
        self._points = None if pts is None else pts.astype(np.float32)

    def _flow(self, work: npt.NDArray[np.uint8], scale: float) -> npt.NDArray[np.float64] | None:
        """The raw box moved by the optical flow of its features, or None when the flow is
        too weak to trust (too few features survive the forward-backward check)."""
        cv2 = self._cv2
        cfg = self.config
        if self._points is None or self._prev_work is None or self._raw is None:
            return None
        p0 = self._points
        lk = dict(winSize=(15, 15), maxLevel=2)
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(self._prev_work, work, p0, None, **lk)
        if p1 is None:
            return None
        p0r, st2, _ = cv2.calcOpticalFlowPyrLK(work, self._prev_work, p1, None, **lk)
        fb = np.linalg.norm((p0 - p0r).reshape(-1, 2), axis=1)
        good = (st1.reshape(-1) == 1) & (st2.reshape(-1) == 1) & (fb < cfg.fb_error_px)
        if good.sum() < cfg.min_features:
            return None
        a, b = p0[good].reshape(-1, 2), p1[good].reshape(-1, 2)
        m, inliers = cv2.estimateAffinePartial2D(a, b, method=cv2.RANSAC, ransacReprojThreshold=1.0)
        if m is None or inliers is None or int(inliers.sum()) < cfg.min_features:
            return None
        s = math.hypot(m[0, 0], m[1, 0])
        keep = inliers.reshape(-1).astype(bool)
        self._points = b[keep].reshape(-1, 1, 2).astype(np.float32)
        cx, cy, side = self._raw
        c = m @ np.array([cx * scale, cy * scale, 1.0]) / scale
        return np.array([c[0], c[1], side * s])

    # -- per frame ------------------------------------------------------------------------

    def update(self, bgr: npt.NDArray[np.uint8], t_host_ns: int) -> Track:
        """Track the face in one frame (BGR uint8, or already grey) at host time ``t_host_ns``."""
        cv2 = self._cv2
        cfg = self.config
        grey = bgr if bgr.ndim == 2 else cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
        h, w = grey.shape
        scale = min(1.0, cfg.work_width_px / w)
        work = (
            grey
            if scale == 1.0
            else cv2.resize(
                grey, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA
            )
        )
        self._frames += 1
        t_s = t_host_ns / 1e9

        tracked = self._flow(work, scale) if self._lost_for == 0 else None
        self._since_detect += 1
        due = (
            self._raw is None or tracked is None or self._since_detect >= cfg.redetect_every_frames
        )
        if self._lost_for > 0:
            due = (self._lost_for % cfg.lost_detect_every_frames) == 0 or self._raw is None
        detected = None
        ran_detector = False
        if due:
            ran_detector = True
            self._since_detect = 0
            detected = self._detect(bgr, work, scale, t_host_ns // 1_000_000)

        raw: npt.NDArray[np.float64] | None
        reseed = False
        if tracked is not None and detected is not None:
            # Agreeing detection: pull the tracked box part-way (drift correction without a
            # jump). Disagreeing (another place or size): trust the detector.
            if _overlap(tracked, detected) > 0.5:
                raw = tracked + cfg.detect_pull * (detected - tracked)
            else:
                raw = detected
                self._filter.x = None
            reseed = True
            self._misses = 0
        elif tracked is not None:
            raw = tracked
            if ran_detector:
                self._misses += 1
                if self._misses >= cfg.misses_before_lost:
                    raw = None  # the flow follows something the detector no longer sees
            if (
                raw is not None
                and self._points is not None
                and len(self._points) < 2 * cfg.min_features
            ):
                reseed = True
        elif detected is not None:
            raw = detected
            if self._lost_for > 0 or self._raw is None:
                self._filter.x = None
            reseed = True
            self._misses = 0
        else:
            raw = None

        self._prev_work = work
        if raw is None:
            self._raw = None if self._lost_for >= cfg.lost_hold_frames else self._raw
            self._points = None
            self._misses = 0
            self._lost_for += 1
            if self._lost_for > cfg.lost_hold_frames:
                self._box = None
            box = self._box
            crop = None if box is None else crop_box(grey, box, cfg.crop_px)
            return Track(t_host_ns, box, crop, False, self._lost_for, ran_detector)

        self._raw = raw
        self._lost_for = 0
        if reseed:
            self._seed(work, raw, scale)
        smooth = self._filter(raw, t_s)
        # The centre stays inside the image; the square may extend past its edges (padded).
        cx = float(np.clip(smooth[0], 0, w - 1))
        cy = float(np.clip(smooth[1], 0, h - 1))
        side = float(np.clip(smooth[2], 16.0, 2.0 * max(w, h)))
        self._box = square_box(cx, cy, side)
        return Track(
            t_host_ns, self._box, crop_box(grey, self._box, cfg.crop_px), True, 0, ran_detector
        )


def _overlap(a: npt.NDArray[np.float64], b: npt.NDArray[np.float64]) -> float:
    """Intersection over union of two (cx, cy, side) squares."""
    ax0, ay0, ax1, ay1 = square_box(*a)
    bx0, by0, bx1, by1 = square_box(*b)
    iw = max(0.0, min(ax1, bx1) - max(ax0, bx0))
    ih = max(0.0, min(ay1, by1) - max(ay0, by0))
    inter = iw * ih
    union = a[2] ** 2 + b[2] ** 2 - inter
    return float(inter / union) if union > 0 else 0.0
