"""Recorded media -> the live model: a video file with sound, or a sound file alone.

Stages, in data-flow order (one thread; a file has no deadline):

1. **Probe** (:func:`probe`): PyAV opens the file; it is a video (a video stream, with or
   without sound: MP4, MOV, MKV, WebM) or a sound (WAV, FLAC, MP3, OGG: audio only).
2. **Sound** (:func:`read_sound`): the first audio stream decoded whole and resampled to
   16 kHz mono int16 (libswresample, through ``av.AudioResampler``), with the presentation
   time of its first sample. Its log-mel is the training set's (:func:`inference.features.
   log_mel`: frame ``k`` covers samples ``[160 k, 160 k + 400)``), which the live path's
   streaming log-mel equals frame for frame.
3. **Frames** (:func:`video_frames`): each decoded picture with its presentation time
   (``pts x time_base``, exact) as a BGR array. Colour and sound are aligned by these
   container timestamps: a frame at time ``t`` sits at sample ``(t - t0_audio) x 16 kHz``
   of the sound, as the live path places a frame through the audio clock model. For a
   sound alone, frames are the output grid ``t0 + k / fps`` (``fps`` of the config): no
   picture is stamped, they are the times the face is asked for.
4. **Model** (:class:`Animator`): the live path's :class:`~inference.face_track.
   FaceTracker`, :class:`~inference.runtime.OnnxModel` and :class:`~inference.smoothing.
   OutputSmoother`. A window reaching outside the sound, or a frame without a tracked
   face, goes in with that input zeroed, as live (the model was trained with modality
   dropout); a sound file is the audio-only mode throughout.
5. **Outputs**: each :class:`~inference.outputs.LiveFrame` to every output's ``send``
   (CSV, JSON lines, labels MCAP, the render), in frame order.

Times in the frames (``LiveFrame.t_host_ns``) are media time, ns from the container's zero.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from capture.errors import AvrigError, ConfigError, MissingBackend
from inference.face_track import FaceTrackConfig, FaceTracker
from inference.features import N_MELS, context_frames, log_mel, window_bounds
from inference.outputs import LiveFrame
from inference.runtime import CROP_PX
from inference.smoothing import OutputSmoother, SmoothingConfig

log = logging.getLogger(__name__)

AUDIO_RATE_HZ = 16_000
SOUND_SUFFIXES = (".wav", ".flac", ".mp3", ".ogg", ".oga", ".opus", ".m4a")


class MediaError(AvrigError):
    """A media file cannot be read: missing, not media, or without the streams needed."""


def require_av() -> Any:
    """PyAV, or :class:`MissingBackend` with the install command."""
    try:
        import av
    except ImportError:
        raise MissingBackend(
            "av", hint="pip install 'av>=14,<20' (PyAV, avrig's dependency)"
        ) from None
    return av


# ---------------------------------------------------------------------------------------------
# 1. Probe


@dataclass(frozen=True)
class MediaInfo:
    """What a file holds: ``kind`` "video" or "sound", the video's size and rate (0 for a
    sound), whether it has sound, and its duration in seconds (0 when unknown)."""

    path: Path
    kind: str
    width: int
    height: int
    fps: float
    has_audio: bool
    duration_s: float
    n_frames: int


def probe(path: Path) -> MediaInfo:
    """Open ``path`` and say what it holds.

    Raises:
        MediaError: no such file, not a media file, or neither video nor sound in it.
        MissingBackend: PyAV is not installed.
    """
    av = require_av()
    path = Path(path)
    if not path.is_file():
        raise MediaError(
            f"No media file {path}.",
            hint="Give a video (MP4, MOV, MKV, WebM) or a sound (WAV, FLAC, MP3, OGG).",
        )
    try:
        with av.open(str(path)) as c:
            v = c.streams.video[0] if c.streams.video else None
            has_audio = bool(c.streams.audio)
            duration_s = float(c.duration / 1e6) if c.duration else 0.0
            if v is None and not has_audio:
                raise MediaError(
                    f"{path} has neither video nor sound.", hint="Give a file with one of them."
                )
            if v is None:
                return MediaInfo(path, "sound", 0, 0, 0.0, True, duration_s, 0)
            rate = v.average_rate or v.guessed_rate or 30
            fps = float(rate)
            n = int(v.frames) or round(duration_s * fps)
            return MediaInfo(path, "video", int(v.codec_context.width), int(v.codec_context.height),
                             fps, has_audio, duration_s, n)  # fmt: skip
    except MediaError:
        raise
    except (av.error.FFmpegError, OSError, ValueError) as e:  # type: ignore[attr-defined]
        raise MediaError(
            f"{path} is not a media file PyAV can read ({e}).",
            hint="Convert it with ffmpeg to MP4 or WAV.",
        ) from None


# ---------------------------------------------------------------------------------------------
# 2. Sound


@dataclass(frozen=True)
class Sound:
    """16 kHz mono int16 samples and the presentation time (ns) of sample 0."""

    samples: npt.NDArray[np.int16]
    t0_ns: int

    @property
    def duration_ns(self) -> int:
        return self.samples.size * 1_000_000_000 // AUDIO_RATE_HZ

    def sample_at(self, t_ns: int) -> float:
        return (t_ns - self.t0_ns) * AUDIO_RATE_HZ / 1e9


def _ns(pts: int | None, time_base: Fraction | None) -> int | None:
    if pts is None or time_base is None:
        return None
    return int(Fraction(pts) * time_base * 1_000_000_000)


def read_sound(path: Path) -> Sound | None:
    """The file's first audio stream at 16 kHz mono, or None when it has none.

    Raises:
        MediaError: the audio does not decode.
    """
    av = require_av()
    parts: list[npt.NDArray[np.int16]] = []
    t0: int | None = None
    try:
        with av.open(str(path)) as c:
            if not c.streams.audio:
                return None
            stream = c.streams.audio[0]
            resampler = av.AudioResampler(format="s16", layout="mono", rate=AUDIO_RATE_HZ)
            for frame in c.decode(stream):
                if t0 is None:
                    t0 = _ns(frame.pts, frame.time_base)
                for out in resampler.resample(frame):
                    parts.append(out.to_ndarray().reshape(-1).astype(np.int16, copy=False))
            for out in resampler.resample(None):
                parts.append(out.to_ndarray().reshape(-1).astype(np.int16, copy=False))
    except av.error.FFmpegError as e:  # type: ignore[attr-defined]
        raise MediaError(
            f"the sound of {path} does not decode ({e}).", hint="Convert it with ffmpeg to WAV."
        ) from None
    samples = np.concatenate(parts) if parts else np.zeros(0, np.int16)
    return Sound(samples, t0 or 0)


# ---------------------------------------------------------------------------------------------
# 3. Frames


def video_frames(path: Path) -> Iterator[tuple[npt.NDArray[np.uint8], int]]:
    """(BGR picture, presentation time ns) of each frame of the first video stream, in
    presentation order.

    Raises:
        MediaError: the video does not decode.
    """
    av = require_av()
    try:
        with av.open(str(path)) as c:
            stream = c.streams.video[0]
            stream.thread_type = "AUTO"
            last = None
            for frame in c.decode(stream):
                t = _ns(frame.pts, frame.time_base)
                if t is None:  # no timestamp: the stream's own rate after the last one
                    step = 1_000_000_000 / float(stream.average_rate or 30)
                    t = 0 if last is None else round(last + step)
                last = t
                yield frame.to_ndarray(format="bgr24"), t
    except av.error.FFmpegError as e:  # type: ignore[attr-defined]
        raise MediaError(
            f"the video of {path} does not decode ({e}).", hint="Convert it with ffmpeg to MP4."
        ) from None


def sound_grid(sound: Sound, fps: float) -> Iterator[tuple[None, int]]:
    """The output times of a sound alone: ``t0 + k / fps`` while the sound lasts."""
    n = int(sound.duration_ns * fps // 1_000_000_000)
    for k in range(n):
        yield None, sound.t0_ns + round(k * 1e9 / fps)


# ---------------------------------------------------------------------------------------------
# 4. The model over the frames


@dataclass(frozen=True)
class AnimateConfig:
    """One file through the model.

    Attributes:
        input_path: the video or sound file.
        model_path: the exported ONNX model; its context must be ``context``.
        context: "causal" or "noncausal".
        fps: output rate for a sound file (a video keeps its own frames).
        threads: ONNX Runtime threads (1: a second one spin-waits for work on a busy
            machine; measured 9.4 ms CPU per frame with 1 against 18.3 ms with 2).
        face, smoothing: as live.

    Raises:
        ConfigError: a bad context or rate.
    """

    input_path: Path
    model_path: Path
    context: str = "causal"
    fps: float = 60.0
    threads: int = 1
    face: FaceTrackConfig = field(default_factory=FaceTrackConfig)
    smoothing: SmoothingConfig = field(default_factory=SmoothingConfig)

    def __post_init__(self) -> None:
        object.__setattr__(self, "input_path", Path(self.input_path))
        object.__setattr__(self, "model_path", Path(self.model_path))
        if self.context not in ("causal", "noncausal"):
            raise ConfigError(
                f"context must be causal or noncausal, got {self.context!r}", hint="Use causal."
            )
        if not 0 < self.fps <= 240:
            raise ConfigError(f"fps {self.fps} is out of range", hint="Use 30 or 60.")
        if not 1 <= self.threads <= 64:
            raise ConfigError(f"threads must be 1..64, got {self.threads}", hint="Use 1.")


@dataclass(frozen=True)
class AnimateResult:
    """What a run did: frames out, those with each input missing, wall and media time."""

    info: MediaInfo
    n_frames: int
    n_video_missing: int
    n_audio_missing: int
    media_s: float
    wall_s: float
    cpu_s: float

    @property
    def speed(self) -> float:
        """Media seconds per wall second (> 1: faster than real time)."""
        return self.media_s / self.wall_s if self.wall_s > 0 else float("inf")

    def summary(self) -> str:
        return (
            f"{self.n_frames} frames from {self.info.path.name} ({self.info.kind}, "
            f"{self.media_s:.1f} s) in {self.wall_s:.1f} s: {self.speed:.1f}x real time, "
            f"CPU {self.cpu_s:.1f} s; face lost in {self.n_video_missing}, audio missing in "
            f"{self.n_audio_missing}"
        )


class Animator:
    """The live path's stages 2-5 for frames that come with their media time."""

    def __init__(self, cfg: AnimateConfig, model: Any, sound: Sound | None) -> None:
        self.cfg = cfg
        self.model = model
        self.sound = sound
        self.mel = (
            log_mel(sound.samples) if sound is not None else np.zeros((0, N_MELS), np.float32)
        )
        self.tracker = FaceTracker(cfg.face)
        self.smoother = OutputSmoother(cfg.smoothing)
        self._zero_crop = np.zeros((CROP_PX, CROP_PX), np.uint8)
        self._zero_mel = np.zeros((context_frames(cfg.context), N_MELS), np.float32)

    def close(self) -> None:
        self.tracker.close()

    def window(self, t_ns: int) -> npt.NDArray[np.float32] | None:
        if self.sound is None:
            return None
        first, stop = window_bounds(self.sound.sample_at(t_ns), self.cfg.context)
        if first < 0 or stop > self.mel.shape[0]:
            return None
        return self.mel[first:stop]

    def frame(
        self, seq: int, bgr: npt.NDArray[np.uint8] | None, t_ns: int
    ) -> tuple[LiveFrame, npt.NDArray[np.float64] | None]:
        """The frame's result, and its 68 landmarks in pixels (None without a face)."""
        track = self.tracker.update(bgr, t_ns) if bgr is not None else None
        video_ok = bool(track is not None and track.found and track.crop is not None)
        crop = (
            track.crop
            if video_ok and track is not None and track.crop is not None
            else self._zero_crop
        )
        mel = self.window(t_ns)
        audio_ok = mel is not None
        out = self.model.predict(
            crop,
            mel if mel is not None else self._zero_mel,
            audio_present=audio_ok,
            video_present=video_ok,
        )
        weights, pose = self.smoother.update(out["blendshapes"], out["head_pose"], t_ns, video_ok)
        box = track.box if video_ok and track is not None else None
        landmarks = None
        if box is not None:
            x0, y0, x1, y1 = box
            lm = np.asarray(out["landmarks"], np.float64).reshape(-1, 2)
            landmarks = np.stack([x0 + lm[:, 0] * (x1 - x0), y0 + lm[:, 1] * (y1 - y0)], axis=1)
        lf = LiveFrame(t_host_ns=t_ns, seq=seq, blendshapes=weights, head_pose=pose,
                       video_ok=video_ok, audio_ok=audio_ok, face_box=box)  # fmt: skip
        return lf, landmarks


def animate(
    cfg: AnimateConfig,
    outputs: Sequence[Any] = (),
    *,
    progress: Callable[[int, int], None] | None = None,
) -> AnimateResult:
    """Run the file through the model, every frame to every output, in order. An output
    has ``send(frame)`` (those of :mod:`inference.outputs`), or ``send_media(frame, bgr,
    landmarks_px)`` when it also wants the picture (None for a sound) and the landmarks.

    Raises:
        MediaError: the file is missing, not media, or does not decode.
        ModelError: the model is missing, corrupt or of the other context.
    """
    from inference.live import LiveConfig, load_model

    info = probe(cfg.input_path)
    model = load_model(
        LiveConfig(model_path=cfg.model_path, context=cfg.context, threads=cfg.threads)
    )
    sound = read_sound(cfg.input_path) if info.has_audio else None
    frames: Iterator[tuple[npt.NDArray[np.uint8] | None, int]]
    if info.kind == "video":
        frames = video_frames(cfg.input_path)
        total = info.n_frames
    else:
        assert sound is not None
        frames = sound_grid(sound, cfg.fps)
        total = int(sound.duration_ns * cfg.fps // 1_000_000_000)
    animator = Animator(cfg, model, sound)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    n = n_video = n_audio = 0
    t_first = t_last = None
    try:
        for seq, (bgr, t_ns) in enumerate(frames):
            lf, landmarks = animator.frame(seq, bgr, t_ns)
            for o in outputs:
                if hasattr(o, "send_media"):
                    o.send_media(lf, bgr, landmarks)
                else:
                    o.send(lf)
            n += 1
            n_video += not lf.video_ok
            n_audio += not lf.audio_ok
            t_first = t_ns if t_first is None else t_first
            t_last = t_ns
            if progress is not None:
                progress(n, total)
    finally:
        animator.close()
    media_s = 0.0
    if t_first is not None and t_last is not None:
        step = 1.0 / (info.fps if info.kind == "video" and info.fps > 0 else cfg.fps)
        media_s = (t_last - t_first) / 1e9 + step
    return AnimateResult(info, n, n_video, n_audio, media_s, time.perf_counter() - wall0,
                         time.process_time() - cpu0)  # fmt: skip


# ---------------------------------------------------------------------------------------------
# 5. Outputs of their own: labels MCAP


class LabelsSink:
    """Writes avrig's labels MCAP (``/labels/blendshapes``, ``/labels/head_pose``,
    ``/labels/landmarks`` at each frame's media time), the predictions as labels with
    ``source = "model"``; untracked frames carry NaN landmarks and ``trusted = False``."""

    def __init__(self, path: Path, metadata: dict[str, Any]) -> None:
        from fitting.labels import LabelsWriter

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._writer = LabelsWriter(self.path, metadata)
        self._closed = False

    def send_media(
        self, frame: LiveFrame, bgr: Any, landmarks: npt.NDArray[np.float64] | None
    ) -> None:
        from fitting.labels import FrameLabel

        lm = landmarks if landmarks is not None else np.full((68, 2), np.nan)
        self._writer.write(
            FrameLabel(
                t_host_ns=frame.t_host_ns, rgb_seq=frame.seq, blendshapes=frame.blendshapes,
                head_pose=frame.head_pose, landmarks_px=lm, trusted=frame.video_ok,
                reason="" if frame.video_ok else f"inputs: {frame.modalities}", source="model",
            )
        )  # fmt: skip

    def close(self) -> None:
        if not self._closed:
            self._writer.close()
            self._closed = True

    def abort(self) -> None:
        if not self._closed:
            self._writer.abort()
            self._closed = True

    def __enter__(self) -> LabelsSink:
        return self

    def __exit__(self, exc_type: Any, *exc: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


__all__ = [
    "AnimateConfig",
    "AnimateResult",
    "Animator",
    "LabelsSink",
    "MediaError",
    "MediaInfo",
    "Sound",
    "animate",
    "probe",
    "read_sound",
    "video_frames",
]
