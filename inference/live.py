"""Live inference: devices (or a replayed take) -> synchroniser -> face crop + log-mel -> network ->
smoothing -> outputs, one result per RGB frame.

Stages, in data-flow order (threads in brackets):

1. **Devices and the synchroniser** [router: one reader per device, one pump]: the same
   :class:`~sync.router.Router` as recording, in live/playback mode (no sink). A bundle is
   one RGB frame with its mid-exposure host time and the audio clock model around it; live
   inference uses no depth, so bundles do not wait for it. The microphone is wrapped in a
   tap whose ``read`` also hands each block to the worker (enqueue, nothing more), so the
   worker's log-mel runs on the audio as it arrives rather than on the synchroniser's
   fixed window.
1b. **Hand-over** [router -> worker]: :class:`BundleSlot`. Under a real clock it holds ONE
   bundle, the newest: a bundle the worker has not taken before the next one comes is
   dropped as ``stale``, and one that waited longer than ``LiveConfig.shed_age_ns`` in the
   slot is dropped as ``late`` when taken, so under CPU contention frames are shed instead
   of queued and the latency stays bounded. Every drop is counted by reason
   (``LiveStats.shed``). Under virtual time nothing is dropped (a FIFO): there is no
   deadline to keep.
1c. **Stale work shed at every stage** (real clock, shedding on; issue #14): the worker
   decodes only the frame it took, and to its luma only (the tracker works in grey; the
   preview gets the camera's JPEG as it is, or a colour frame, at its own image rate, 15 a
   second); a frame whose inputs
   were ready more than ``shed_age_ns`` ago when it reaches the network, or that would
   pass ``budget_frames`` before or after its network call, with a newer one waiting, is
   dropped there (``overtaken``); frames the slot shed are no hole to fill
   with audio-only outputs, and hole frames whose audio came more than ``shed_age_ns``
   ago are skipped (``LiveStats.n_hole_skipped``). The background threads (periodic
   detection, the preview's JPEG encoder) run nice +10, OpenCV with one thread and ONNX
   Runtime without spinning, so on cores shared with other busy processes the worker's
   frame is what runs.
2. **Face crop** [worker]: :class:`BackgroundDetectTracker`, the shared
   :class:`~inference.face_track.FaceTracker` with its periodic re-detection (tens of ms
   with Haar) moved to a thread of its own, so no frame waits for the detector while the
   face is tracked. Detection still runs in line when there is no face to track.
   When no frame has come for 100 ms (``_HOLE_NS``) or the router has called the camera
   away, the outputs go on from the audio alone, about a frame period apart.
3. **Audio features** [worker]: :class:`~inference.features.StreamingLogMel` over the
   tapped blocks, frames numbered on the audio timeline exactly as the training set's
   (frame ``k`` covers samples ``[160 k, 160 k + 400)``). The frame's time maps to a sample
   index through the audio clock model in its bundle; the causal window (11 frames) ends
   at most 17.5 ms after mid-exposure, the non-causal one (21 frames) 117.5 ms after. The
   worker waits for exactly the block that completes the window, or gives up at
   ``audio_wait_ns`` after the frame's arrival (the frame then goes out video-only).
4. **Network** [worker]: :class:`~inference.runtime.OnnxModel`. A missing input degrades
   instead of failing, as the model was trained with modality dropout: no microphone (or
   no audio in time) -> zero audio input; face lost -> zero video input (the mouth then
   comes from the audio alone).
5. **Smoothing** [worker]: :class:`~inference.smoothing.OutputSmoother` (One-Euro per
   control; while the face is lost the video-only controls and the head rotation ease to
   neutral).
6. **Outputs** [worker]: anything with ``send(LiveFrame)`` (VMC, Live Link, CSV from
   :mod:`inference.outputs`), then the preview page (``publish``, a one-slot mailbox).

Latency (host monotonic ns, per frame; only under a real clock):

* ``added``: avrig's share, from the arrival on the host of the LAST input the frame's
  output depends on (the later of the RGB frame's arrival and the arrival of the audio
  block that holds the end of its window) to its outputs sent (after every output's
  ``send`` and the preview's ``publish``);
* ``end_to_end``: from the frame's mid-exposure (through the camera's clock model) to its
  outputs sent;
* ``camera``: the frame's arrival minus its mid-exposure (the camera's own latency:
  half the exposure, readout, USB);
* ``microphone``: the completing block's arrival minus the host time of that block's last
  sample (the microphone's own latency: its block length is on top of this, in the window).

On a replay (``LiveConfig.replay``) the take's timeline runs on the replay's own clock (each
message is due at its recorded host time, re-based and divided by the speed), which the
synchroniser's clock models (fitted for devices that drift by ppm, not by a factor of two)
do not follow at another speed than 1. So ``end_to_end`` is then taken from the frame's due
time on the replay's clock, and ``camera`` / ``microphone`` are not measured: a replay
releases each message at its recorded capture time, so they would measure nothing.
``added`` is host clock to host clock and means the same on a replay.
"""

from __future__ import annotations

import contextlib
import logging
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from capture.errors import ConfigError, DeviceDisconnected, DeviceTimeout, EndOfStream
from capture.messages import AudioBlock, AudioMode, DeviceInfo, VideoFrame
from capture.protocols import Microphone, OpenCloseContext, RGBDCamera
from inference.face_track import FaceTrackConfig, FaceTracker, Track
from inference.features import (
    HOP_SAMPLES,
    N_MELS,
    PAST_FRAMES,
    WIN_SAMPLES,
    StreamingLogMel,
    context_frames,
    window_bounds,
)
from inference.outputs import LiveFrame
from inference.runtime import CROP_PX, ModelError, OnnxModel, lower_thread_priority
from inference.smoothing import OutputSmoother, SmoothingConfig
from sync.replay import EndOfStream as ReplayEnd
from sync.router import Router, RouterConfig, RouterResult, outage_lines
from sync.synchroniser import Bundle, SyncConfig

log = logging.getLogger(__name__)

_MS = 1_000_000
# Audio kept for the log-mel windows: 2.56 s of frames, far more than a window plus a wait.
_RING_FRAMES = 256
# After a wait for audio gave up, frames go out video-only without waiting until a new block
# arrives: a microphone that stopped must not add audio_wait_ns to every frame.


class LiveOutput(Protocol):
    """A live output: :class:`~inference.outputs.VmcSender`, ``LiveLinkSender``, ``CsvWriter``."""

    def send(self, frame: LiveFrame) -> None: ...


class Preview(Protocol):
    """The preview page's side the pipeline uses (:class:`~inference.preview.PreviewServer`)."""

    def publish(
        self,
        live_frame: LiveFrame,
        bgr: npt.NDArray[np.uint8] | None = None,
        audio_level_db: float | None = None,
        stats: Mapping[str, Any] | None = None,
    ) -> None: ...


@dataclass(frozen=True)
class LiveConfig:
    """One live (or playback) run.

    Attributes:
        model_path: the exported ONNX model (``inference.export``).
        context: "causal" (default: 11 log-mel frames, nothing after the frame) or
            "noncausal" (21 frames, 105 ms of look-ahead: each frame then waits for the
            audio about 100 ms ahead). Must be the model's own context.
        threads: ONNX Runtime intra-op threads.
        face: the face tracker's config (the same framing as the training crops).
        background_detection: run the tracker's periodic re-detection on its own thread.
        smoothing: temporal smoothing of the outputs.
        audio_wait_ns: how long after a frame's arrival the worker waits for the audio that
            completes its window before sending the frame video-only; None: 60 ms causal,
            170 ms non-causal.
        seconds: stop after this much host time (None: until the devices end or ``stop``).
        virtual_time: the devices run on a virtual host clock (sim with virtual pacing, a
            replay as fast as possible): no waiting on the wall clock, no latency figures.
        read_timeout_s: a device read waits at most this (DeviceTimeout beyond it).
        status_interval_s: how often ``status`` is called.
        replay: the devices are a replayed take (``sync.replay.SessionReplay``): latencies on
            the replay's own clock, the devices' own not measured (module docstring).
        shed_stale_frames: under a real clock, keep only the newest bundle for the worker
            (see :class:`BundleSlot`); False queues every bundle (the latency then grows
            without bound whenever the worker is slower than the camera).
        shed_age_ns: a bundle that waited longer than this for the worker is dropped as
            late (default 25 ms: 1.5 frame intervals at 60 fps); the worker drops one whose
            inputs were ready longer ago than this, with a newer one waiting, before the
            network (``overtaken``), and skips audio-only outputs as stale past it.
        budget_frames: the latency a frame is shed to keep, in frame intervals (of the
            camera's measured rate): a frame whose age at the network plus the rest of its
            work (as the recent frames took it) would pass this, or whose network call
            ran so long that its sends would, with a newer one waiting, is dropped as
            ``overtaken``. Default 1.75 (29.2 ms at 60 fps): a quarter of a frame below
            issue #14's bound of 2 (33.3 ms), because the rest of a frame's work is
            estimated from a mean and a frame can still lose its core after the check.
            Under ``bench_live.py --busy 2`` (docs/benchmarks.md, "Live under load") 2
            gave a p99 of 33.3 ms, 1.75 30.2 ms at nearly the same frames sent (43.4
            against 44.1 a second), 1.5 28.4 ms but 37.4 frames a second.
        track_thread: under a real clock, decode and track on a thread of their own, a
            frame ahead of the worker (its wait for a frame's audio then overlaps the next
            frame's tracking). Off by default: it sends more frames under contention (2008
            against 1187 of 2430 under ``bench_live.py --busy 2``) but at a longer latency
            (p99 70.4 against 39.7 ms; at load 5-6, 101.3 against 56.5 ms): two threads of
            the pipeline then compete for the cores with the busy processes and each other.
        opencv_threads: OpenCV's thread count for the run (restored after it; None: leave
            OpenCV's own, one a core). One by default: the tracker's resize, colour
            conversion and optical flow are split in pieces a core each, and on cores shared
            with other busy processes the frame waits for the last piece's core.

    Raises:
        ConfigError: an unknown context or a value out of range.
    """

    model_path: Path
    context: str = "causal"
    threads: int = 1
    face: FaceTrackConfig = field(default_factory=FaceTrackConfig)
    background_detection: bool = True
    smoothing: SmoothingConfig = field(default_factory=SmoothingConfig)
    audio_wait_ns: int | None = None
    seconds: float | None = None
    virtual_time: bool = False
    read_timeout_s: float = 1.0
    status_interval_s: float = 1.0
    replay: bool = False
    shed_stale_frames: bool = True
    shed_age_ns: int = 25 * _MS
    opencv_threads: int | None = 1
    budget_frames: float = 1.75
    track_thread: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "model_path", Path(self.model_path))
        if not 0 < self.shed_age_ns <= 1_000 * _MS:
            raise ConfigError(
                f"shed_age_ns must be in (0, 1 s], got {self.shed_age_ns}", hint="Use the default."
            )
        if self.context not in ("causal", "noncausal"):
            raise ConfigError(
                f"context must be 'causal' or 'noncausal', got {self.context!r}",
                hint="Use causal for the lowest latency, noncausal for the 100 ms look-ahead.",
            )
        if not 0.5 <= self.budget_frames <= 60:
            raise ConfigError(
                f"budget_frames must be in [0.5, 60], got {self.budget_frames}",
                hint="Use the default, 1.75 frame intervals.",
            )
        if self.opencv_threads is not None and not 1 <= self.opencv_threads <= 64:
            raise ConfigError(
                f"opencv_threads must be 1..64 or None, got {self.opencv_threads}",
                hint="Use 1, or None for OpenCV's own.",
            )
        if not 1 <= self.threads <= 64:
            raise ConfigError(f"threads must be 1..64, got {self.threads}", hint="Use 1 or 2.")
        if self.audio_wait_ns is not None and not 0 <= self.audio_wait_ns <= 2_000 * _MS:
            raise ConfigError(
                f"audio_wait_ns must be 0..2 s, got {self.audio_wait_ns}", hint="Use None."
            )
        if self.seconds is not None and not self.seconds > 0:
            raise ConfigError(f"seconds must be > 0, got {self.seconds}", hint="Or None.")
        if not (self.read_timeout_s > 0 and self.status_interval_s > 0):
            raise ConfigError(
                "read_timeout_s and status_interval_s must be > 0", hint="Use the defaults."
            )

    @property
    def audio_frames(self) -> int:
        return context_frames(self.context)

    @property
    def wait_ns(self) -> int:
        if self.audio_wait_ns is not None:
            return self.audio_wait_ns
        return 60 * _MS if self.context == "causal" else 170 * _MS

    def sync_config(self) -> SyncConfig:
        """The synchroniser's config for live use: no depth waited for; the bundle waits for
        the audio up to the frame's own time only (it carries the audio clock model; the
        worker waits for the rest of the window on the tapped blocks)."""
        return SyncConfig(
            audio_past_ns=20 * _MS,
            audio_future_ns=0,
            timeout_ns=max(self.wait_ns, 20 * _MS),
            expect_depth=False,
        )


# ---------------------------------------------------------------------------------------------
# Stats


def _pct_ms(values: Sequence[int], q: float) -> float | None:
    if len(values) == 0:
        return None
    return float(np.percentile(np.asarray(values, dtype=np.float64), q) / 1e6)


@dataclass(frozen=True)
class LiveStats:
    """What a run did, frame by frame.

    Attributes:
        n_bundles: RGB frames the synchroniser delivered.
        n_outputs: frames whose outputs were sent (equal to ``n_bundles`` unless the run failed).
        n_video_missing: frames sent with the video input zeroed (face not tracked).
        n_audio_missing: frames sent with the audio input zeroed (no microphone, or its
            audio not in time).
        n_detections, n_inline_detections: face detector runs, and those on the worker's
            own thread (no face to track).
        rgb_seq_missing: RGB frames lost before the synchroniser (sequence gaps: the
            device or its link dropped them) and ``rgb_buffer_full``: dropped by the
            router's queue (avrig fell behind).
        shed: bundles dropped instead of queued, by reason: by the hand-over, "stale"
            (replaced by a newer frame before the worker took it) and "late" (waited longer
            than ``shed_age_ns``); by the worker, "overtaken" (its inputs were ready more
            than ``shed_age_ns`` ago and a newer frame was waiting, so it was dropped before
            the network). Under virtual time, or without ``shed_stale_frames``, always zero.
        seq: device sequence number of each frame sent.
        added_ns, end_to_end_ns, camera_ns, microphone_ns: per frame (see the module
            docstring); empty under virtual time. ``microphone_ns`` only where the frame's
            audio came from a block (so it may be shorter).
        cpu_ns: worker thread CPU time per frame (crop, features, network, smoothing, sends).
        detector_cpu_ns: the background detector thread's CPU time over the whole run (not
            in ``cpu_ns``; add it for the pipeline's full cost).
        infer_ns: wall time of the network call per frame.
        wall_s: the run's length.
        router: the router's result (per-stream accounting, clock models).
        context: the model's context.
        n_audio_only: outputs from the audio alone (camera away, or a hole in its frames;
            not in ``n_outputs``).
        n_hole_skipped: audio-only outputs for a hole in the camera's frames that were not
            made because their audio had come more than ``shed_age_ns`` before (stale work,
            as a late bundle; shedding under a real clock only).
    """

    n_bundles: int
    n_outputs: int
    n_video_missing: int
    n_audio_missing: int
    n_detections: int
    n_inline_detections: int
    rgb_seq_missing: int
    rgb_buffer_full: int
    shed: dict[str, int]
    seq: npt.NDArray[np.int64]
    added_ns: npt.NDArray[np.int64]
    end_to_end_ns: npt.NDArray[np.int64]
    camera_ns: npt.NDArray[np.int64]
    microphone_ns: npt.NDArray[np.int64]
    cpu_ns: npt.NDArray[np.int64]
    infer_ns: npt.NDArray[np.int64]
    detector_cpu_ns: int
    wall_s: float
    router: RouterResult | None
    context: str
    replay: bool = False
    n_audio_only: int = 0
    n_hole_skipped: int = 0

    @property
    def dropped_frames(self) -> int:
        """Frames avrig itself lost: refused by a full queue, or delivered without an output
        (shed by the hand-over, ``shed``, or cut off by a failure)."""
        return self.rgb_buffer_full + (self.n_bundles - self.n_outputs)

    def latency_ms(self) -> dict[str, dict[str, float | None]]:
        """p50 and p99 in ms of each latency and of the CPU time per frame."""
        out: dict[str, dict[str, float | None]] = {}
        for name in ("added", "end_to_end", "camera", "microphone", "cpu", "infer"):
            v = getattr(self, f"{name}_ns")
            out[name] = {"p50": _pct_ms(v, 50), "p99": _pct_ms(v, 99), "max": _pct_ms(v, 100)}
        return out

    def summary_lines(self) -> list[str]:
        """A few lines for a terminal."""
        fps = self.n_outputs / self.wall_s if self.wall_s > 0 else 0.0
        lines = [
            f"{self.n_outputs}/{self.n_bundles} frames sent in {self.wall_s:.1f} s ({fps:.1f} fps), "
            f"{self.context} model; face lost in {self.n_video_missing}, "
            f"audio missing in {self.n_audio_missing}; dropped by avrig {self.dropped_frames} "
            f"(shed stale {self.shed.get('stale', 0)}, late {self.shed.get('late', 0)}, "
            f"overtaken {self.shed.get('overtaken', 0)}; "
            f"router queue full {self.rgb_buffer_full}), "
            f"lost before avrig (sequence gaps) {self.rgb_seq_missing}; "
            f"audio-only outputs {self.n_audio_only} ({self.n_hole_skipped} skipped as stale)",
        ]
        lat = self.latency_ms()

        def fmt(name: str) -> str:
            d = lat[name]
            if d["p50"] is None:
                return "n/a"
            return f"p50 {d['p50']:.2f} ms, p99 {d['p99']:.2f} ms, max {d['max']:.2f} ms"

        if len(self.added_ns) and self.replay:
            lines.append(f"latency avrig adds (last input's arrival -> sent): {fmt('added')}")
            lines.append(
                f"end to end on the replay's clock (frame due -> sent): {fmt('end_to_end')}"
            )
            lines.append(
                "devices' own: not measured on a replay (it releases each message at its "
                "recorded capture time)"
            )
        elif len(self.added_ns):
            lines.append(f"latency avrig adds (last input's arrival -> sent): {fmt('added')}")
            lines.append(f"end to end (mid-exposure -> sent): {fmt('end_to_end')}")
            lines.append(
                f"devices' own: camera (mid-exposure -> arrival) {fmt('camera')}; "
                f"microphone (last sample -> arrival) {fmt('microphone')}"
            )
        else:
            lines.append("latency: not measured (virtual time)")
        lines.append(f"worker CPU per frame: {fmt('cpu')}; network call: {fmt('infer')}")
        if self.n_outputs:
            per = self.detector_cpu_ns / self.n_outputs / 1e6
            lines.append(f"background detector CPU: {per:.2f} ms per frame sent (mean)")
        return lines


# ---------------------------------------------------------------------------------------------
# Face tracking with the periodic detection off the worker's thread


class BackgroundDetectTracker(FaceTracker):
    """:class:`FaceTracker` whose periodic re-detection runs on a thread of its own.

    While the face is tracked, the re-detection every ``redetect_every_frames`` frames only
    nudges the tracked box (drift correction), so it need not hold up its frame: the
    detector gets a copy of the frame on a worker thread and the frame is tracked as if the
    detection agreed. When the result is ready (a few frames later), the next frame applies
    it, moved by the motion the tracker followed since the detected frame. Without a face to
    track (the first frame, after a loss) the detector runs in line as before: there is no
    box to send without it.
    """

    def __init__(self, config: FaceTrackConfig | None = None) -> None:
        super().__init__(config)
        # nicer than the worker: under contention the tracked frames come first, and a
        # detection only nudges the box a few frames later
        self._pool = ThreadPoolExecutor(
            1, thread_name_prefix="avrig-detect", initializer=lower_thread_priority
        )
        self._pending: Future[npt.NDArray[np.float64] | None] | None = None
        self._pending_raw: npt.NDArray[np.float64] | None = None
        self._ready: tuple[npt.NDArray[np.float64] | None, npt.NDArray[np.float64]] | None = None
        self._flowed: npt.NDArray[np.float64] | None = None
        self.n_inline_detections = 0
        self.n_background_detections = 0
        self.background_cpu_ns = 0  # the detector thread's CPU time (the worker's is counted apart)

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)
        super().close()

    def reset(self) -> None:
        super().reset()
        self._ready = None
        self._flowed = None

    def update(self, bgr: npt.NDArray[np.uint8], t_host_ns: int) -> Track:
        pending = self._pending
        if pending is not None and pending.done():
            assert self._pending_raw is not None
            self._ready = (pending.result(), self._pending_raw)
            self._pending = None
            # Make this frame's update ask for a detection: it gets the finished one.
            self._since_detect = self.config.redetect_every_frames
        self._flowed = None
        return super().update(bgr, t_host_ns)

    def _flow(self, work: npt.NDArray[np.uint8], scale: float) -> npt.NDArray[np.float64] | None:
        self._flowed = super()._flow(work, scale)
        return self._flowed

    def _detect(
        self, bgr: npt.NDArray[np.uint8], work: npt.NDArray[np.uint8], scale: float, t_ms: int
    ) -> npt.NDArray[np.float64] | None:
        tracked = self._flowed
        if self._ready is not None and tracked is not None and self._lost_for == 0:
            found, raw_then = self._ready
            self._ready = None
            if found is None:
                return None
            # The face moved between the detected frame and this one: carry the detection
            # along by the tracked motion (shift, and scale of the side).
            moved = found.copy()
            moved[:2] += tracked[:2] - raw_then[:2]
            moved[2] *= tracked[2] / raw_then[2]
            return moved
        self._ready = None
        if tracked is None or self._lost_for > 0 or self._raw is None:
            if self._pending is not None:  # one detector at a time (the cascade is shared)
                self._pending.result()
                self._pending = None
            self.n_inline_detections += 1
            return super()._detect(bgr, work, scale, t_ms)
        if self._pending is None:
            self.n_background_detections += 1
            self._pending_raw = tracked.copy()
            self._pending = self._pool.submit(
                self._timed_detect,
                np.array(bgr, copy=True),
                np.array(work, copy=True),
                scale,
                t_ms,
            )
        return tracked.copy()  # agrees with the track: no change now, features re-seeded

    def _timed_detect(
        self, bgr: npt.NDArray[np.uint8], work: npt.NDArray[np.uint8], scale: float, t_ms: int
    ) -> npt.NDArray[np.float64] | None:
        t0 = time.thread_time_ns()
        try:
            return FaceTracker._detect(self, bgr, work, scale, t_ms)
        finally:
            self.background_cpu_ns += time.thread_time_ns() - t0


# ---------------------------------------------------------------------------------------------
# The microphone tap and the streaming log-mel


class AudioTap(OpenCloseContext):
    """A :class:`~capture.protocols.Microphone` that also hands each block it reads to a queue.

    ``read`` runs on the router's reader thread: it enqueues a reference and returns, nothing
    more. ``None`` in the queue marks the end of the microphone (ended or failed).
    """

    def __init__(self, microphone: Microphone) -> None:
        self.microphone = microphone
        self.blocks: queue.SimpleQueue[AudioBlock | None] = queue.SimpleQueue()

    def open(self) -> None:
        self.microphone.open()

    def close(self) -> None:
        self.microphone.close()

    @property
    def mode(self) -> AudioMode:
        return self.microphone.mode

    @property
    def info(self) -> DeviceInfo:
        return self.microphone.info

    @property
    def overflows(self) -> int:
        return self.microphone.overflows

    def read(self, timeout_s: float) -> AudioBlock:
        try:
            block = self.microphone.read(timeout_s)
        except DeviceDisconnected as e:
            # a microphone the router will reopen is not the end of the audio: the features
            # restart on the new timeline when its blocks come
            if isinstance(e, EndOfStream | ReplayEnd) or not self.reopenable:
                self.blocks.put(None)
            raise
        except BaseException:
            self.blocks.put(None)
            raise
        self.blocks.put(block)
        return block

    @property
    def reopenable(self) -> bool:
        return callable(getattr(self.microphone, "reconnect", None))

    def reconnect(self, timeout_s: float) -> str:
        """The microphone's own ``reconnect`` (the router reopens it through the tap).

        Raises:
            DeviceDisconnected: this microphone cannot be reopened (the run ends).
            DeviceNotFound, DeviceBusy, DeviceTimeout: as the microphone's.
        """
        reconnect = getattr(self.microphone, "reconnect", None)
        if reconnect is None:
            self.blocks.put(None)
            raise DeviceDisconnected(
                f"{self.microphone.info.name or 'The microphone'} cannot be reopened.",
                hint="Replug it and start again.",
            )
        return str(reconnect(timeout_s))


class AudioFeatures:
    """Log-mel frames of the tapped audio, indexed on the audio timeline, and block arrivals.

    Frame ``k`` covers samples ``[160 k, 160 k + 400)`` of the microphone's timeline, as
    :func:`inference.features.log_mel` numbers a take's frames; samples lost in a gap are
    zeros (the synchroniser does the same). A timeline that steps back (the stream was
    reopened) or jumps ahead by more than the ring restarts the features.
    """

    def __init__(self, blocks: queue.SimpleQueue[AudioBlock | None] | None) -> None:
        self._blocks = blocks
        self.ended = blocks is None
        self._stream: StreamingLogMel | None = None
        self._base_frame = 0  # timeline index of the stream's frame 0
        self._next_sample = 0  # timeline index of the next sample the stream expects
        self._ring = np.zeros((_RING_FRAMES, N_MELS), np.float32)
        self.n_frames = 0  # timeline index of the next frame to come
        self._oldest = 0  # oldest timeline frame in the ring
        self._ends: deque[tuple[int, int]] = deque()  # (end sample, arrival ns) per block
        self.latest_arrival_ns = 0
        self.last_samples = np.zeros(0, np.int16)  # the newest block, for the level meter

    def _restart(self, first_sample: int) -> None:
        base = (first_sample // HOP_SAMPLES) * HOP_SAMPLES
        self._stream = StreamingLogMel()
        self._base_frame = base // HOP_SAMPLES
        self._next_sample = base
        self.n_frames = self._oldest = self._base_frame
        self._ends.clear()

    def _add(self, block: AudioBlock) -> None:
        lo, samples = block.first_sample, block.samples
        if (
            self._stream is None
            or lo < self._next_sample - HOP_SAMPLES * _RING_FRAMES
            or lo > self._next_sample + HOP_SAMPLES * _RING_FRAMES
        ):
            self._restart(lo)
        assert self._stream is not None
        if lo > self._next_sample:  # a gap: zeros, as the synchroniser fills it
            samples = np.concatenate([np.zeros(lo - self._next_sample, np.int16), samples])
        elif lo < self._next_sample:  # overlap with what we have: keep the first copy
            samples = samples[self._next_sample - lo :]
        hi = block.first_sample + block.samples.size
        if samples.size:
            frames = self._stream.push(samples)
            self._next_sample += samples.size
            for row in frames:
                self._ring[self.n_frames % _RING_FRAMES] = row
                self.n_frames += 1
            self._oldest = max(self._oldest, self.n_frames - _RING_FRAMES)
        self._ends.append((hi, block.stamp.t_arrival_ns))
        self.latest_arrival_ns = block.stamp.t_arrival_ns
        self.last_samples = block.samples

    def poll(self, until_frame: int | None = None) -> None:
        """Take every block queued so far, or only until frames before ``until_frame`` exist.

        The bound matters when the microphone runs ahead of the camera (a take replayed as
        fast as it reads): draining it all would push a frame's window out of the ring
        (``_RING_FRAMES``, 2.56 s) before the frame asks for it.
        """
        if self._blocks is None:
            return
        while (
            until_frame is None
            or self._stream is None
            or self.n_frames < until_frame
            or self._stale(until_frame)
        ):
            try:
                b = self._blocks.get_nowait()
            except queue.Empty:
                return
            if b is None:
                self.ended = True
                return
            self._add(b)

    def wait_for(self, stop_frame: int, deadline: Callable[[], bool]) -> bool:
        """Take blocks until frames before ``stop_frame`` exist; False if ``deadline()`` says
        stop waiting first or the microphone ended."""
        self.poll(until_frame=stop_frame)
        assert self._blocks is not None or self.ended
        while self.n_frames < stop_frame or self._stream is None or self._stale(stop_frame):
            if self.ended or deadline():
                return False
            try:
                b = self._blocks.get(timeout=0.002) if self._blocks is not None else None
            except queue.Empty:
                continue
            if b is None:
                self.ended = True
                return False
            self._add(b)
        return True

    def _stale(self, stop_frame: int) -> bool:
        """Whether a window ending at ``stop_frame`` lies wholly before what the ring holds:
        the frames asked for are on a newer timeline (the microphone was reopened and its
        count started again) whose blocks are still queued, not frames already passed (the
        bounded poll never runs a ring's length ahead of the frames that ask)."""
        return self._stream is not None and stop_frame <= self._oldest

    def window(self, first: int, stop: int) -> npt.NDArray[np.float32] | None:
        """Frames ``[first, stop)`` of the timeline, or None if not all are held."""
        if self._stream is None or first < self._oldest or stop > self.n_frames:
            return None
        idx = np.arange(first, stop) % _RING_FRAMES
        return self._ring[idx]

    def arrival_of(self, end_sample: int) -> int | None:
        """Arrival of the block holding sample ``end_sample - 1`` (older entries forgotten:
        frames ask in time order)."""
        ends = self._ends
        while ends and ends[0][0] < end_sample:
            ends.popleft()
        return ends[0][1] if ends else None


def _tracking_image(rgb: VideoFrame) -> npt.NDArray[np.uint8]:
    """The image the face tracker needs: the frame's own (BGR) where it has one, else its
    JPEG decoded to the luma alone (the tracker works in grey; a 1280x720 frame so decodes
    in about two thirds of the CPU of a colour decode and its conversion to grey, and the
    grey levels agree with them to within rounding).

    Raises:
        ValueError: the JPEG does not decode.
    """
    if rgb.image is not None:
        return rgb.image
    import cv2  # the face tracker's dependency

    assert rgb.jpeg is not None
    grey = cv2.imdecode(np.frombuffer(rgb.jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
    if grey is None:
        raise ValueError(f"frame {rgb.stamp.seq}: JPEG does not decode")
    return np.asarray(grey, dtype=np.uint8)


def _level_db(samples: npt.NDArray[np.int16]) -> float | None:
    if samples.size == 0:
        return None
    rms = math.sqrt(float(np.mean(np.square(samples.astype(np.float64))))) / 32768.0
    return 20.0 * math.log10(max(rms, 1e-6))


# ---------------------------------------------------------------------------------------------
# The hand-over from the router to the worker: latest frame wins


class BundleSlot:
    """The router's bundles for the worker: one slot (newest wins) or, without shedding, a FIFO.

    ``put`` runs on the router's pump and never blocks. With ``shed`` a bundle still in the
    slot when the next comes is dropped as ``stale``; ``get`` drops a bundle that waited
    longer than ``max_age_ns`` in the slot (by ``now_ns``, from its ``put``) as ``late``
    and waits for a newer one; the worker drops one it took with :meth:`drop` (its reason,
    e.g. ``overtaken``, is counted with these). ``None`` marks the end: ``get`` returns the
    bundle still held first, then None.

    Attributes:
        shed: {"stale": n, "late": n, "overtaken": n}, bundles dropped by reason.
        prev_t_host_ns: the host time of the bundle the router delivered just before the one
            ``get`` returned last, whether it was sent or shed (None before the second): a
            stretch without frames is a hole in the camera's stream only if the router had
            none either, not when the slot shed them.
    """

    def __init__(
        self, *, shed: bool, max_age_ns: int, now_ns: Callable[[], int] | None = None
    ) -> None:
        self._shed = shed
        self._max_age_ns = max_age_ns
        self._now_ns = now_ns
        # (bundle, put time, host time of the bundle put before it)
        self._items: deque[tuple[Bundle, int, int | None]] = deque()
        self._last_t_host_ns: int | None = None
        self._last_put_ns: int | None = None
        self._ended = False
        self._cond = threading.Condition()
        self.shed: dict[str, int] = {"stale": 0, "late": 0, "overtaken": 0}
        self.prev_t_host_ns: int | None = None

    def put(self, bundle: Bundle | None) -> None:
        with self._cond:
            if bundle is None:
                self._ended = True
            else:
                if self._shed and self._items:
                    self._items.popleft()
                    self.shed["stale"] += 1
                t_put = self._now_ns() if self._now_ns is not None else 0
                self._items.append((bundle, t_put, self._last_t_host_ns))
                self._last_t_host_ns = getattr(bundle, "t_host_ns", None)
                self._last_put_ns = t_put
            self._cond.notify()

    def get(self, timeout: float | None = None) -> Bundle | None:
        """The next bundle (None at the end).

        Raises:
            queue.Empty: nothing came within ``timeout`` seconds (as ``queue.Queue.get``).
        """
        with self._cond:
            while True:
                if not self._cond.wait_for(lambda: bool(self._items) or self._ended, timeout):
                    raise queue.Empty
                if not self._items:
                    return None
                b, t_put, prev = self._items.popleft()
                if (
                    self._shed
                    and self._now_ns is not None
                    and not self._ended
                    and self._now_ns() - t_put > self._max_age_ns
                ):
                    self.shed["late"] += 1
                    continue
                self.prev_t_host_ns = prev
                return b

    def drop(self, reason: str) -> None:
        """Count a bundle the worker took and dropped (``reason``: why)."""
        with self._cond:
            self.shed[reason] = self.shed.get(reason, 0) + 1

    @property
    def newer_waiting(self) -> bool:
        """Whether a bundle newer than the one the worker holds is waiting."""
        with self._cond:
            return bool(self._items)

    @property
    def n_waiting(self) -> int:
        with self._cond:
            return len(self._items)

    def since_last_put_ns(self) -> int | None:
        """Time since the router's newest bundle came (None before the first, or without a
        clock)."""
        with self._cond:
            last = self._last_put_ns
        if last is None or self._now_ns is None:
            return None
        return self._now_ns() - last

    @property
    def n_shed(self) -> int:
        return sum(self.shed.values())


# ---------------------------------------------------------------------------------------------
# The worker


def load_model(cfg: LiveConfig) -> OnnxModel:
    """The ONNX model of ``cfg``, checked against the requested context.

    Raises:
        ModelError: a missing, corrupt or foreign file, or a model of the other context.
    """
    model = OnnxModel(cfg.model_path, threads=cfg.threads)
    ctx = model.net_config.get("context")
    if ctx != cfg.context:
        flag = "--noncausal" if ctx == "noncausal" else "no --noncausal"
        raise ModelError(
            f"{cfg.model_path} is a {ctx} model, but a {cfg.context} run was asked for.",
            hint=f"Run it with {flag}, or give a {cfg.context} model.",
        )
    if model.net_config.get("video_only"):
        log.info("%s is a video-only model: the audio is not used", cfg.model_path)
    return model


@dataclass(frozen=True)
class _Tracked:
    """A bundle with its face track, from the tracking stage to the worker."""

    bundle: Bundle
    track: Track
    delivered_before: int | None  # host time of the bundle the router delivered before it
    cpu_ns: int  # the tracking stage's CPU time on it

    @property
    def t_host_ns(self) -> int:
        return self.bundle.t_host_ns


class _Worker:
    """Runs stages 2-6 on the bundles, one at a time, in RGB order (under a real clock
    stage 2 on a tracking thread of its own, a frame ahead)."""

    def __init__(
        self,
        cfg: LiveConfig,
        model: OnnxModel,
        tracker: FaceTracker,
        features: AudioFeatures,
        outputs: Sequence[LiveOutput],
        preview: Preview | None,
        on_frame: Callable[[LiveFrame], None] | None,
        now_ns: Callable[[], int] | None,
    ) -> None:
        self.cfg = cfg
        self.model = model
        self.tracker = tracker
        self.features = features
        self.outputs = list(outputs)
        self.preview = preview
        self.on_frame = on_frame
        self.now_ns = now_ns
        self.smoother = OutputSmoother(cfg.smoothing)
        self.bundles = BundleSlot(
            shed=cfg.shed_stale_frames and now_ns is not None,
            max_age_ns=cfg.shed_age_ns,
            now_ns=now_ns,
        )
        self.error: BaseException | None = None
        self.audio_stalled = False
        self._zero_crop = np.zeros((CROP_PX, CROP_PX), np.uint8)
        self._zero_mel = np.zeros((cfg.audio_frames, N_MELS), np.float32)
        self.n_bundles_seen = 0
        self.n_outputs = 0
        self.n_video_missing = 0
        self.n_audio_missing = 0
        self.seq: list[int] = []
        self.added: list[int] = []
        self.e2e: list[int] = []
        self.camera: list[int] = []
        self.mic: list[int] = []
        self.cpu: list[int] = []
        self.infer: list[int] = []
        self.router_stats: Callable[[], Mapping[str, Any]] = dict
        self.camera_down: Callable[[], bool] = lambda: False
        """Whether the camera is away now (the router is reopening it)."""
        self.n_audio_only = 0
        self.n_hole_skipped = 0
        self._shedding = cfg.shed_stale_frames and now_ns is not None
        self._next_image_ns = 0
        self._rest_ns = 0  # recent wall time from the network call to the outputs sent
        self._send_ns = 0  # recent wall time from the network's answer to the outputs sent
        self._audio_map: tuple[int, int, float] | None = None  # (sample, host ns, rate)
        self._last_seq = 0
        self._last_t_ns = 0  # time of the last output (video or audio-only)
        self._prev_rgb_t_ns: int | None = None
        self._rgb_period_ns = _DEFAULT_PERIOD_NS
        # With ``track_thread`` (real clock) the tracking runs on a thread of its own, a frame
        # ahead: the worker's wait for a frame's audio (about 25 ms after the frame, at 60
        # fps longer than a frame interval) then overlaps the next frame's decode and tracking.
        self.pipelined = now_ns is not None and cfg.track_thread
        # newest wins there too; its age is the worker's to judge (``_overtaken``), not the slot's
        self.tracked = BundleSlot(shed=self._shedding, max_age_ns=_MS * 1_000_000, now_ns=now_ns)
        self.thread = threading.Thread(target=self._loop, name="avrig-live", daemon=True)
        self.track_thread = threading.Thread(
            target=self._track_loop, name="avrig-track", daemon=True
        )

    def start(self) -> None:
        if self.pipelined:
            self.track_thread.start()
        self.thread.start()

    def join(self) -> None:
        if self.pipelined:
            self.track_thread.join()
        self.thread.join()

    @property
    def shed(self) -> dict[str, int]:
        """Frames dropped by reason, at both hand-overs and by the worker."""
        out = dict(self.bundles.shed)
        for k, v in self.tracked.shed.items():
            out[k] = out.get(k, 0) + v
        return out

    @property
    def n_waiting(self) -> int:
        return self.bundles.n_waiting + self.tracked.n_waiting

    def _track_loop(self) -> None:
        """The tracking thread (real clock): the newest bundle, decoded and tracked, to the
        worker through a second newest-wins slot."""
        try:
            while True:
                try:
                    b = self.bundles.get(timeout=_AUDIO_ONLY_PERIOD_S)
                except queue.Empty:
                    if self.error is not None:
                        break
                    continue
                if b is None:
                    break
                self.tracked.put(self.prepare(b, self.bundles.prev_t_host_ns))  # type: ignore[arg-type]
        except BaseException as e:  # the tracker: stop the run with it
            self.error = e
        finally:
            self.tracked.put(None)

    def _loop(self) -> None:
        source: BundleSlot = self.tracked if self.pipelined else self.bundles
        try:
            while True:
                try:
                    item = source.get(timeout=_AUDIO_ONLY_PERIOD_S)
                except queue.Empty:
                    # no frames: while the camera is away (and under a real clock), the
                    # outputs go on from the audio alone, as the model was trained to
                    if self.now_ns is not None and (self.camera_down() or self._no_frames()):
                        self.process_audio_only()
                    continue
                if item is None:
                    break
                if self.pipelined:
                    self.finish(item)  # type: ignore[arg-type]
                else:
                    self.process(item)
        except BaseException as e:  # the model, an output: stop the run with it
            self.error = e

    def _no_frames(self) -> bool:
        """Whether no frame has come for longer than a hole (``_HOLE_NS``): the camera has
        stopped sending before the router has called it away (its read timeout), so the
        outputs go on from the audio now rather than be filled in late (:meth:`_fill_hole`)."""
        since = self.bundles.since_last_put_ns()
        return since is not None and since > _HOLE_NS

    def process_audio_only(self) -> None:
        """One output from the newest audio window and no video (the camera is away, under
        a real clock): the video input zeroed, its controls easing to neutral; its time is
        the window's, through the audio clock."""
        feats = self.features
        feats.poll()
        amap = self._audio_map
        n = self.cfg.audio_frames
        if amap is None or feats.ended or feats.n_frames < n:
            return
        first, stop = feats.n_frames - n, feats.n_frames
        future = n - PAST_FRAMES - 1
        current_sample = (stop - 1 - future) * HOP_SAMPLES + WIN_SAMPLES // 2
        t = amap[1] + round((current_sample - amap[0]) * 1e9 / amap[2])
        self._audio_only_frame(t, feats.window(first, stop))

    def _fill_hole(self, t_next_ns: int) -> None:
        """Audio-only outputs, one a frame period, for a stretch without video frames
        before ``t_next_ns`` (the camera was away, or its frames were lost) that the idle
        path did not cover already (the worker was behind).

        Only a hole in what the router delivered counts: frames the hand-over shed are not
        a hole (filling them would cost a network call each for outputs already late, and
        the worker would fall further behind with every fill). Under a real clock with
        shedding, a hole frame whose audio came longer than ``shed_age_ns`` ago is skipped
        (counted in ``n_hole_skipped``): it is stale work like a late bundle."""
        prev, amap = self._prev_rgb_t_ns, self._audio_map
        if prev is None or amap is None or t_next_ns - prev <= _HOLE_NS:
            return
        period = self._rgb_period_ns
        t = max(prev, self._last_t_ns) + period
        while t < t_next_ns - period // 2:
            s = amap[0] + (t - amap[1]) * amap[2] / 1e9
            first, stop = window_bounds(s, self.cfg.context)
            self.features.poll(until_frame=stop)
            if self._stale_audio(stop):
                self.n_hole_skipped += 1
            else:
                self._audio_only_frame(t, self.features.window(first, stop))
            t += period

    def _stale_audio(self, stop_frame: int) -> bool:
        """Whether an audio-only output whose window ends at ``stop_frame`` would be sent
        more than ``shed_age_ns`` after the block completing it arrived (shedding only)."""
        if not self._shedding or self.now_ns is None:
            return False
        arrival = self.features.arrival_of((stop_frame - 1) * HOP_SAMPLES + WIN_SAMPLES)
        return arrival is not None and self.now_ns() - arrival > self.cfg.shed_age_ns

    def _audio_only_frame(self, t: int, mel: npt.NDArray[np.float32] | None) -> None:
        if mel is None or t <= self._last_t_ns:
            return
        out = self.model.predict(self._zero_crop, mel, audio_present=True, video_present=False)
        weights, pose = self.smoother.update(out["blendshapes"], out["head_pose"], t, False)
        self._last_t_ns = t
        frame = LiveFrame(
            t_host_ns=t,
            seq=self._last_seq,
            blendshapes=weights,
            head_pose=pose,
            video_ok=False,
            audio_ok=True,
        )
        for o in self.outputs:
            o.send(frame)
        if self.preview is not None:
            self.preview.publish(
                frame, None, _level_db(self.features.last_samples), stats=self.router_stats()
            )
        if self.on_frame is not None:
            self.on_frame(frame)
        self.n_audio_only += 1

    def _overtaken(self, last_input_ns: int) -> bool:
        """Whether the frame in hand, with a newer one waiting, is already older than
        ``shed_age_ns`` (from its last input), or would be sent later than
        ``budget_frames`` frame intervals after it (its age plus what the network call,
        smoothing and sends have taken lately): its rest of the work would only delay the
        newer frame (shedding under a real clock only)."""
        if not self._shedding or self.now_ns is None:
            return False
        age = self.now_ns() - last_input_ns
        budget = self.cfg.budget_frames * self._rgb_period_ns
        late = age > self.cfg.shed_age_ns or age + self._rest_ns > budget
        return late and self._newer_waiting()

    def _late_after_network(self, last_input_ns: int, t_rest_ns: int) -> bool:
        """Whether the frame in hand, its network call done, would now be sent later than
        ``budget_frames`` frame intervals after its last input (its age plus what smoothing
        and the sends have lately taken) while a newer frame waits: the network call ran
        long (the worker lost its core during it, or the call itself was slow), and sending
        this frame would only delay the newer one. Dropped there, it counts as
        ``overtaken`` (shedding under a real clock only). The network's time still feeds
        the estimate of the rest of a frame's work, so the check before the network learns
        of it."""
        if not self._shedding or self.now_ns is None:
            return False
        now = self.now_ns()
        budget = self.cfg.budget_frames * self._rgb_period_ns
        if now - last_input_ns + self._send_ns <= budget or not self._newer_waiting():
            return False
        self._rest_ns += (now - t_rest_ns + self._send_ns - self._rest_ns) // 5
        return True

    def _preview_image(self, rgb: VideoFrame) -> npt.NDArray[np.uint8] | None:
        """The colour frame for the preview, or None (the page keeps its image, or has the
        camera's JPEG already) when one was handed over within the preview's image period
        (``image_period_s``, where the preview has one): it shows no more, and each
        hand-over decodes a JPEG in colour and copies the frame (2.7 MB at 1280x720) on the
        worker's thread. A frame that is a JPEG goes to a preview that takes JPEGs
        (``publish_jpeg``) as it is: no decode here, no encode there."""
        period_ns = round(float(getattr(self.preview, "image_period_s", 0.0)) * 1e9)
        now = self.now_ns() if self.now_ns is not None else time.monotonic_ns()
        if period_ns > 0 and now < self._next_image_ns:
            return None
        self._next_image_ns = now + period_ns
        offer = getattr(self.preview, "publish_jpeg", None)
        if rgb.image is None and rgb.jpeg is not None and callable(offer):
            offer(rgb.jpeg, (rgb.width, rgb.height))
            return None
        return rgb.bgr()

    def _deadline(self, b: Bundle) -> Callable[[], bool]:
        """When to give up waiting for a frame's audio."""
        limit = b.rgb.stamp.t_arrival_ns + self.cfg.wait_ns
        if self.now_ns is not None:
            clock = self.now_ns
            return lambda: clock() >= limit
        # Virtual time: audio arriving later than the limit (in the devices' own stamps) says
        # the block we wait for was lost; a stalled reader is caught by the wall guard.
        guard = time.monotonic() + 5.0
        feats = self.features
        return lambda: feats.latest_arrival_ns >= limit or time.monotonic() > guard

    def _audio(self, b: Bundle) -> tuple[npt.NDArray[np.float32], bool, int | None, int | None]:
        """(log-mel window, audio ok, arrival of the completing block, host time of its last
        sample)."""
        feats = self.features
        w = b.audio
        if (feats.ended and feats.n_frames == 0) or w is None or w.rate_host_hz <= 0:
            feats.poll()
            return self._zero_mel, False, None, None
        self._audio_map = (w.first_sample, w.t0_host_ns, w.rate_host_hz)
        s = w.first_sample + (b.t_host_ns - w.t0_host_ns) * w.rate_host_hz / 1e9
        first, stop = window_bounds(s, self.cfg.context)
        end_sample = (stop - 1) * HOP_SAMPLES + WIN_SAMPLES
        if self.audio_stalled:
            before = feats.latest_arrival_ns
            feats.poll(until_frame=stop)
            ok = feats.n_frames >= stop
            self.audio_stalled = not ok and feats.latest_arrival_ns == before
        else:
            ok = feats.wait_for(stop, self._deadline(b))
            self.audio_stalled = not ok
        mel = feats.window(first, stop) if ok else None
        if mel is None:
            return self._zero_mel, False, None, None
        arrival = feats.arrival_of(end_sample)
        t_last = w.t0_host_ns + round((end_sample - 1 - w.first_sample) * 1e9 / w.rate_host_hz)
        return mel, True, arrival, t_last

    def process(self, b: Bundle) -> None:
        """Stages 2-6 of one bundle on this thread (virtual time, and the tests)."""
        self.finish(self.prepare(b, self.bundles.prev_t_host_ns))

    def prepare(self, b: Bundle, delivered_before: int | None) -> _Tracked:
        """Stage 2: the frame decoded (its luma) and its face tracked."""
        cpu0 = time.thread_time_ns()
        self.n_bundles_seen += 1
        track = self.tracker.update(_tracking_image(b.rgb), b.t_host_ns)
        return _Tracked(b, track, delivered_before, time.thread_time_ns() - cpu0)

    def _newer_waiting(self) -> bool:
        return self.bundles.newer_waiting or self.tracked.newer_waiting

    def finish(self, p: _Tracked) -> None:
        """Stages 3-6 of a tracked frame: audio, network, smoothing, outputs."""
        b, track, delivered_before = p.bundle, p.track, p.delivered_before
        # the frame the router delivered before this one, sent or shed: the camera sent it
        if delivered_before is not None and delivered_before < b.t_host_ns:
            self._prev_rgb_t_ns = max(self._prev_rgb_t_ns or delivered_before, delivered_before)
        self._fill_hole(b.t_host_ns)
        if self._prev_rgb_t_ns is not None and 0 < b.t_host_ns - self._prev_rgb_t_ns < _HOLE_NS:
            self._rgb_period_ns = b.t_host_ns - self._prev_rgb_t_ns
        self._prev_rgb_t_ns = b.t_host_ns
        cpu0 = time.thread_time_ns() - p.cpu_ns
        rgb = b.rgb
        video_ok = bool(track.found and track.crop is not None)
        crop = track.crop if video_ok and track.crop is not None else self._zero_crop
        mel, audio_ok, audio_arrival, t_last_sample = self._audio(b)
        last_input = rgb.stamp.t_arrival_ns
        if audio_arrival is not None:
            last_input = max(last_input, audio_arrival)
        if self._overtaken(last_input):
            self.bundles.drop("overtaken")
            return
        t_rest = self.now_ns() if self.now_ns is not None else 0
        t_inf = time.perf_counter_ns()
        out = self.model.predict(crop, mel, audio_present=audio_ok, video_present=video_ok)
        infer_ns = time.perf_counter_ns() - t_inf
        if self._late_after_network(last_input, t_rest):
            self.bundles.drop("overtaken")
            return
        t_send = self.now_ns() if self.now_ns is not None else 0
        # after audio-only outputs (the camera was away) time goes on from the newest
        t_smooth = max(b.t_host_ns, self._last_t_ns + 1)
        weights, pose = self.smoother.update(
            out["blendshapes"], out["head_pose"], t_smooth, video_ok
        )
        self._last_t_ns, self._last_seq = t_smooth, rgb.stamp.seq
        now = self.now_ns() if self.now_ns is not None else None
        frame = LiveFrame(
            t_host_ns=b.t_host_ns,
            seq=rgb.stamp.seq,
            blendshapes=weights,
            head_pose=pose,
            video_ok=video_ok,
            audio_ok=audio_ok,
            face_box=track.box if video_ok else None,
            added_latency_ns=None if now is None else now - last_input,
            end_to_end_latency_ns=None if now is None else now - b.t_host_ns,
        )
        for o in self.outputs:
            o.send(frame)
        if self.preview is not None:
            self.preview.publish(
                frame,
                self._preview_image(rgb),
                _level_db(self.features.last_samples),
                stats=self.router_stats(),
            )
        if self.on_frame is not None:
            self.on_frame(frame)
        if self.now_ns is not None:
            sent = self.now_ns()
            # what the rest of a frame takes (network, smoothing, sends), smoothed over ~5
            self._rest_ns += (sent - t_rest - self._rest_ns) // 5
            self._send_ns += (sent - t_send - self._send_ns) // 5
            self.added.append(sent - last_input)
            if self.cfg.replay:
                self.e2e.append(sent - rgb.stamp.t_host_ns)  # its due time, replay's clock
            else:
                self.e2e.append(sent - b.t_host_ns)
                self.camera.append(rgb.stamp.t_arrival_ns - b.t_host_ns)
                if audio_arrival is not None and t_last_sample is not None:
                    self.mic.append(audio_arrival - t_last_sample)
        self.seq.append(rgb.stamp.seq)
        self.n_outputs += 1
        self.n_video_missing += not video_ok
        self.n_audio_missing += not audio_ok
        self.infer.append(infer_ns)
        self.cpu.append(time.thread_time_ns() - cpu0)


_GOES_ON = "live outputs continue from the other modality"
_AUDIO_ONLY_PERIOD_S = 1.0 / 60.0
_DEFAULT_PERIOD_NS = 16_666_667
_HOLE_NS = 100_000_000
"""No video frame for this long: the outputs go on from the audio alone, a frame period apart."""
"""While the camera is away, outputs from the audio alone at about a camera's frame rate."""


def _is_end(err: BaseException | None) -> bool:
    return isinstance(err, EndOfStream | ReplayEnd)


def run_live(
    cfg: LiveConfig,
    camera: RGBDCamera,
    microphone: Microphone | None,
    outputs: Sequence[LiveOutput] = (),
    *,
    preview: Preview | None = None,
    on_frame: Callable[[LiveFrame], None] | None = None,
    status: Callable[[str], None] | None = None,
    stop: threading.Event | None = None,
) -> LiveStats:
    """Run live inference until the devices end, ``cfg.seconds`` pass, ``stop`` is set or
    Ctrl-C; returns the stats.

    Opens and closes ``camera`` and ``microphone`` (None: video only, the audio input
    zeroed). The outputs and the preview belong to the caller (opened before, closed
    after); each gets every frame, in order, on the worker thread.

    Raises:
        ModelError: the model file is missing, corrupt, foreign or of the other context.
        DeviceNotFound, DeviceBusy, DevicePermissionDenied, MissingBackend, ModeMismatch:
            opening a device failed.
        DeviceDisconnected, DeviceTimeout: a device failed during the run (frames before it
            were sent).
        OutputError: an output failed.
    """
    model = load_model(cfg)
    tracker: FaceTracker = (
        BackgroundDetectTracker(cfg.face) if cfg.background_detection else FaceTracker(cfg.face)
    )
    tap = AudioTap(microphone) if microphone is not None else None
    features = AudioFeatures(tap.blocks if tap is not None else None)
    now_ns = None if cfg.virtual_time else time.monotonic_ns
    worker = _Worker(cfg, model, tracker, features, outputs, preview, on_frame, now_ns)
    stop = stop if stop is not None else threading.Event()
    router_cfg = RouterConfig(sync=cfg.sync_config(), read_timeout_s=cfg.read_timeout_s)
    router = Router(router_cfg, camera=camera, microphone=tap, on_bundle=worker.bundles.put,
                    now_ns=now_ns)  # fmt: skip

    def health() -> dict[str, Any]:
        r = router.result
        rgb = r.loss.as_dict().get("rgb", {})
        return {
            "bundles": r.n_bundles,
            "incomplete": r.n_incomplete,
            "rgb_received": rgb.get("received", 0),
            "rgb_seq_missing": rgb.get("seq_missing", 0),
            "face_lost": worker.n_video_missing,
            "audio_missing": worker.n_audio_missing,
            "queued": worker.n_waiting,
            "audio_only_frames": worker.n_audio_only,
            "devices": "; ".join(outage_lines(router.outages(), time.monotonic(), _GOES_ON))
            or "ok",
            "shed": worker.shed,
        }

    def camera_down() -> bool:
        return any(o.device == "camera" and o.back_at_s is None for o in router.outages())

    worker.router_stats = health
    worker.camera_down = camera_down
    t0 = time.monotonic()
    result: RouterResult | None = None
    error: BaseException | None = None
    try:
        with _opencv_threads(cfg.opencv_threads), tracker:
            worker.start()
            try:
                with camera:
                    if tap is not None:
                        tap.open()
                    try:
                        router.start()
                        _watch(router, worker, cfg, stop, status, t0)
                        try:
                            result = router.stop(timeout_s=cfg.read_timeout_s * 4 + 30)
                        except (DeviceDisconnected, DeviceTimeout, EndOfStream) as e:
                            result = router.result
                            if not _is_end(e):
                                error = e
                    finally:
                        if router.running:
                            router.stop(timeout_s=cfg.read_timeout_s * 4 + 30)
                        if tap is not None:
                            tap.close()
            finally:
                worker.bundles.put(None)
                worker.join()
    except KeyboardInterrupt:
        if router.running:
            router.stop(timeout_s=cfg.read_timeout_s * 4 + 30)
        raise
    if worker.error is not None:
        raise worker.error
    if error is not None:
        raise error
    return _stats(worker, tracker, result, time.monotonic() - t0, cfg)


@contextlib.contextmanager
def _opencv_threads(n: int | None) -> Iterator[None]:
    """OpenCV's thread count set to ``n`` for the block (a process-wide setting, put back)."""
    if n is None:
        yield
        return
    import cv2  # the face tracker's dependency; imported where it is used

    before = cv2.getNumThreads()
    cv2.setNumThreads(n)
    try:
        yield
    finally:
        cv2.setNumThreads(before)


def _watch(
    router: Router,
    worker: _Worker,
    cfg: LiveConfig,
    stop: threading.Event,
    status: Callable[[str], None] | None,
    t0: float,
) -> None:
    """Wait for the end of the run (devices ended, seconds, stop, a worker error), calling
    ``status`` every interval."""
    next_status = t0 + cfg.status_interval_s
    while router.running and not stop.is_set() and worker.error is None:
        now = time.monotonic()
        if cfg.seconds is not None and now - t0 >= cfg.seconds:
            return
        if status is not None and now >= next_status:
            next_status += cfg.status_interval_s
            line = _status_line(worker, now - t0)
            outages = outage_lines(router.outages(), now, _GOES_ON)
            status(line + "".join(f"  | {o}" for o in outages))
        time.sleep(0.05)


def _status_line(worker: _Worker, elapsed_s: float) -> str:
    recent = worker.added[-120:]
    lat = (
        f"added p50 {_pct_ms(recent, 50):.1f} ms p99 {_pct_ms(recent, 99):.1f} ms"
        if recent
        else "latency n/a"
    )
    return (
        f"{elapsed_s:6.1f} s  {worker.n_outputs} frames  face lost {worker.n_video_missing}  "
        f"audio missing {worker.n_audio_missing}  {lat}"
    )


def _stats(
    worker: _Worker,
    tracker: FaceTracker,
    result: RouterResult | None,
    wall_s: float,
    cfg: LiveConfig,
) -> LiveStats:
    rgb: dict[str, Any] = {}
    if result is not None:
        rgb = result.loss_dict().get("rgb", {})
    dropped = rgb.get("dropped", {}) or {}

    def arr(v: list[int]) -> npt.NDArray[np.int64]:
        return np.asarray(v, dtype=np.int64)

    return LiveStats(
        n_bundles=result.n_bundles if result is not None else worker.n_bundles_seen,
        n_outputs=worker.n_outputs,
        n_video_missing=worker.n_video_missing,
        n_audio_missing=worker.n_audio_missing,
        n_detections=tracker.n_detections,
        n_inline_detections=getattr(tracker, "n_inline_detections", tracker.n_detections),
        rgb_seq_missing=int(rgb.get("seq_missing", 0)),
        rgb_buffer_full=int(dropped.get("buffer_full", 0)),
        shed=worker.shed,
        seq=arr(worker.seq),
        added_ns=arr(worker.added),
        end_to_end_ns=arr(worker.e2e),
        camera_ns=arr(worker.camera),
        microphone_ns=arr(worker.mic),
        cpu_ns=arr(worker.cpu),
        infer_ns=arr(worker.infer),
        detector_cpu_ns=int(getattr(tracker, "background_cpu_ns", 0)),
        wall_s=wall_s,
        router=result,
        context=cfg.context,
        replay=cfg.replay,
        n_audio_only=worker.n_audio_only,
        n_hole_skipped=worker.n_hole_skipped,
    )


__all__ = [
    "AudioFeatures",
    "AudioTap",
    "BackgroundDetectTracker",
    "BundleSlot",
    "LiveConfig",
    "LiveOutput",
    "LiveStats",
    "Preview",
    "load_model",
    "run_live",
]
