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

import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any, Self

import numpy as np
import numpy.typing as npt

from capture.errors import DeviceTimeout, EndOfStream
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
from fitting.geometry import project_points
from sim.clocks import CameraClock, MicClock
from sim.config import SimConfig

if TYPE_CHECKING:
    from sim.performance import Performance
    from sim.render import Renderer
    from sim.subject import Subject

NS = 1_000_000_000
# Host time from the world's start to performance time zero: devices warm up first.
WARMUP_NS = 200_000_000
# First camera exposure and first audio sample, relative to performance time zero.
CAMERA_START_NS = 5_000_000
MIC_START_NS = 3_100_000
PREFETCH_FRAMES = 6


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
        render_workers: threads rendering ahead of the consumer.

    The subject, the performance and the renderer are made on first use (``prepare()``),
    since speech synthesis takes about half a second a sentence.
    """

    def __init__(
        self,
        cfg: SimConfig,
        *,
        cache_dir: str | Path | None = None,
        progress: Callable[[str], None] | None = None,
        render_workers: int = 2,
    ) -> None:
        self.cfg = cfg
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        self._progress = progress or (lambda _msg: None)
        self._render_workers = max(1, render_workers)
        self._lock = threading.Lock()
        self._subject: Subject | None = None
        self._performance: Performance | None = None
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

                self._subject = make_subject(self.cfg.subject.seed)
            return self._subject

    @property
    def performance(self) -> Performance:
        with self._lock:
            if self._performance is None:
                from sim.performance import PerformanceConfig, build_performance

                self._progress("synthesising speech (cached after the first run)")
                pcfg = PerformanceConfig(
                    seed=self.cfg.seed,
                    duration_s=self.cfg.duration_s,
                    voice=self.cfg.speech.voice,
                    lead_ms=self.cfg.speech.lead_ms,
                    snr_db=self.cfg.speech.snr_db,
                    babble=self.cfg.speech.babble,
                    kind=self.cfg.kind,
                )
                self._performance = build_performance(pcfg, cache_dir=self.cache_dir)
            return self._performance

    def prepare(self) -> None:
        """Make the subject, the performance and a renderer now rather than on first read."""
        with self._lock:
            if self._prepared:
                return
        _ = self.subject, self.performance
        self.make_renderer()
        with self._lock:
            self._prepared = True

    @property
    def calibration(self) -> CameraCalibration:
        from sim.render import oak_d_calibration

        return oak_d_calibration(self.cfg.camera.width, self.cfg.camera.height)

    def make_renderer(self) -> Renderer:
        from sim.render import RenderConfig, Renderer

        rcfg = RenderConfig(
            width=self.cfg.camera.width,
            height=self.cfg.camera.height,
            condition=self.cfg.video.condition,
        )
        s = self.subject
        return Renderer(self.calibration, s.rig, s.palette, rcfg)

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
    def n_rgb_frames(self) -> int:
        end = self.cfg.duration_s * NS - CAMERA_START_NS
        return int(end // self.camera_clock.period_host_ns) + 1

    @property
    def n_depth_frames(self) -> int:
        return (self.n_rgb_frames - 1) // self.cfg.camera.depth_every + 1

    @property
    def n_audio_blocks(self) -> int:
        clk = self.mic_clock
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
        rig = self.subject.rig
        lm_idx = rig.landmark_vertices
        lm_neutral = rig.neutral_mm[lm_idx]  # (68, 3)
        lm_deltas = rig.deltas_mm[:, lm_idx].reshape(52, -1).astype(np.float64)
        lm_head = lm_neutral[None] + (weights.astype(np.float64) @ lm_deltas).reshape(
            -1, len(lm_idx), 3
        )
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
        }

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


class _SimDevice:
    """Shared lifetime handling of the two simulated devices."""

    def __init__(self, world: SimWorld) -> None:
        self.world = world
        self._open = False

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

    def __enter__(self) -> Self:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def _on_open(self) -> None: ...

    def _on_close(self) -> None: ...

    def _hand_over(self, t_arrival_ns: int, timeout_s: float) -> int:
        """Wait until a message due at ``t_arrival_ns`` may be handed over; its arrival stamp.

        Raises:
            DeviceTimeout: it is not due within ``timeout_s``.
        """
        conductor = self.world.conductor
        if conductor is not None:
            if not conductor.wait_turn(id(self), t_arrival_ns, timeout_s):
                raise DeviceTimeout(
                    f"{type(self).__name__}: the other simulated device did not advance in {timeout_s} s.",
                    hint="Read both simulated devices (one thread each), or close the one not in use.",
                )
            return t_arrival_ns
        if not self.world.sleep_until(t_arrival_ns, timeout_s):
            raise DeviceTimeout(
                f"{type(self).__name__}: no message within {timeout_s} s.",
                hint="Use a read timeout longer than a frame period.",
            )
        return max(t_arrival_ns, time.monotonic_ns())


class SimCamera(_SimDevice):
    """An OAK-like RGB-D camera: 60 fps colour, 30 fps depth registered to it.

    Depth frame ``j`` is taken at the same instant as colour frame ``j * depth_every`` (as an
    OAK with synced sensors) and arrives a few ms later (stereo matching on the device).
    Frames lost in transport leave gaps in the sequence numbers.
    """

    def __init__(self, world: SimWorld) -> None:
        super().__init__(world)
        cam = world.cfg.camera
        self._mode = CameraMode(
            cam.width, cam.height, cam.rgb_fps, cam.width, cam.height, cam.depth_fps
        )
        self._pool: ThreadPoolExecutor | None = None
        self._renders: dict[int, Future[Any]] = {}
        self._local = threading.local()
        self._next = [0, 0]  # next frame index of (rgb, depth)
        self._delivered = [0, 0]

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

    def _on_open(self) -> None:
        self._clock = self.world.camera_clock
        self._n = (self.world.n_rgb_frames, self.world.n_depth_frames)
        self._every = self.world.cfg.camera.depth_every
        self._pool = ThreadPoolExecutor(self.world._render_workers, thread_name_prefix="sim-render")
        self._skip_dropped(0)
        self._skip_dropped(1)
        if self.world.conductor is not None:
            self.world.conductor.join(id(self), self._next_arrival())

    def _on_close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        self._renders.clear()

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

    def _next_arrival(self) -> int:
        return min(self._arrival(0), self._arrival(1))

    def _render(self, k: int) -> Any:
        renderer = getattr(self._local, "renderer", None)
        if renderer is None:
            renderer = self._local.renderer = self.world.make_renderer()
        t_true = int(self._clock.true_time(k))
        t_s = float(self.world.perf_time_s(t_true))
        perf = self.world.performance
        weights = perf.blendshapes(np.array([t_s]))[0]
        pose = perf.head_pose(np.array([t_s]))[0]
        rng = np.random.default_rng([self.world.cfg.seed, 7, k])
        return renderer.render(weights, pose, t_s, rng, with_depth=(k % self._every == 0))

    def _render_future(self, k: int) -> Future[Any]:
        """The render of RGB frame ``k``, queued ahead with the next few frames."""
        assert self._pool is not None
        for ahead in range(k, min(k + PREFETCH_FRAMES, self._n[0])):
            if ahead not in self._renders:
                self._renders[ahead] = self._pool.submit(self._render, ahead)
        for old in [i for i in self._renders if i < k - self._every]:
            del self._renders[old]
        return self._renders[k]

    def read(self, timeout_s: float) -> CameraMessage:
        """The next colour or depth frame, in arrival order.

        Raises:
            EndOfStream: the performance is over.
            DeviceTimeout: no frame is due within ``timeout_s``.
        """
        if not self._open:
            self.open()
        stream = 0 if self._arrival(0) <= self._arrival(1) else 1
        j = self._next[stream]
        if j >= self._n[stream]:
            raise EndOfStream(
                "the simulated performance is over.",
                hint="Use a longer duration_s in the sim config.",
            )
        k = j if stream == 0 else j * self._every
        t_arrival = int(self._clock.arrival(k, stream)[0])
        result = self._render_future(k).result()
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
                stamp, cfg.width, cfg.height, image=result.bgr, exposure_us=cfg.exposure_us
            )
        else:
            msg = DepthFrame(stamp, result.depth_mm, exposure_us=cfg.exposure_us)
        self._next[stream] += 1
        self._delivered[stream] += 1
        self._skip_dropped(stream)
        if self.world.conductor is not None:
            self.world.conductor.advance(id(self), self._next_arrival())
        return msg

    def counts(self) -> dict[str, SimCounts]:
        out = {}
        for stream, name in ((0, "rgb"), (1, "depth")):
            generated = self._next[stream]
            out[name] = SimCounts(
                generated, self._delivered[stream], generated - self._delivered[stream]
            )
        return out


class SimMicrophone(_SimDevice):
    """A USB-like microphone hearing the subject, with room noise, on its own sample clock.

    Blocks lost to an input overflow are not delivered; the next block is flagged and its
    ``first_sample`` skips ahead over the lost samples.
    """

    def __init__(self, world: SimWorld) -> None:
        super().__init__(world)
        mic = world.cfg.mic
        self._mode = AudioMode(rate_hz=mic.rate_hz, block_frames=mic.block_frames)
        self._block = 0
        self._delivered = 0
        self._overflows = 0
        self._pending_overflow = False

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
        self._clock = self.world.mic_clock
        self._n = self.world.n_audio_blocks
        self._skip_lost()
        if self.world.conductor is not None:
            self.world.conductor.join(id(self), self._next_arrival())

    def _skip_lost(self) -> None:
        while self._block < self._n and bool(self._clock.overflowed(self._block)[0]):
            self._block += 1
            self._overflows += 1
            self._pending_overflow = True

    def _next_arrival(self) -> int:
        if self._block >= self._n:
            return np.iinfo(np.int64).max
        return int(self._clock.arrival(self._block)[0])

    def samples(self, first: int, count: int) -> npt.NDArray[np.int16]:
        """The recorded samples ``first .. first + count``: the performance's microphone
        signal resampled onto this microphone's drifting sample clock."""
        perf = self.world.performance
        t_sound = self._clock.sound_time(np.arange(first, first + count))
        pos = (t_sound - self.world.t0_ns) / NS * perf.rate_hz
        return _interpolate(perf.mic_audio, pos)

    def read(self, timeout_s: float) -> AudioBlock:
        """The next block of samples.

        Raises:
            EndOfStream: the performance is over.
            DeviceTimeout: no block is due within ``timeout_s``.
        """
        if not self._open:
            self.open()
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

    def counts(self) -> SimCounts:
        return SimCounts(self._block, self._delivered, self._block - self._delivered)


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
