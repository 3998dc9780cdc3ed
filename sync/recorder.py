"""Recording a take: devices -> router (record mode) -> SessionWriter, with a live status.

:class:`Recorder` opens the camera and the microphone, creates ``<out>/<subject>/<take>.mcap``,
writes the calibration, and runs the :class:`~sync.router.Router` with the writer as its sink
until the take ends:

* the devices end (a simulated performance, a replayed take),
* ``seconds`` of host time have been recorded (the span of the written messages' host
  times, so a virtual-time simulation stops at the same point of its timeline as a real one),
* the operator stops it (Ctrl-C, i.e. KeyboardInterrupt in the thread running
  :meth:`Recorder.run`, or :meth:`Recorder.stop` / the ``stop`` event from another thread),
* or something fails: a device goes away (DeviceDisconnected, DeviceTimeout) or the disk
  fills up (SessionWriteError with ``errno.ENOSPC``).

Every end is clean in the same way: the readers stop, the router drains and flushes the
synchroniser into the writer and writes the final ``avrig.clocks`` and ``avrig.loss``, and the
writer closes the file. After a write error the file keeps every chunk written before it and
has no footer (the reader reads it with a warning; ``avrig recover`` rewrites it). The error
is returned in :attr:`RecordResult.error`, not raised, so the caller can still report the
take.

The status line is computed from what reaches the writer: frames and blocks per second per
stream, drops (every reason), the audio level in dBFS (RMS and peak over the last interval),
each clock's drift in ppm from the fitted models, and the file's growth in MB/s. The counts
are taken on the router's pump thread (the synchroniser is not thread-safe) and the line is
assembled and handed to the ``status`` callback on the thread running :meth:`run`.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from capture.errors import (
    AvrigError,
    ConfigError,
    DeviceDisconnected,
    DeviceTimeout,
    EndOfStream,
)
from capture.messages import NS_PER_S, AudioBlock, DepthFrame, VideoFrame
from capture.protocols import Microphone, RGBDCamera
from sync.accounting import LossReport
from sync.router import Outage, Router, RouterConfig, RouterResult, outage_lines
from sync.session_schema import SessionWriteError
from sync.session_writer import SessionWriter, WriterConfig, take_path

StopReason = Literal["end", "seconds", "stopped", "interrupted", "failed"]
STREAMS = ("rgb", "depth", "audio")


@dataclass(frozen=True, slots=True)
class RecordConfig:
    """One take to record.

    Attributes:
        out_dir: the take goes to ``out_dir/subject/take.mcap``.
        subject, take: plain names (letters, digits, ``.``, ``_``, ``-``).
        seconds: stop after this much recorded host time; ``None`` records until the
            devices end or the operator stops.
        backend: the backend's name, stored in ``avrig.session`` (``oak``, ``sim``, ...).
        status_interval_s: how often the status callback is called.
        virtual_time: the devices run on a virtual host clock (a simulator with virtual
            pacing): the router's "now" is the latest arrival stamp, not the wall clock.
        writer: how the file is written (chunking, fsync).
        router: read timeout, queue size, synchroniser settings.
        session_extra: more ``avrig.session`` entries (e.g. the sim config).
    """

    out_dir: Path
    subject: str
    take: str
    seconds: float | None = None
    backend: str = "unknown"
    status_interval_s: float = 1.0
    virtual_time: bool = False
    writer: WriterConfig = field(default_factory=WriterConfig)
    router: RouterConfig = field(default_factory=RouterConfig)
    session_extra: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        try:
            take_path(self.out_dir, self.subject, self.take)
        except ValueError as e:
            raise ConfigError(str(e), hint="Use a plain name such as S01 or take-003.") from e
        if self.seconds is not None and not (0 < self.seconds < math.inf):
            raise ConfigError(
                f"seconds must be positive, got {self.seconds}",
                hint="Leave --seconds out to record until Ctrl-C.",
            )
        if not 0.05 <= self.status_interval_s <= 60:
            raise ConfigError(
                f"status_interval_s must be within 0.05..60, got {self.status_interval_s}",
                hint="Use 1 s.",
            )
        if not self.backend:
            raise ConfigError("backend name is empty", hint="Name the backend (oak, sim).")

    @property
    def path(self) -> Path:
        return take_path(self.out_dir, self.subject, self.take)


@dataclass(frozen=True, slots=True)
class RecordStatus:
    """One status line's figures.

    Attributes:
        elapsed_s: recorded host time so far (first to last written message).
        rate_hz: messages per second of wall time over the last interval, per stream (audio:
            blocks).
        written: messages written per stream.
        dropped: messages dropped per stream (every reason; the last pump snapshot).
        audio_dbfs, audio_peak_dbfs: RMS and peak level of the audio over the interval,
            dBFS (``-inf`` for digital silence or no audio).
        drift_ppm: fitted drift of each clock (``rgb`` for the camera, ``audio``).
        disk_mb_s: growth of the take's file over the interval, MB (1e6 bytes) per second.
        file_bytes: the file's size now.
        outages: what a device that went away is doing, for the operator (a device lost
            and being reopened, or back after how long and why), while current or for
            ``sync.router.OUTAGE_SHOWN_S`` after it ended.
    """

    elapsed_s: float
    rate_hz: dict[str, float]
    written: dict[str, int]
    dropped: dict[str, int]
    audio_dbfs: float
    audio_peak_dbfs: float
    drift_ppm: dict[str, float]
    disk_mb_s: float
    file_bytes: int
    outages: tuple[str, ...] = ()

    def line(self) -> str:
        """The status as one line of text (see docs/recording.md)."""
        rates = "  ".join(
            f"{name} {self.rate_hz.get(name, 0.0):5.1f}/s"
            for name in STREAMS
            if name in self.written or name in self.rate_hz
        )
        drift = " ".join(
            f"{'cam' if k == 'rgb' else 'mic'} {v:+.1f}"
            for k, v in self.drift_ppm.items()
            if k in ("rgb", "audio")
        )
        level = (
            "  audio   -inf dBFS"
            if not math.isfinite(self.audio_dbfs)
            else f"  audio {self.audio_dbfs:6.1f} dBFS (peak {self.audio_peak_dbfs:5.1f})"
        )
        events = "".join(f"  | {o}" for o in self.outages)
        return (
            f"{self.elapsed_s:7.1f} s  {rates}  drops {sum(self.dropped.values())}{level}"
            f"  drift ppm {drift or '-'}  disk {self.disk_mb_s:5.2f} MB/s{events}"
        )


@dataclass(frozen=True, slots=True)
class RecordResult:
    """A finished take.

    Attributes:
        path: the take's ``.mcap`` file.
        counts: per stream: ``received``, ``written``, ``dropped`` (by reason),
            ``seq_gaps``, ``seq_missing``, ``audio_overflows`` and the rest of the
            synchroniser's accounting (what ``avrig.loss`` holds).
        written: messages written per topic, from the writer.
        duration_s: recorded host time (first to last written message).
        clocks: the fitted clock model of each stream (``ClockModel.as_dict()``).
        stopped: why the take ended.
        error: the device or disk error that ended it, if one did.
        loss: the synchroniser's report (``received == forwarded + dropped``).
        segments: each stream's clock segments (``ClockSegment.as_dict()``): one per device
            session, more where a device reset or was unplugged and came back.
        gaps: the spans between a stream's sessions, with their reasons
            (``StreamGap.as_dict()``).
        outages: the devices that went away during the take (and came back, or not).
    """

    path: Path
    counts: dict[str, dict[str, Any]]
    written: dict[str, int]
    duration_s: float
    clocks: dict[str, Any]
    stopped: StopReason
    error: AvrigError | None
    loss: LossReport | None
    segments: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    gaps: list[dict[str, Any]] = field(default_factory=list)
    outages: tuple[Outage, ...] = ()

    @property
    def ok(self) -> bool:
        return self.error is None


def dbfs(x: float) -> float:
    """An int16 amplitude (RMS or peak) in dB relative to full scale."""
    return 20.0 * math.log10(x / 32768.0) if x > 0 else -math.inf


class _StatusSink:
    """The writer as the router's sink, counting what passes for the status line.

    Runs on the pump thread. Counters are plain ints and floats replaced whole, so the
    thread running :meth:`Recorder.run` may read them without a lock. The synchroniser's
    models and accounting are read here, on the pump thread, every ``interval_ns``.
    """

    def __init__(
        self,
        writer: SessionWriter,
        seconds: float | None,
        interval_ns: int,
        stop: threading.Event,
    ) -> None:
        self.writer = writer
        self.router: Router | None = None
        self.n = dict.fromkeys(STREAMS, 0)
        self.first_ns: int | None = None
        self.last_ns = 0
        self._limit_ns = None if seconds is None else round(seconds * NS_PER_S)
        self._stop = stop
        self.seconds_reached = False
        self._sq = 0.0
        self._sq_n = 0
        self._peak = 0
        self._interval_ns = interval_ns
        self._next_snapshot = 0
        self.drift_ppm: dict[str, float] = {}
        self.dropped: dict[str, int] = {}
        self.sink_cpu_s = 0.0
        """CPU time the pump thread spent inside the writer's methods (for the benchmark)."""

    def _seen(self, stream: str, t_host_ns: int) -> None:
        self.n[stream] += 1
        if self.first_ns is None:
            self.first_ns = t_host_ns
        if t_host_ns > self.last_ns:
            self.last_ns = t_host_ns
            if self._limit_ns is not None and t_host_ns - self.first_ns >= self._limit_ns:
                self.seconds_reached = True
                self._stop.set()
        now = time.monotonic_ns()
        if now >= self._next_snapshot:
            self._next_snapshot = now + self._interval_ns
            self._snapshot()

    def _snapshot(self) -> None:
        if self.router is None:
            return
        # safe: this runs on the pump thread, the synchroniser's owner
        self.drift_ppm = {k: m.drift_ppm for k, m in self.router.sync.models().items()}
        # the router's result adds the readers' buffer_full drops to the synchroniser's
        self.dropped = {k: s.n_dropped for k, s in self.router.result.loss.streams.items()}

    def take_level(self) -> tuple[float, float]:
        """RMS and peak (int16 units) since the last call; resets them."""
        sq, n, peak = self._sq, self._sq_n, self._peak
        self._sq, self._sq_n, self._peak = 0.0, 0, 0
        return (math.sqrt(sq / n) if n else 0.0), float(peak)

    def write_rgb(self, frame: VideoFrame, t_host_ns: int) -> None:
        t = time.thread_time()
        self.writer.write_rgb(frame, t_host_ns)
        self.sink_cpu_s += time.thread_time() - t
        self._seen("rgb", t_host_ns)

    def write_depth(self, frame: DepthFrame, t_host_ns: int) -> None:
        t = time.thread_time()
        self.writer.write_depth(frame, t_host_ns)
        self.sink_cpu_s += time.thread_time() - t
        self._seen("depth", t_host_ns)

    def write_audio(self, block: AudioBlock, t_host_ns: int) -> None:
        t = time.thread_time()
        self.writer.write_audio(block, t_host_ns)
        self.sink_cpu_s += time.thread_time() - t
        x = block.samples.astype(np.float64)
        self._sq += float(np.dot(x, x))
        self._sq_n += x.size
        if x.size:
            self._peak = max(self._peak, int(np.max(np.abs(block.samples.astype(np.int32)))))
        self._seen("audio", t_host_ns)

    def set_clocks(self, clocks: Mapping[str, Any]) -> None:
        self.writer.set_clocks(clocks)

    def set_loss(self, loss: Mapping[str, Any]) -> None:
        self.writer.set_loss(loss)

    def set_segments(self, segments: Mapping[str, Any], gaps: list[Mapping[str, Any]]) -> None:
        self.writer.set_segments(segments, gaps)


@contextlib.contextmanager
def _sigint_deferred() -> Iterator[list[int]]:
    """While the take is being closed, a second Ctrl-C must not cut the close short:
    count it instead (only possible in the main thread, where Python delivers SIGINT)."""
    hits: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield hits
        return
    previous = signal.signal(signal.SIGINT, lambda _sig, _frame: hits.append(1))
    try:
        yield hits
    finally:
        signal.signal(signal.SIGINT, previous)


def _is_end(err: BaseException) -> bool:
    """A finite source ran out (a simulated performance, a replayed take): a clean end."""
    return isinstance(err, EndOfStream)


class Recorder:
    """Records one take from ``camera`` and ``microphone``; see the module docstring.

    Args:
        camera, microphone: the devices, not yet opened (the recorder opens and closes them;
            one of them may be ``None`` for a video-only or audio-only take).
        cfg: what to record where.
        status: called with a :class:`RecordStatus` every ``cfg.status_interval_s`` on the
            thread running :meth:`run`.
        stop: set this event (from any thread) to end the take, as Ctrl-C does.

    Raises (from :meth:`run`, before anything is recorded): the devices' open errors
    (DeviceNotFound, DeviceBusy, DevicePermissionDenied, MissingBackend, ModeMismatch,
    UsbLinkTooSlow); SessionWriteError when the file cannot be created (it exists, the
    folder is not writable). Errors during the take are returned in the result.
    """

    def __init__(
        self,
        camera: RGBDCamera | None,
        microphone: Microphone | None,
        cfg: RecordConfig,
        status: Callable[[RecordStatus], None] | None = None,
        *,
        stop: threading.Event | None = None,
    ) -> None:
        if camera is None and microphone is None:
            raise ConfigError("nothing to record from", hint="Give a camera and a microphone.")
        self.camera = camera
        self.microphone = microphone
        self.cfg = cfg
        self.status = status
        self.stop_event = stop or threading.Event()
        self.sink: _StatusSink | None = None
        self.router: Router | None = None

    def stop(self) -> None:
        """End the take (thread-safe); :meth:`run` then closes it and returns."""
        self.stop_event.set()

    def run(self) -> RecordResult:
        """Record until the take ends (see the module docstring) and return what was written."""
        with contextlib.ExitStack() as devices:
            for dev in (self.camera, self.microphone):
                if dev is not None:
                    devices.enter_context(dev)
            return self._record()

    def _session_info(self) -> dict[str, Any]:
        cfg = self.cfg
        info: dict[str, Any] = {
            "subject": cfg.subject,
            "take": cfg.take,
            "backend": cfg.backend,
            "devices": [d.info for d in (self.camera, self.microphone) if d is not None],
            "seconds_requested": "" if cfg.seconds is None else f"{cfg.seconds:g}",
            "time_base": "virtual" if cfg.virtual_time else "host_monotonic",
        }
        if self.camera is not None:
            info["camera_mode"] = self.camera.mode
        if self.microphone is not None:
            info["audio_mode"] = self.microphone.mode
        info.update(cfg.session_extra)
        return info

    def _record(self) -> RecordResult:
        cfg = self.cfg
        path = cfg.path
        writer = SessionWriter(path, self._session_info(), cfg.writer)
        sink = self.sink = _StatusSink(
            writer, cfg.seconds, round(cfg.status_interval_s * NS_PER_S), self.stop_event
        )
        error: AvrigError | None = None
        stopped: StopReason = "end"
        outcome: RouterResult | None = None
        try:
            if self.camera is not None:
                writer.write_calibration(self.camera.calibration)
            router = self.router = Router(
                cfg.router,
                camera=self.camera,
                microphone=self.microphone,
                sink=sink,
                now_ns=None if cfg.virtual_time else time.monotonic_ns,
            )
            sink.router = router
            router.start()
            try:
                self._watch(router, path)
            except KeyboardInterrupt:
                stopped = "interrupted"
            with _sigint_deferred():
                if stopped != "interrupted":
                    if sink.seconds_reached:
                        stopped = "seconds"
                    elif self.stop_event.is_set() and router.running:
                        stopped = "stopped"
                try:
                    outcome = router.stop(timeout_s=cfg.router.read_timeout_s * 4 + 30)
                except (DeviceDisconnected, DeviceTimeout, SessionWriteError) as e:
                    if _is_end(e):
                        outcome = router.result
                    else:
                        error, stopped = e, "failed"
                except EndOfStream:
                    outcome = router.result
        finally:
            with _sigint_deferred():
                try:
                    writer.close()
                except SessionWriteError as e:
                    if error is None:
                        error, stopped = e, "failed"
        if outcome is None and self.router is not None:
            outcome = self.router.result
        return self._result(path, writer, outcome, stopped, error)

    def _watch(self, router: Router, path: Path) -> None:
        """Wait for the end of the take, calling ``status`` every interval."""
        cfg = self.cfg
        sink = self.sink
        assert sink is not None
        interval = cfg.status_interval_s
        last_t = time.monotonic()
        last_n = dict(sink.n)
        last_bytes = _size(path)
        next_status = last_t + interval
        while router.running and not self.stop_event.is_set():
            self.stop_event.wait(min(0.05, interval))
            now = time.monotonic()
            if self.status is None or now < next_status:
                continue
            next_status += interval * max(1, math.floor((now - next_status) / interval) + 1)
            n, size = dict(sink.n), _size(path)
            dt = max(now - last_t, 1e-9)
            rms, peak = sink.take_level()
            self.status(
                RecordStatus(
                    elapsed_s=0.0
                    if sink.first_ns is None
                    else (sink.last_ns - sink.first_ns) / 1e9,
                    rate_hz={k: (n[k] - last_n[k]) / dt for k in STREAMS if self._has(k)},
                    written=n,
                    dropped=dict(sink.dropped),
                    audio_dbfs=dbfs(rms),
                    audio_peak_dbfs=dbfs(peak),
                    drift_ppm=dict(sink.drift_ppm),
                    disk_mb_s=(size - last_bytes) / dt / 1e6,
                    file_bytes=size,
                    outages=outage_lines(router.outages(), now),
                )
            )
            last_t, last_n, last_bytes = now, n, size

    def _has(self, stream: str) -> bool:
        return self.microphone is not None if stream == "audio" else self.camera is not None

    def _result(
        self,
        path: Path,
        writer: SessionWriter,
        outcome: RouterResult | None,
        stopped: StopReason,
        error: AvrigError | None,
    ) -> RecordResult:
        sink = self.sink
        assert sink is not None
        written_by_topic = writer.written
        counts: dict[str, dict[str, Any]] = {}
        if outcome is not None:
            for name, entry in outcome.loss_dict().items():
                counts[name] = dict(entry)
        for name in STREAMS:
            if name in counts or sink.n[name]:
                counts.setdefault(name, {})["written"] = written_by_topic.get(f"/{name}", 0)
        first = sink.first_ns
        return RecordResult(
            path=path,
            counts=counts,
            written=written_by_topic,
            duration_s=0.0 if first is None else (sink.last_ns - first) / NS_PER_S,
            clocks={} if outcome is None else dict(outcome.clocks),
            stopped=stopped,
            error=error,
            loss=None if outcome is None else outcome.loss,
            segments={} if outcome is None else dict(outcome.segments),
            gaps=[] if outcome is None else list(outcome.gaps),
            outages=() if outcome is None else outcome.outages,
        )


def _size(path: Path) -> int:
    try:
        return os.stat(path).st_size
    except OSError:
        return 0
