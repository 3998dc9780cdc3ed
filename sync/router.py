"""The router: devices -> synchroniser -> session sink and bundle consumers, on threads.

One path serves the OAK, the simulator and :class:`~sync.replay.SessionReplay`: the router
takes an :class:`~capture.protocols.RGBDCamera` and/or a
:class:`~capture.protocols.Microphone` (already opened by the caller, who owns their
lifetimes) and runs

* one reader thread per device: ``read(timeout_s)`` in a loop, enqueue, nothing more (a full
  queue drops the message, counted as ``buffer_full``);
* one pump thread: pushes into the :class:`~sync.synchroniser.Synchroniser`, calls
  ``pop_ready(now)`` and dispatches: every accepted message to the ``sink`` (record mode: all
  streams at full rate, each with its mapped host time) and every bundle to ``on_bundle``
  (the labeller's queue while recording; the inference consumer in live or playback mode).

"now" comes from ``now_ns``: ``time.monotonic_ns`` live; ``None`` means virtual time (a
simulator or replay running faster than real time): the pump then merges the devices in
arrival order (a message goes in once every running device has one queued) and "now" is the
latest arrival pushed, so a reader that runs ahead cannot time out the other device's
bundles, and the run is deterministic.

Stopping: :meth:`Router.stop` (or the end of every device) ends the readers, then the pump
drains the queue, flushes the synchroniser (pending bundles go out marked ``flush``) and
writes the final clocks and loss to the sink. A device error (DeviceDisconnected,
DeviceTimeout) or a sink/consumer error stops the run the same way, keeping what was
recorded, and is re-raised by :meth:`Router.wait` / :meth:`Router.stop`. A replayed take's
end (:class:`~sync.replay.EndOfStream`) is a clean end of that device, not an error.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from types import TracebackType
from typing import Any, Protocol, Self

from capture.errors import ConfigError, EndOfStream
from capture.messages import AudioBlock, DepthFrame, VideoFrame
from capture.protocols import Microphone, RGBDCamera
from sync.accounting import LossReport
from sync.synchroniser import (
    Bundle,
    Forwarded,
    Message,
    StreamName,
    SyncConfig,
    Synchroniser,
    stream_of,
)


class Sink(Protocol):
    """Where the router writes every accepted message (``sync.session_writer.SessionWriter``).

    Each ``write_*`` gets the message and its host time mapped through the stream's fitted
    clock model (mid-exposure for video, the first sample for audio). ``set_clocks`` gets
    ``{stream: ClockModel.as_dict()}`` and ``set_loss`` gets ``LossReport.as_dict()`` (plus
    ``driver_overflows`` for audio), periodically and once more at the end.
    """

    def write_rgb(self, frame: VideoFrame, t_host_ns: int) -> None: ...

    def write_depth(self, frame: DepthFrame, t_host_ns: int) -> None: ...

    def write_audio(self, block: AudioBlock, t_host_ns: int) -> None: ...

    def set_clocks(self, clocks: Mapping[str, Any]) -> None: ...

    def set_loss(self, loss: Mapping[str, Any]) -> None: ...


BundleConsumer = Callable[[Bundle], None]
"""Called on the pump thread for each bundle, in RGB order: enqueue and return quickly."""


@dataclass(frozen=True, slots=True)
class RouterConfig:
    """How the router runs.

    Attributes:
        sync: the synchroniser's config.
        read_timeout_s: each device ``read`` waits at most this; also bounds how long
            ``stop`` takes. A device that times out raises DeviceTimeout, which stops the run.
        queue_size: messages buffered between each reader and the pump (about 11 s of
            60 + 30 fps video, or 10 s of 100 audio blocks/s, at the default).
        poll_s: how long the idle pump waits for a message before checking timeouts.
        metadata_interval_ns: how often (in the router's "now") clocks and loss are
            written to the sink during a run; 0 writes them only at the end.
        block_when_full: what a reader does when the queue is full: wait (back-pressure,
            nothing lost: right for replay and a virtual-time simulator, whose ``read`` can
            run ahead of real time) or drop the message as ``buffer_full`` (right for a live
            device, whose driver must keep being drained). ``None``: wait under virtual
            time (``now_ns=None``), drop under a real clock.
    """

    sync: SyncConfig = field(default_factory=SyncConfig)
    read_timeout_s: float = 1.0
    queue_size: int = 1024
    poll_s: float = 0.005
    metadata_interval_ns: int = 5_000_000_000
    block_when_full: bool | None = None

    def __post_init__(self) -> None:
        if not (self.read_timeout_s > 0 and self.poll_s > 0):
            raise ConfigError(
                "read_timeout_s and poll_s must be positive",
                hint="Use e.g. read_timeout_s=1.0, poll_s=0.005.",
            )
        if self.queue_size < 1 or self.metadata_interval_ns < 0:
            raise ConfigError(
                "queue_size must be >= 1 and metadata_interval_ns >= 0",
                hint="Use the defaults.",
            )


@dataclass(frozen=True, slots=True)
class RouterResult:
    """What a finished run leaves: accounting, clock models, bundle counts, the error."""

    loss: LossReport
    clocks: dict[str, Any]
    n_bundles: int
    n_incomplete: int
    driver_overflows: int
    error: BaseException | None

    def loss_dict(self) -> dict[str, Any]:
        """``loss.as_dict()`` with the microphone driver's own overflow count added."""
        d = self.loss.as_dict()
        if "audio" in d:
            d["audio"]["driver_overflows"] = self.driver_overflows
        return d


class _Reader:
    """One device's reader thread state (its counters are written by that thread only)."""

    def __init__(self, name: str, device: RGBDCamera | Microphone, queue_size: int) -> None:
        self.name = name
        self.device = device
        self.dropped: dict[StreamName, int] = {}
        self.thread: threading.Thread | None = None
        self.ended = False
        self.queue: queue.Queue[Message] = queue.Queue(queue_size)
        self.head: Message | None = None  # the pump's next message from this device


class Router:
    """Runs readers and a pump; see the module docstring.

    Use ``with Router(...) as r: r.wait()`` or ``start()`` / ``stop()``.
    """

    def __init__(
        self,
        config: RouterConfig | None = None,
        *,
        camera: RGBDCamera | None = None,
        microphone: Microphone | None = None,
        sink: Sink | None = None,
        on_bundle: BundleConsumer | None = None,
        now_ns: Callable[[], int] | None = None,
    ) -> None:
        if camera is None and microphone is None:
            raise ConfigError("the router needs a camera or a microphone", hint="Pass one.")
        self.config = config or RouterConfig()
        sync_cfg = self.config.sync
        if camera is None or microphone is None:
            # Bundles do not wait for a stream that no device will deliver.
            sync_cfg = replace(
                sync_cfg,
                expect_depth=sync_cfg.expect_depth and camera is not None,
                expect_audio=sync_cfg.expect_audio and microphone is not None,
            )
        self.sync = Synchroniser(sync_cfg)
        self._microphone = microphone
        self._sink = sink
        self._on_bundle = on_bundle
        self._now_ns = now_ns
        block = self.config.block_when_full
        self._block_when_full = (now_ns is None) if block is None else block
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._done = threading.Event()
        self._error: BaseException | None = None
        self._error_lock = threading.Lock()
        self._readers = [
            _Reader(name, dev, self.config.queue_size)
            for name, dev in (("camera", camera), ("microphone", microphone))
            if dev is not None
        ]
        self._pump: threading.Thread | None = None
        self._n_bundles = 0
        self._n_incomplete = 0
        self._next_meta_ns: int | None = None
        self._result: RouterResult | None = None

    # --- lifetime ------------------------------------------------------------------------

    def start(self) -> None:
        """Start the reader threads and the pump.

        Raises:
            RuntimeError: started twice.
        """
        if self._pump is not None:
            raise RuntimeError("router already started")
        for r in self._readers:
            r.thread = threading.Thread(target=self._read_loop, args=(r,), name=f"avrig-{r.name}")
            r.thread.daemon = True
        self._pump = threading.Thread(target=self._pump_loop, name="avrig-pump", daemon=True)
        self._pump.start()
        for r in self._readers:
            assert r.thread is not None
            r.thread.start()

    def stop(self, timeout_s: float | None = None) -> RouterResult:
        """Stop reading, drain, flush, and return the result.

        Raises:
            DeviceDisconnected, DeviceTimeout: a device failed during the run (everything
                read before it was dispatched).
            TimeoutError: the threads did not finish within ``timeout_s``.
            Exception: whatever the sink or the bundle consumer raised.
        """
        self._stop.set()
        return self.wait(timeout_s)

    def wait(self, timeout_s: float | None = None) -> RouterResult:
        """Wait until every device ended (or :meth:`stop`), and return the result.

        Raises: as :meth:`stop`.
        """
        if self._pump is None:
            raise RuntimeError("router not started")
        if not self._done.wait(timeout_s):
            raise TimeoutError(f"the router did not finish within {timeout_s} s")
        self._pump.join()
        for r in self._readers:
            assert r.thread is not None
            r.thread.join()
        result = self.result
        if result.error is not None:
            raise result.error
        return result

    @property
    def running(self) -> bool:
        return self._pump is not None and not self._done.is_set()

    @property
    def result(self) -> RouterResult:
        """The result so far (final once the run finished)."""
        if self._result is not None:
            return self._result
        return self._make_result()

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.stop()
        else:
            # Already failing: stop and keep what was recorded, but do not mask the error.
            self._stop.set()
            self._done.wait(self.config.read_timeout_s * 4 + 5)

    # --- threads -------------------------------------------------------------------------

    def _fail(self, err: BaseException) -> None:
        with self._error_lock:
            if self._error is None:
                self._error = err
        self._stop.set()

    def _read_loop(self, r: _Reader) -> None:
        timeout_s = self.config.read_timeout_s
        try:
            while not self._stop.is_set():
                msg = r.device.read(timeout_s)
                if self._block_when_full:
                    while not self._stop.is_set():
                        try:
                            r.queue.put(msg, timeout=self.config.poll_s)
                            break
                        except queue.Full:
                            continue
                    else:
                        # stopping with this message in hand: keep it if there is room now
                        try:
                            r.queue.put_nowait(msg)
                        except queue.Full:
                            self._count_drop(r, msg)
                    self._wake.set()
                    continue
                try:
                    r.queue.put_nowait(msg)
                except queue.Full:
                    self._count_drop(r, msg)
                self._wake.set()
        except EndOfStream:
            pass
        except BaseException as e:  # DeviceDisconnected, DeviceTimeout, a backend's bug
            self._fail(e)
        finally:
            r.ended = True
            self._wake.set()

    @staticmethod
    def _count_drop(r: _Reader, msg: Message) -> None:
        s = stream_of(msg)
        r.dropped[s] = r.dropped.get(s, 0) + 1

    def _now(self) -> int:
        return self._now_ns() if self._now_ns is not None else self.sync.latest_arrival_ns

    def _take(self, r: _Reader) -> Message | None:
        """The next message of ``r``: its head, or its queue's next, or None."""
        if r.head is None:
            try:
                r.head = r.queue.get_nowait()
            except queue.Empty:
                return None
        return r.head

    def _next(self) -> Message | None:
        """The next queued message to push, or None for now.

        Under virtual time the devices are merged in arrival order: a message is pushed only
        once every running device has one queued (or has ended), and the earliest goes first.
        So "now" (the latest arrival pushed) never runs ahead of a device whose reader is
        slower, and a run is deterministic whatever the threads do. Under a real clock
        whatever is queued goes, device by device.
        """
        if self._now_ns is not None:
            for r in self._readers:
                if (m := self._take(r)) is not None:
                    r.head = None
                    return m
            return None
        best: _Reader | None = None
        best_t = 0
        for r in self._readers:
            m = self._take(r)
            if m is None:
                if not r.ended:
                    return None  # wait for this device
                m = self._take(r)  # ended: its last put may have landed just now
                if m is None:
                    continue
            if best is None or m.stamp.t_arrival_ns < best_t:
                best, best_t = r, m.stamp.t_arrival_ns
        if best is None:
            return None
        m, best.head = best.head, None
        return m

    def _drained(self) -> bool:
        return all(r.ended and r.head is None and r.queue.empty() for r in self._readers)

    def _dispatch(self, bundles: list[Bundle]) -> None:
        sink = self._sink
        fwd: list[Forwarded] = self.sync.pop_forwarded()
        if sink is not None:
            for f in fwd:
                if isinstance(f.msg, VideoFrame):
                    sink.write_rgb(f.msg, f.t_host_ns)
                elif isinstance(f.msg, DepthFrame):
                    sink.write_depth(f.msg, f.t_host_ns)
                else:
                    sink.write_audio(f.msg, f.t_host_ns)
        for b in bundles:
            self._n_bundles += 1
            self._n_incomplete += not b.complete
            if self._on_bundle is not None:
                self._on_bundle(b)

    def _write_metadata(self, now_ns: int, final: bool) -> None:
        if self._sink is None:
            return
        interval = self.config.metadata_interval_ns
        if not final:
            if interval == 0:
                return
            if self._next_meta_ns is None:
                self._next_meta_ns = now_ns + interval
            if now_ns < self._next_meta_ns:
                return
            self._next_meta_ns = now_ns + interval
        result = self._make_result()
        self._sink.set_clocks(result.clocks)
        self._sink.set_loss(result.loss_dict())

    def _pump_loop(self) -> None:
        cfg = self.config
        sync = self.sync
        try:
            while True:
                self._wake.clear()
                # One message at a time, each followed by pop_ready: a batch would move
                # "now" past bundles whose inputs were in the same batch.
                pushed = 0
                while pushed < 512 and (msg := self._next()) is not None:
                    sync.push(msg)
                    pushed += 1
                    self._dispatch(sync.pop_ready(self._now()))
                now = self._now()
                self._dispatch(sync.pop_ready(now))
                self._write_metadata(now, final=False)
                if self._drained():
                    break
                if not pushed:
                    self._wake.wait(cfg.poll_s)
            self._dispatch(sync.flush())
            self._write_metadata(self._now(), final=True)
        except BaseException as e:  # the sink or the consumer failed
            self._fail(e)
        finally:
            self._result = self._make_result()
            self._done.set()

    def _make_result(self) -> RouterResult:
        extra: dict[str, dict[str, int]] = {}
        for r in self._readers:
            for stream, n in list(r.dropped.items()):
                extra.setdefault(stream, {})["buffer_full"] = n
        mic = self._microphone
        try:
            overflows = int(mic.overflows) if mic is not None else 0
        except Exception:  # a closed device may refuse; the count is advisory
            overflows = 0
        return RouterResult(
            loss=self.sync.accounting().with_extra_drops(extra),
            clocks=self.sync.clocks(),
            n_bundles=self._n_bundles,
            n_incomplete=self._n_incomplete,
            driver_overflows=overflows,
            error=self._error,
        )
