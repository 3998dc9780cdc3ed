"""Simulated devices: an OAK-like RGB-D camera and a microphone watching one synthetic subject.

:class:`SimWorld` holds what both devices see: the subject, the performance (speech and
behaviour), the renderer and the true host timeline. ``world.camera`` and
``world.microphone`` are :class:`~capture.protocols.RGBDCamera` and
:class:`~capture.protocols.Microphone` backends like the hardware drivers, each on its own
clock (:mod:`sim.clocks`). ``world.truth()`` is what was rendered, by sequence number.

Pacing:

* ``realtime``: a message is handed over when its arrival time comes on the host's monotonic
  clock, as from a device. Rendering runs ahead in worker threads.
* ``virtual``: messages come as fast as they can be made, stamped on a virtual host clock
  that starts at ``time.monotonic_ns()`` when the world starts. The two devices take turns in
  arrival order (a conductor blocks whichever is ahead), so a consumer reading both in two
  threads sees the same interleaving as in real time, deterministically.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import multiprocessing as mp
import os
import pickle
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from capture.errors import (
    ConfigError,
    DeviceDisconnected,
    DeviceNotFound,
    DeviceTimeout,
    EndOfStream,
)
from capture.messages import (
    AudioBlock,
    AudioMode,
    CameraCalibration,
    CameraMessage,
    CameraMode,
    DepthFrame,
    DeviceInfo,
    Stamp,
    VideoFrame,
)
from capture.protocols import OpenCloseContext
from fitting.geometry import project_points
from sim.clocks import (
    CameraClock,
    CameraSession,
    MicClock,
    MicSession,
    camera_sessions,
    mic_sessions,
)
from sim.config import SimConfig

if TYPE_CHECKING:
    from multiprocessing.pool import AsyncResult, Pool

    from sim.performance import Performance
    from sim.render import Renderer, RigBake
    from sim.subject import Subject

NS = 1_000_000_000
# Host time from the world's start to performance time zero: devices warm up first.
WARMUP_NS = 200_000_000
# First camera exposure and first audio sample, relative to performance time zero.
CAMERA_START_NS = 5_000_000
MIC_START_NS = 3_100_000
PREFETCH_FRAMES = 6  # virtual pacing: frames queued ahead on the render threads
# Realtime pacing: how far the worker processes render ahead of the frame being handed over,
# and how much of it is rendered before the timeline starts (absorbs scheduling jitter).
LOOKAHEAD_S = 0.5
# As sync.session_writer's default, so a recorded sim take keeps the camera's JPEGs as they are.
JPEG_QUALITY = 90
# BLAS and OpenMP pools of one thread in render workers: on 2 shared cores a second BLAS thread
# spins more than it helps (rig.shape costs 8 ms of CPU with two, 0.2 ms with one).
_WORKER_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@dataclass(frozen=True, slots=True)
class RenderedFrame:
    """One camera instant as the device hands it over: the colour frame MJPEG-encoded (as
    an OAK's on-device encoder gives it) and, on depth instants, the registered depth."""

    jpeg: bytes
    depth_mm: npt.NDArray[np.uint16] | None


class FrameMaker:
    """Renders camera frame ``k`` of a take from ``k`` alone, so any thread or worker process
    makes the same frame: the performance gives the weights and pose at the frame's true time
    (relative to performance time zero, which does not depend on when the take starts), the
    rng is seeded by (seed, k), and the colour frame is encoded at ``jpeg_quality``.

    It pickles (the renderer, about 24 MB, and the performance, about 0.2 MB): a worker
    process gets one copy when it starts and then only frame numbers.
    """

    def __init__(
        self,
        renderer: Renderer,
        performance: Performance,
        cfg: SimConfig,
        jpeg_quality: int = JPEG_QUALITY,
    ) -> None:
        self.renderer = renderer
        self.performance = performance
        self.seed = cfg.seed
        self.every = cfg.camera.depth_every
        self.jpeg_quality = jpeg_quality
        # the camera clock with performance time zero at host time 0: true_time(k) is then
        # exactly SimWorld.perf_time_s(camera_clock.true_time(k)) in ns
        self._clock = CameraClock(cfg.camera, CAMERA_START_NS, cfg.seed)
        self._inputs: dict[int, tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]] = {}
        self._inputs_lock = threading.Lock()

    _BLOCK = 30  # frames whose weights and poses are evaluated together

    def t_s(self, k: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Performance time (s) of frame ``k``'s mid-exposure."""
        return np.asarray(self._clock.true_time(k), dtype=np.float64) / NS

    def inputs(self, k: int) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """The 52 weights and the head pose of frame ``k``.

        Evaluated for an aligned block of frames at once (a frame costs about 4 ms on its
        own, 2 ms in a block), so frame ``k``'s inputs do not depend on which thread or
        process asks first.
        """
        b = k // self._BLOCK
        with self._inputs_lock:
            got = self._inputs.get(b)
            if got is None:
                ts = self.t_s(np.arange(b * self._BLOCK, (b + 1) * self._BLOCK))
                got = (self.performance.blendshapes(ts), self.performance.head_pose(ts))
                if len(self._inputs) > 4:
                    self._inputs.pop(min(self._inputs))
                self._inputs[b] = got
        i = k - b * self._BLOCK
        return got[0][i], got[1][i]

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_inputs"] = {}
        del state["_inputs_lock"]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._inputs_lock = threading.Lock()

    def __call__(self, k: int) -> RenderedFrame:
        return self.render(k, *self.inputs(k))

    def render(
        self, k: int, weights: npt.NDArray[np.float64], pose: npt.NDArray[np.float64]
    ) -> RenderedFrame:
        """Frame ``k`` for its :meth:`inputs`."""
        import cv2

        t_s = float(self.t_s(k))
        rng = np.random.default_rng([self.seed, 7, k])
        res = self.renderer.render(weights, pose, t_s, rng, with_depth=(k % self.every == 0))
        ok, buf = cv2.imencode(".jpg", res.bgr, [int(cv2.IMWRITE_JPEG_QUALITY), self.jpeg_quality])
        if not ok:  # pragma: no cover - OpenCV encodes any uint8 BGR image
            raise RuntimeError(f"frame {k}: OpenCV could not encode a JPEG")
        return RenderedFrame(buf.tobytes(), res.depth_mm)


_WORKER: dict[str, FrameMaker] = {}  # the frame maker of a render worker process


def _worker_init(maker_pickle: bytes) -> None:
    maker = pickle.loads(maker_pickle)
    # one process per core: open3d's cast on one thread
    maker.renderer.config = dataclasses.replace(maker.renderer.config, cast_threads=1)
    maker.renderer._noise_bank()
    _WORKER["maker"] = maker


def _worker_render(
    k: int, weights: npt.NDArray[np.float64], pose: npt.NDArray[np.float64]
) -> RenderedFrame:
    return _WORKER["maker"].render(k, weights, pose)


@contextmanager
def _worker_environment() -> Iterator[None]:
    """What the render workers are spawned with.

    The thread-pool variables of ``_WORKER_ENV`` (a spawned process copies the environment;
    any the user set are left alone, ours are removed afterwards). And no ``__main__`` to
    re-run: ``spawn`` imports the parent's main script in every child, which starts the
    take again in a script without an ``if __name__ == "__main__"`` guard; the workers need
    only ``sim.devices``, so the main module is hidden while they are spawned.
    """
    import sys
    import types

    added = {k: v for k, v in _WORKER_ENV.items() if k not in os.environ}
    os.environ.update(added)
    main = sys.modules.get("__main__")
    sys.modules["__main__"] = types.ModuleType("__main__")
    try:
        yield
    finally:
        if main is not None:
            sys.modules["__main__"] = main
        for k in added:
            os.environ.pop(k, None)


class ProcessRenderAhead:
    """Frames of one take rendered ahead, in order, by worker processes (no GIL between them).

    ``request(k_end)`` queues every frame below ``k_end`` not yet queued; ``get(k)`` waits for
    frame ``k``. Frames are handed out once and forgotten.
    """

    def __init__(self, maker: FrameMaker, n_frames: int, processes: int) -> None:
        ctx = mp.get_context("spawn")  # fork would copy the parent's threads' locks
        self._maker = maker  # evaluates the inputs here: once per block, not per worker
        blob = pickle.dumps(maker, protocol=pickle.HIGHEST_PROTOCOL)
        with _worker_environment():
            self._pool: Pool = ctx.Pool(processes, initializer=_worker_init, initargs=(blob,))
        self._n = n_frames
        self._queued = 0
        self._pending: dict[int, AsyncResult[RenderedFrame]] = {}

    def request(self, k_end: int) -> None:
        for k in range(self._queued, min(k_end, self._n)):
            w, pose = self._maker.inputs(k)
            self._pending[k] = self._pool.apply_async(_worker_render, (k, w, pose))
        self._queued = max(self._queued, min(k_end, self._n))

    def wait(self, k_end: int, timeout_s: float) -> bool:
        """Wait until every frame below ``k_end`` is rendered; False on timeout."""
        deadline = time.monotonic() + timeout_s
        for k in sorted(self._pending):
            if k >= k_end:
                break
            self._pending[k].wait(max(deadline - time.monotonic(), 0.0))
            if not self._pending[k].ready():
                return False
        return True

    def get(self, k: int, timeout_s: float) -> RenderedFrame:
        """Frame ``k`` (queued earlier), waiting at most ``timeout_s`` for it.

        Raises:
            DeviceTimeout: the workers have not rendered it in time.
        """
        self.request(k + 1)
        for old in [i for i in self._pending if i < k]:
            del self._pending[old]  # frames skipped (a device reopened mid-take)
        try:
            return self._pending.pop(k).get(max(timeout_s, 0.0))
        except mp.TimeoutError:
            raise DeviceTimeout(
                f"SimCamera: frame {k} was not rendered within {timeout_s:.1f} s.",
                hint='The machine is too busy to render in real time: use pacing = "virtual", '
                "pre-render the take (SimWorld(..., prerender=True)) or a longer read timeout.",
            ) from None

    def close(self) -> None:
        self._pool.terminate()
        self._pool.join()
        self._pending.clear()


class _Conductor:
    """Lets the devices of a virtual-paced world hand over messages in arrival order.

    Each open device posts the arrival time of its next message; a device may hand its
    message over only when no other open device has an earlier one pending.
    """

    def __init__(self) -> None:
        self._cv = threading.Condition()
        self._next: dict[int, int] = {}

    def join(self, key: int, t_next_ns: int) -> None:
        with self._cv:
            self._next[key] = t_next_ns
            self._cv.notify_all()

    def leave(self, key: int) -> None:
        with self._cv:
            self._next.pop(key, None)
            self._cv.notify_all()

    def wait_turn(self, key: int, t_ns: int, timeout_s: float) -> bool:
        with self._cv:
            self._next[key] = t_ns
            self._cv.notify_all()
            return self._cv.wait_for(
                lambda: all(t_ns <= t or k == key for k, t in self._next.items()), timeout_s
            )

    def advance(self, key: int, t_next_ns: int) -> None:
        with self._cv:
            if key in self._next:
                self._next[key] = t_next_ns
            self._cv.notify_all()


@dataclass(frozen=True)
class SimCounts:
    """The simulator's own account of one stream, to check the recorder's against."""

    generated: int
    delivered: int
    dropped: int


class SimWorld:
    """One simulated subject in front of a camera and a microphone.

    Args:
        cfg: the sim config.
        cache_dir: where synthesised speech is cached (default: ``~/.cache/avrig``).
        progress: called with a line of text while slow preparation (speech synthesis) runs.
        render_workers: threads rendering ahead of the consumer under virtual pacing.
        render_processes: worker processes rendering ahead under realtime pacing (0: threads,
            as under virtual pacing). Started by ``prepare()``, before the timeline, with
            the first ``LOOKAHEAD_S`` of frames rendered.
        prerender: render the whole take before its timeline starts (``prepare()`` prints
            a progress line), so realtime playback only hands frames over: for the demo and
            live preview on a machine too slow or too busy to render 60 fps. Holds the take
            in memory: about 45 kB a colour frame and 0.5 MB a depth frame at 640x400
            (about 17 MB a second).

    The subject, the performance and the renderer are made on first use (``prepare()``),
    since speech synthesis takes about half a second a sentence.

    Raises:
        ConfigError: ``render_processes`` is negative.
    """

    def __init__(
        self,
        cfg: SimConfig,
        *,
        cache_dir: str | Path | None = None,
        progress: Callable[[str], None] | None = None,
        render_workers: int = 2,
        render_processes: int = 2,
        prerender: bool = False,
    ) -> None:
        if render_processes < 0:
            raise ConfigError(
                f"render_processes {render_processes} is negative",
                hint="Use 0 (render in threads) or the number of cores to render on.",
            )
        self.cfg = cfg
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        self._progress = progress or (lambda _msg: None)
        self._render_workers = max(1, render_workers)
        self._render_processes = render_processes
        self._prerender = prerender
        self._lock = threading.Lock()
        self._subject: Subject | None = None
        self._performance: Performance | None = None
        self._bake: RigBake | None = None
        self._frame_maker: FrameMaker | None = None
        self._ahead: ProcessRenderAhead | None = None
        self._prerendered: list[RenderedFrame] | None = None
        self._prime_frames = 0
        self._t0_ns: int | None = None
        self._prepared = False
        self.conductor = _Conductor() if cfg.pacing == "virtual" else None
        self._camera: SimCamera | None = None
        self._microphone: SimMicrophone | None = None

    # -- what is simulated --------------------------------------------------------------

    @property
    def subject(self) -> Subject:
        with self._lock:
            if self._subject is None:
                from sim.subject import make_subject

                self._subject = make_subject(self.cfg.subject.seed, self.cfg.subject)
            return self._subject

    @property
    def performance(self) -> Performance:
        with self._lock:
            if self._performance is None:
                from sim.performance import PerformanceConfig, build_performance

                self._progress("synthesising speech (cached after the first run)")
                pcfg = PerformanceConfig.from_sim(self.cfg)
                self._performance = build_performance(pcfg, cache_dir=self.cache_dir)
            return self._performance

    def prepare(self) -> None:
        """Make the subject, the performance and a renderer now rather than on first read;
        under realtime pacing also start the render workers and render the first
        ``LOOKAHEAD_S`` of frames, and with ``prerender`` render the whole take."""
        with self._lock:
            if self._prepared:
                return
        maker = self.frame_maker
        if self._prerender:
            self._prerendered = self._render_all(maker)
        elif self.cfg.pacing == "realtime" and self._render_processes > 0:
            self._start_render_ahead()
        with self._lock:
            self._prepared = True

    @property
    def frame_maker(self) -> FrameMaker:
        """What renders camera frame ``k`` (one per world, shared by the render threads)."""
        _ = self.subject, self.performance
        with self._lock:
            maker = self._frame_maker
        if maker is None:
            maker = FrameMaker(self.make_renderer(), self.performance, self.cfg)
            with self._lock:
                self._frame_maker = maker
        return maker

    @property
    def lookahead_frames(self) -> int:
        return max(1, round(LOOKAHEAD_S * self.cfg.camera.rgb_fps))

    def _start_render_ahead(self) -> ProcessRenderAhead:
        """Start the worker processes and render ahead before the timeline starts.

        First ``LOOKAHEAD_S`` of frames, timing the workers; when they render slower than
        the camera's rate ``r_cam`` at a measured rate ``r``, frame ``k`` due at
        ``k / r_cam`` is ready in time only if ``P >= n * (1 - r / r_cam)`` frames are
        rendered before the start, so that many are (with ``r`` taken 20% lower, for a
        shared machine's swings; the whole take at worst, as with ``prerender``).
        """
        if self._ahead is None:
            n, fps = self.n_rgb_frames, self.cfg.camera.rgb_fps
            look = min(self.lookahead_frames, n)
            self._progress(f"starting {self._render_processes} render workers")
            ahead = ProcessRenderAhead(self.frame_maker, n, self._render_processes)
            ahead.request(look)
            timeout_s = 60.0 + 2.0 * n  # a render of a second or more per frame is broken
            ahead.wait(1, timeout_s)
            t1 = time.monotonic()
            ahead.wait(look, timeout_s)
            rate = (look - 1) / max(time.monotonic() - t1, 1e-6)
            prime = look
            if look > 1 and 0.8 * rate < fps:
                prime = min(n, max(look, math.ceil(n * (1.0 - 0.8 * rate / fps))))
                self._progress(
                    f"rendering at {rate:.0f} fps (below {fps:.0f}): rendering {prime} of "
                    f"{n} frames before the take starts"
                )
                ahead.request(prime)
                ahead.wait(prime, timeout_s)
            self._prime_frames = prime
            self._ahead = ahead
        return self._ahead

    def _stop_render_ahead(self) -> None:
        if self._ahead is not None:
            self._ahead.close()
            self._ahead = None

    def _render_all(self, maker: FrameMaker) -> list[RenderedFrame]:
        """The whole take, in frame order, on the worker processes (threads with none)."""
        n = self.n_rgb_frames
        t0 = time.monotonic()
        out: list[RenderedFrame] = []
        step = max(1, n // 20)

        def report(i: int) -> None:
            if i % step == 0 or i == n:
                rate = i / max(time.monotonic() - t0, 1e-9)
                self._progress(f"pre-rendering frame {i}/{n} ({rate:.1f} fps)")

        if self._render_processes > 0:
            ahead = ProcessRenderAhead(maker, n, self._render_processes)
            try:
                ahead.request(n)
                for k in range(n):
                    out.append(ahead.get(k, timeout_s=600.0))
                    report(k + 1)
            finally:
                ahead.close()
        else:
            with ThreadPoolExecutor(self._render_workers) as pool:
                for k, frame in enumerate(pool.map(maker, range(n))):
                    out.append(frame)
                    report(k + 1)
        return out

    def make_renderer(self) -> Renderer:
        """A renderer of this world's subject; the rig is baked once per world and shared."""
        from sim.render import RenderConfig, Renderer, bake_rig

        rcfg = RenderConfig(
            width=self.cfg.camera.width,
            height=self.cfg.camera.height,
            condition=self.cfg.video.condition,
        )
        s = self.subject
        with self._lock:
            bake = self._bake
        if bake is None:
            bake = bake_rig(s.rig)
            with self._lock:
                self._bake = bake
        return Renderer(self.calibration, s.rig, s.palette, rcfg, bake=bake)

    @property
    def calibration(self) -> CameraCalibration:
        from sim.render import oak_d_calibration

        return oak_d_calibration(self.cfg.camera.width, self.cfg.camera.height)

    # -- the timeline ---------------------------------------------------------------------

    def start(self) -> int:
        """Fix the true host time of performance time zero (on the first device open)."""
        with self._lock:
            if self._t0_ns is None:
                self._t0_ns = time.monotonic_ns() + WARMUP_NS
            return self._t0_ns

    @property
    def t0_ns(self) -> int:
        """True host time of performance time zero."""
        return self.start()

    @property
    def camera_clock(self) -> CameraClock:
        return CameraClock(self.cfg.camera, self.t0_ns + CAMERA_START_NS, self.cfg.seed)

    @property
    def mic_clock(self) -> MicClock:
        return MicClock(self.cfg.mic, self.t0_ns + MIC_START_NS, self.cfg.seed)

    @property
    def camera_sessions(self) -> list[CameraSession]:
        """The camera's sessions: one, or two around a reset (``camera.reset_at_s``)."""
        return camera_sessions(
            self.cfg.camera, self.t0_ns + CAMERA_START_NS, self.cfg.seed, self.n_rgb_frames,
            self.t0_ns,
        )  # fmt: skip

    @property
    def mic_sessions(self) -> list[MicSession]:
        """The microphone's sessions: one, or two around an unplug (``mic.unplug_at_s``)."""
        return mic_sessions(
            self.cfg.mic, self.t0_ns + MIC_START_NS, self.cfg.seed, self.n_audio_blocks,
            self.t0_ns, self.t0_ns + round(self.cfg.duration_s * NS),
        )  # fmt: skip

    @property
    def n_rgb_frames(self) -> int:
        # the period does not depend on the start: a clock at 0 leaves the timeline unfixed
        end = self.cfg.duration_s * NS - CAMERA_START_NS
        return int(end // CameraClock(self.cfg.camera, 0, self.cfg.seed).period_host_ns) + 1

    @property
    def n_depth_frames(self) -> int:
        return (self.n_rgb_frames - 1) // self.cfg.camera.depth_every + 1

    @property
    def n_audio_blocks(self) -> int:
        clk = MicClock(self.cfg.mic, 0, self.cfg.seed)  # the rate does not depend on the start
        end = self.cfg.duration_s * NS - MIC_START_NS
        return int(end * clk.rate_true_hz / NS) // self.cfg.mic.block_frames

    def perf_time_s(self, t_host_ns: npt.ArrayLike) -> npt.NDArray[np.float64]:
        return (np.asarray(t_host_ns, dtype=np.int64) - self.t0_ns).astype(np.float64) / NS

    # -- devices ----------------------------------------------------------------------------

    @property
    def camera(self) -> SimCamera:
        if self._camera is None:
            self._camera = SimCamera(self)
        return self._camera

    @property
    def microphone(self) -> SimMicrophone:
        if self._microphone is None:
            self._microphone = SimMicrophone(self)
        return self._microphone

    def sleep_until(self, t_ns: int, timeout_s: float) -> bool:
        """Real-time pacing: wait until host time ``t_ns``; False if that is past the timeout."""
        wait_ns = t_ns - time.monotonic_ns()
        if wait_ns > timeout_s * NS:
            time.sleep(timeout_s)
            return False
        if wait_ns > 0:
            time.sleep(wait_ns / NS)
        return True

    # -- ground truth -----------------------------------------------------------------------

    def truth(self) -> dict[str, Any]:
        """The truth of the whole take, by sequence number (ARCHITECTURE's truth sidecar)."""
        cam, mic, perf = self.camera_clock, self.mic_clock, self.performance
        rgb_seq = np.arange(self.n_rgb_frames, dtype=np.int64)
        rgb_t = cam.true_time(rgb_seq)
        depth_seq = np.arange(self.n_depth_frames, dtype=np.int64)
        depth_t = cam.true_time(depth_seq * self.cfg.camera.depth_every)
        t_s = self.perf_time_s(rgb_t)
        weights = perf.blendshapes(t_s).astype(np.float32)
        pose = perf.head_pose(t_s).astype(np.float64)
        # the sim face's own semantic points, articulated frame by frame (nonlinear)
        lm_head = self.subject.face.landmarks_batch(weights.astype(np.float64))
        landmarks_2d = project_points(lm_head, pose, self.calibration).astype(np.float32)
        # phones are heard at the microphone mic.latency_ms late; times from audio sample 0
        shift_s = (self.t0_ns + self.cfg.mic.latency_ms * 1e6 - mic.t_start_ns) / NS
        phones = np.array(
            [(p.start_s + shift_s, p.end_s + shift_s, p.label) for p in perf.phones],
            dtype=[("start_s", "f8"), ("end_s", "f8"), ("label", "U8")],
        )
        cam_dropped = cam.dropped(rgb_seq, 0)
        depth_dropped = cam.dropped(depth_seq, 1)
        blocks = np.arange(self.n_audio_blocks, dtype=np.int64)
        return {
            "rgb_seq": rgb_seq,
            "rgb_t_true_ns": rgb_t,
            "rgb_dropped": cam_dropped,
            "depth_seq": depth_seq,
            "depth_t_true_ns": depth_t,
            "depth_dropped": depth_dropped,
            "audio_t0_true_ns": np.int64(mic.t_start_ns),
            "audio_rate_true_hz": np.float64(mic.rate_true_hz),
            "audio_blocks_lost": blocks[mic.overflowed(blocks)],
            "audio_block_frames": np.int64(self.cfg.mic.block_frames),
            "mic_latency_ms": np.float64(self.cfg.mic.latency_ms),
            "camera_drift_ppm": np.float64(self.cfg.camera.drift_ppm),
            "mic_drift_ppm": np.float64(self.cfg.mic.drift_ppm),
            "blendshapes": weights,
            "head_pose": pose,
            "landmarks_2d": landmarks_2d,
            "phones": phones,
            "subject_seed": np.int64(self.cfg.subject.seed),
            "perf_t0_true_ns": np.int64(self.t0_ns),
            **_speech_truth(perf, shift_s),
        } | self._session_truth()  # sessions decide what was dropped where a device reset

    def _session_truth(self) -> dict[str, Any]:
        """The devices' sessions as they really happened (``camera.reset_at_s``,
        ``mic.unplug_at_s``); a take without either has one session each, and then
        ``rgb_device_seq == rgb_seq`` and ``rgb_session`` is all 0.

        Per frame of the take's exposure grid (``rgb_seq``): ``rgb_session`` (-1: the
        camera was down, nothing was exposed), ``rgb_device_seq`` (the sequence number the
        device gave it, -1 when down), ``rgb_dropped`` (lost in transport); the same for
        depth. Per microphone session: ``audio_session_t0_true_ns`` (true host time of the
        session's sample 0), ``audio_session_blocks``; ``audio_blocks_lost`` (first session)
        and ``audio_session_blocks_lost`` (session, block) to overflows. ``events``: what
        happened, with true host times (``kind``, ``t_from_true_ns``, ``t_to_true_ns``).
        """
        every = self.cfg.camera.depth_every
        n_rgb, n_depth = self.n_rgb_frames, self.n_depth_frames
        out: dict[str, Any] = {}
        events = []
        cams = self.camera_sessions
        for stream, n, step, name in ((0, n_rgb, 1, "rgb"), (1, n_depth, every, "depth")):
            session = np.full(n, -1, np.int64)
            seq = np.full(n, -1, np.int64)
            dropped = np.zeros(n, bool)
            for cs in cams:
                count = cs.n_rgb if stream == 0 else cs.n_depth
                lo = cs.first_frame // step
                j = np.arange(count, dtype=np.int64)
                session[lo : lo + count], seq[lo : lo + count] = cs.index, j
                dropped[lo : lo + count] = cs.clock.dropped(j, stream)
            out[f"{name}_session"], out[f"{name}_device_seq"] = session, seq
            out[f"{name}_dropped"] = dropped
        for a, b in itertools.pairwise(cams):
            t_from = int(a.clock.true_time(a.n_rgb - 1)) + 1
            events.append(("camera reset", t_from, int(b.clock.true_time(0))))
        mics = self.mic_sessions
        frames = self.cfg.mic.block_frames
        out["audio_session_t0_true_ns"] = np.array([m.clock.t_start_ns for m in mics], np.int64)
        out["audio_session_blocks"] = np.array([m.n_blocks for m in mics], np.int64)
        lost = [
            (m.index, int(b))
            for m in mics
            for b in np.flatnonzero(m.clock.overflowed(np.arange(m.n_blocks)))
        ]
        out["audio_session_blocks_lost"] = np.array(lost, np.int64).reshape(-1, 2)
        out["audio_blocks_lost"] = np.array([b for s_, b in lost if s_ == 0], np.int64)
        for a, b in itertools.pairwise(mics):
            t_from = int(a.clock.true_time(a.n_blocks * frames))
            events.append(("mic unplugged", t_from, int(b.clock.t_start_ns)))
        out["events"] = np.array(
            events, dtype=[("kind", "U16"), ("t_from_true_ns", "i8"), ("t_to_true_ns", "i8")]
        )
        return out

    def write_truth(self, path: str | Path) -> Path:
        """Write the ``<take>.truth.npz`` sidecar (loads with ``np.load`` without pickle)."""
        p = Path(path)
        np.savez_compressed(p, **self.truth())
        return p

    def counts(self) -> dict[str, SimCounts]:
        """What the devices generated, delivered and dropped so far, per stream."""
        out: dict[str, SimCounts] = {}
        if self._camera is not None:
            out.update(self._camera.counts())
        if self._microphone is not None:
            out["audio"] = self._microphone.counts()
        return out


class _SimDevice(OpenCloseContext):
    """Shared lifetime handling of the two simulated devices."""

    def __init__(self, world: SimWorld) -> None:
        self.world = world
        self._open = False
        self.out_of_turn = 0
        """Virtual pacing: messages handed over without waiting for the other device."""

    def open(self) -> None:
        if self._open:
            return
        # make the subject, the performance and a renderer before the timeline starts:
        # speech synthesis takes seconds, which in real time would make every message late
        self.world.prepare()
        self.world.start()
        self._on_open()
        self._open = True

    def close(self) -> None:
        if not self._open:
            return
        self._open = False
        if self.world.conductor is not None:
            self.world.conductor.leave(id(self))
        self._on_close()

    def _on_open(self) -> None: ...

    def _on_close(self) -> None: ...

    def _hand_over(self, t_arrival_ns: int, timeout_s: float) -> int:
        """Wait until a message due at ``t_arrival_ns`` may be handed over; its arrival stamp.

        Raises:
            DeviceTimeout: realtime pacing, and it is not due within ``timeout_s``.
        """
        conductor = self.world.conductor
        if conductor is not None:
            # Waiting for the other device is only a matter of order, not of time: if it
            # has not advanced within the timeout (a loaded machine, a consumer that holds
            # its reader, or a device nobody reads) this one goes on out of turn. A router
            # merges its devices in arrival order anyway; the stamps are the same.
            if not conductor.wait_turn(id(self), t_arrival_ns, timeout_s):
                self.out_of_turn += 1
            return t_arrival_ns
        if not self.world.sleep_until(t_arrival_ns, timeout_s):
            what = "camera" if isinstance(self, SimCamera) else "microphone"
            raise DeviceTimeout(
                f"The simulated {what} has nothing to send for the next {timeout_s:g} s.",
                hint="Its next message is due later than the read waits: use a longer read "
                'timeout, or pacing = "virtual" in the sim config.',
            )
        return max(t_arrival_ns, time.monotonic_ns())


class SimCamera(_SimDevice):
    """An OAK-like RGB-D camera: 60 fps colour, 30 fps depth registered to it.

    Depth frame ``j`` is taken at the same instant as colour frame ``j * depth_every`` (as an
    OAK with synced sensors) and arrives a few ms later (stereo matching on the device).
    Frames lost in transport leave gaps in the sequence numbers.

    With ``camera.reset_at_s`` the camera resets mid-take, with the symptoms an OAK shows: a
    read raises ``DeviceDisconnected`` (the link broke), the device is not found again for
    ``reset_outage_s``, and when :meth:`reconnect` finds it its device clock and sequence
    numbers start again from zero.
    """

    def __init__(self, world: SimWorld) -> None:
        super().__init__(world)
        cam = world.cfg.camera
        self._mode = CameraMode(
            cam.width, cam.height, cam.rgb_fps, cam.width, cam.height, cam.depth_fps
        )
        self._pool: ThreadPoolExecutor | None = None
        self._ahead: ProcessRenderAhead | None = None
        self._renders: dict[int, Future[RenderedFrame]] = {}
        self._frames: dict[int, RenderedFrame] = {}
        self._next = [0, 0]  # next frame index of (rgb, depth) in the session
        self._passed = [0, 0]  # frames of (rgb, depth) in the sessions before this one
        self._delivered = [0, 0]
        self._late = 0
        self._session = 0
        self._link_down = False

    @property
    def mode(self) -> CameraMode:
        return self._mode

    @property
    def calibration(self) -> CameraCalibration:
        return self.world.calibration

    @property
    def info(self) -> DeviceInfo:
        cfg = self.world.cfg
        return DeviceInfo(
            backend="sim",
            name="Simulated OAK-D",
            serial=f"sim-subject-{cfg.subject.seed}",
            details={"condition": cfg.video.condition, "pacing": cfg.pacing},
        )

    @property
    def late_frames(self) -> int:
        """Frames skipped under realtime pacing because rendering fell behind their time."""
        return self._late

    def _on_open(self) -> None:
        self._sessions = self.world.camera_sessions
        self._enter_session(0)
        self._every = self.world.cfg.camera.depth_every
        world = self.world
        self._ahead = None
        if world._prerendered is None:
            patched = "_render" in vars(self)  # a replaced _render (a pre-rendered loop) stays
            if world.cfg.pacing == "realtime" and world._render_processes > 0 and not patched:
                self._ahead = world._start_render_ahead()
            else:
                self._pool = ThreadPoolExecutor(
                    world._render_workers, thread_name_prefix="sim-render"
                )
        if self.world.conductor is not None:
            self.world.conductor.join(id(self), self._next_arrival())

    def _enter_session(self, index: int) -> None:
        if index > 0:
            self._passed = [self._passed[i] + self._next[i] for i in (0, 1)]
        sess = self._sessions[index]
        self._session = index
        self._clock = sess.clock
        self._first = sess.first_frame
        self._n = (sess.n_rgb, sess.n_depth)
        self._next = [0, 0]
        self._every = self.world.cfg.camera.depth_every
        self._skip_dropped(0)
        self._skip_dropped(1)

    def _on_close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        if self._ahead is not None:
            self.world._stop_render_ahead()
            self._ahead = None
        self._renders.clear()
        self._frames.clear()

    def _skip_dropped(self, stream: int) -> None:
        while self._next[stream] < self._n[stream] and bool(
            self._clock.dropped(self._next[stream], stream)[0]
        ):
            self._next[stream] += 1

    def _arrival(self, stream: int) -> int:
        j = self._next[stream]
        if j >= self._n[stream]:
            return np.iinfo(np.int64).max
        k = j if stream == 0 else j * self._every
        return int(self._clock.arrival(k, stream)[0])

    def _session_over(self) -> bool:
        return self._next[0] >= self._n[0] and self._next[1] >= self._n[1]

    def _reset_due(self) -> bool:
        return self._session_over() and self._session + 1 < len(self._sessions)

    def _link_error_arrival(self) -> int:
        """When the host notices the reset: when the next frame would have arrived."""
        return int(self._clock.arrival(self._n[0], 0)[0])

    def _next_arrival(self) -> int:
        if self._link_down:
            nxt = self._sessions[self._session + 1].clock
            return int(min(nxt.arrival(0, 0)[0], nxt.arrival(0, 1)[0]))
        if self._reset_due():
            return self._link_error_arrival()
        return min(self._arrival(0), self._arrival(1))

    def _render(self, k: int) -> RenderedFrame:
        """Frame ``k`` rendered here (a render thread)."""
        return self.world.frame_maker(k)

    def _frame(self, k: int, wait_s: float) -> RenderedFrame:
        """The take's frame ``k``: pre-rendered, from the worker processes (queued
        ``LOOKAHEAD_S`` ahead) or from the render threads (queued ``PREFETCH_FRAMES`` ahead).
        Depth frame ``j`` is colour frame ``j * depth_every``'s render, so a frame is kept
        until both streams are past it.

        Raises:
            DeviceTimeout: the worker processes did not render it within ``wait_s``.
        """
        pre = self.world._prerendered
        if pre is not None:
            return pre[k]
        for old in [i for i in self._frames if i < k - self._every]:
            del self._frames[old]
        if k in self._frames:
            return self._frames[k]
        if self._ahead is not None:
            self._ahead.request(k + max(self.world.lookahead_frames, self.world._prime_frames))
            frame = self._ahead.get(k, wait_s)
        else:
            assert self._pool is not None
            for ahead in range(k, min(k + PREFETCH_FRAMES, self._first + self._n[0])):
                if ahead not in self._renders:
                    self._renders[ahead] = self._pool.submit(self._render, ahead)
            for old in [i for i in self._renders if i < k]:
                del self._renders[old]
            frame = self._renders.pop(k).result()
        self._frames[k] = frame
        return frame

    def read(self, timeout_s: float) -> CameraMessage:
        """The next colour or depth frame, in arrival order. Colour frames come MJPEG-encoded
        (``image`` is None; ``bgr()`` decodes), as from an OAK's on-device encoder.

        Under realtime pacing a frame the renderer could not make by its time is skipped
        (a sequence gap, counted in :attr:`late_frames`): a loaded machine slows the
        simulated camera down to what it can render instead of stopping the take.

        Raises:
            EndOfStream: the performance is over.
            DeviceDisconnected: the camera reset (``camera.reset_at_s``); call
                :meth:`reconnect`.
            DeviceTimeout: no frame is due within ``timeout_s``.
        """
        if not self._open:
            self.open()
        while True:
            if self._link_down:
                raise self._link_error()
            if self._reset_due():
                self._hand_over(self._link_error_arrival(), timeout_s)
                self._link_down = True
                if self.world.conductor is not None:
                    self.world.conductor.advance(id(self), self._next_arrival())
                raise self._link_error()
            stream = 0 if self._arrival(0) <= self._arrival(1) else 1
            j = self._next[stream]
            if j >= self._n[stream]:
                raise EndOfStream(
                    "the simulated performance is over.",
                    hint="Use a longer duration_s in the sim config.",
                )
            k = j if stream == 0 else j * self._every
            t_arrival = int(self._clock.arrival(k, stream)[0])
            wait_s = max(t_arrival - time.monotonic_ns(), 0) / NS + timeout_s
            try:
                frame = self._frame(self._first + k, wait_s)
            except DeviceTimeout:
                if self.world.cfg.pacing != "realtime":
                    raise
                self._late += 1
                self._advance(stream, delivered=False)
                continue
            break
        t_arrival = self._hand_over(t_arrival, timeout_s)
        cfg = self.world.cfg.camera
        stamp = Stamp(
            t_device_ns=int(self._clock.device_time(k)),
            seq=j,
            clock_id=self._clock.clock_id,
            t_arrival_ns=t_arrival,
            t_host_ns=int(self._clock.host_stamp(k, stream)[0]) if cfg.host_stamps else None,
        )
        msg: CameraMessage
        if stream == 0:
            msg = VideoFrame(
                stamp, cfg.width, cfg.height, jpeg=frame.jpeg, exposure_us=cfg.exposure_us
            )
        else:
            assert frame.depth_mm is not None
            msg = DepthFrame(stamp, frame.depth_mm, exposure_us=cfg.exposure_us)
        self._advance(stream, delivered=True)
        return msg

    def _advance(self, stream: int, *, delivered: bool) -> None:
        self._next[stream] += 1
        self._delivered[stream] += delivered
        self._skip_dropped(stream)
        if self.world.conductor is not None:
            self.world.conductor.advance(id(self), self._next_arrival())

    def _link_error(self) -> DeviceDisconnected:
        return DeviceDisconnected(
            f"Simulated OAK-D {self.info.serial}: the link broke (X_LINK_ERROR); the device "
            "is resetting.",
            hint="It is reopened by serial number when it is back.",
        )

    def reconnect(self, timeout_s: float) -> str:
        """Reopen the camera after a reset, as the OAK driver reopens by serial number.

        Returns ``"device reset"`` (its clock and sequence numbers start again from zero),
        or ``"reopened"`` when the link was not down.

        Raises:
            DeviceNotFound: it is still rebooting after ``timeout_s`` (realtime pacing; under
                virtual pacing the outage is in the time stamps).
        """
        if not self._link_down:
            return "reopened"
        nxt = self._sessions[self._session + 1]
        if self.world.conductor is None and not self.world.sleep_until(
            int(nxt.clock.t_start_ns), timeout_s
        ):
            raise DeviceNotFound(
                f"No OAK with serial {self.info.serial} on the bus yet (it is rebooting).",
                hint="Waiting for it to come back.",
            )
        self._link_down = False
        self._enter_session(self._session + 1)
        if self.world.conductor is not None:
            self.world.conductor.advance(id(self), self._next_arrival())
        return "device reset"

    def counts(self) -> dict[str, SimCounts]:
        out = {}
        for stream, name in ((0, "rgb"), (1, "depth")):
            generated = self._passed[stream] + self._next[stream]
            out[name] = SimCounts(
                generated, self._delivered[stream], generated - self._delivered[stream]
            )
        return out


class SimMicrophone(_SimDevice):
    """A USB-like microphone hearing the subject, with room noise, on its own sample clock.

    Blocks lost to an input overflow are not delivered; the next block is flagged and its
    ``first_sample`` skips ahead over the lost samples.

    With ``mic.unplug_at_s`` it is unplugged mid-take, with the symptoms a USB microphone
    shows: a read raises ``DeviceDisconnected`` (the stream stopped), it is not found for
    ``unplug_s``, and when :meth:`reconnect` finds it again (by name) its stream starts from
    sample 0.
    """

    def __init__(self, world: SimWorld) -> None:
        super().__init__(world)
        mic = world.cfg.mic
        self._mode = AudioMode(rate_hz=mic.rate_hz, block_frames=mic.block_frames)
        self._block = 0
        self._passed = 0
        self._delivered = 0
        self._overflows = 0
        self._pending_overflow = False
        self._session = 0
        self._unplugged = False

    @property
    def mode(self) -> AudioMode:
        return self._mode

    @property
    def info(self) -> DeviceInfo:
        return DeviceInfo(
            backend="sim", name="Simulated microphone", serial=f"sim-mic-{self.world.cfg.seed}"
        )

    @property
    def overflows(self) -> int:
        return self._overflows

    def _on_open(self) -> None:
        _ = self.world.performance
        self._sessions = self.world.mic_sessions
        self._enter_session(0)
        if self.world.conductor is not None:
            self.world.conductor.join(id(self), self._next_arrival())

    def _enter_session(self, index: int) -> None:
        if index > 0:
            self._passed += self._block
        self._session = index
        self._clock = self._sessions[index].clock
        self._n = self._sessions[index].n_blocks
        self._block = 0
        self._pending_overflow = False
        self._skip_lost()

    def _skip_lost(self) -> None:
        while self._block < self._n and bool(self._clock.overflowed(self._block)[0]):
            self._block += 1
            self._overflows += 1
            self._pending_overflow = True

    def _unplug_due(self) -> bool:
        return self._block >= self._n and self._session + 1 < len(self._sessions)

    def _next_arrival(self) -> int:
        if self._unplugged:
            return int(self._sessions[self._session + 1].clock.arrival(0)[0])
        if self._block >= self._n and not self._unplug_due():
            return np.iinfo(np.int64).max
        # at the unplug: when the next block would have arrived
        return int(self._clock.arrival(self._block)[0])

    def samples(self, first: int, count: int) -> npt.NDArray[np.int16]:
        """The recorded samples ``first .. first + count`` of the current session: the
        performance's microphone signal resampled onto this microphone's drifting clock."""
        perf = self.world.performance
        t_sound = self._clock.sound_time(np.arange(first, first + count))
        pos = (t_sound - self.world.t0_ns) / NS * perf.rate_hz
        return _interpolate(perf.mic_audio, pos)

    def read(self, timeout_s: float) -> AudioBlock:
        """The next block of samples.

        Raises:
            EndOfStream: the performance is over.
            DeviceDisconnected: the microphone was unplugged (``mic.unplug_at_s``); call
                :meth:`reconnect`.
            DeviceTimeout: no block is due within ``timeout_s``.
        """
        if not self._open:
            self.open()
        if self._unplugged:
            raise self._stream_error()
        if self._unplug_due():
            self._hand_over(self._next_arrival(), timeout_s)
            self._unplugged = True
            if self.world.conductor is not None:
                self.world.conductor.advance(id(self), self._next_arrival())
            raise self._stream_error()
        b = self._block
        if b >= self._n:
            raise EndOfStream(
                "the simulated performance is over.",
                hint="Use a longer duration_s in the sim config.",
            )
        frames = self._mode.block_frames
        first = b * frames
        samples = self.samples(first, frames)
        t_arrival = self._hand_over(int(self._clock.arrival(b)[0]), timeout_s)
        block = AudioBlock(
            stamp=Stamp(
                t_device_ns=int(self._clock.device_time(first)),
                seq=b,
                clock_id=self._clock.clock_id,
                t_arrival_ns=t_arrival,
                t_host_ns=int(self._clock.adc_stamp(b)[0]),
            ),
            samples=samples,
            rate_hz=self._mode.rate_hz,
            first_sample=first,
            overflow=self._pending_overflow,
        )
        self._pending_overflow = False
        self._block += 1
        self._delivered += 1
        self._skip_lost()
        if self.world.conductor is not None:
            self.world.conductor.advance(id(self), self._next_arrival())
        return block

    def _stream_error(self) -> DeviceDisconnected:
        return DeviceDisconnected(
            f"{self.info.name}: the input stream stopped (the device is gone).",
            hint="It is reopened by name when it is back.",
        )

    def reconnect(self, timeout_s: float) -> str:
        """Reopen the microphone by name after it was unplugged.

        Returns ``"unplugged"`` (it had gone; its stream starts again from sample 0), or
        ``"reopened"`` when it had not gone.

        Raises:
            DeviceNotFound: it is still unplugged after ``timeout_s`` (realtime pacing).
        """
        if not self._unplugged:
            return "reopened"
        nxt = self._sessions[self._session + 1]
        if self.world.conductor is None and not self.world.sleep_until(
            int(nxt.clock.t_start_ns), timeout_s
        ):
            raise DeviceNotFound(
                f"No input device named {self.info.name!r} (it is unplugged).",
                hint="Waiting for it to come back.",
            )
        self._unplugged = False
        self._enter_session(self._session + 1)
        if self.world.conductor is not None:
            self.world.conductor.advance(id(self), self._next_arrival())
        return "unplugged"

    def counts(self) -> SimCounts:
        generated = self._passed + self._block
        return SimCounts(generated, self._delivered, generated - self._delivered)


_LANCZOS_A = 8


def _interpolate(
    signal: npt.NDArray[np.int16], pos: npt.NDArray[np.float64]
) -> npt.NDArray[np.int16]:
    """Band-limited (Lanczos, a=8) interpolation of ``signal`` at fractional sample positions;
    zero outside the signal. Linear interpolation would low-pass the speech by an amount
    that changes with the fractional position as the clocks drift apart."""
    base = np.floor(pos).astype(np.int64)
    frac = pos - base
    taps = np.arange(-_LANCZOS_A + 1, _LANCZOS_A + 1)
    idx = base[:, None] + taps[None, :]
    x = frac[:, None] - taps[None, :]
    kernel = np.sinc(x) * np.sinc(x / _LANCZOS_A)
    kernel[np.abs(x) >= _LANCZOS_A] = 0.0
    valid = (idx >= 0) & (idx < signal.shape[0])
    values = np.where(valid, signal[np.clip(idx, 0, max(signal.shape[0] - 1, 0))], 0).astype(
        np.float64
    )
    out = np.sum(values * kernel, axis=1)
    return np.clip(np.round(out), -32768, 32767).astype(np.int16)


def _speech_truth(perf: Performance, shift_s: float) -> dict[str, Any]:
    """What scores the performance's speech and behaviour, times from audio sample 0:
    ``bilabial_release_s`` (each /p b/ release: the lip gap crossing
    ``sim.visemes.LIPS_CLOSED_GAP``, which is also its burst onset in the audio),
    ``phone_lead_s`` (per row of ``phones``: how far the lips led it), ``expressions``
    (emotions over utterances and silent mouth actions: kind, start_s, end_s, intensity,
    asymmetry), ``articulation`` (the speaker's gain, jaw gain, asymmetry) and, for an
    enrollment take, ``enrollment`` (each prompt's performed span and hold)."""
    n = len(perf.phones)
    lead = (
        perf.delivery.lead_s if perf.delivery is not None else np.full(n, perf.config.lead_ms / 1e3)
    )
    events = (
        perf.layer.truth()
        if perf.layer is not None
        else np.zeros(
            0,
            dtype=[
                ("kind", "U12"),
                ("start_s", "f8"),
                ("end_s", "f8"),
                ("intensity", "f8"),
                ("asymmetry", "f8"),
            ],
        )
    )
    events = events.copy()
    events["start_s"] += shift_s
    events["end_s"] += shift_s
    st = perf.config.style
    out: dict[str, Any] = {
        "bilabial_release_s": perf.bilabial_release_s() + shift_s,
        "phone_lead_s": np.asarray(lead, dtype=np.float64),
        "expressions": events,
        "articulation": np.array([st.gain, st.jaw_gain, st.asymmetry]),
    }
    if perf.enrollment:
        from sim.behaviour import enrollment_truth

        held = enrollment_truth(perf.enrollment)
        for key in ("start_s", "hold_start_s", "release_s", "end_s"):
            held[key] += shift_s
        out["enrollment"] = held
    return out
