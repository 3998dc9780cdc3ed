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

A device that goes away (``DeviceDisconnected``) and can be reopened (:class:`Reopenable`:
the OAK by serial number, the microphone by name, the simulator, a segmented replay) is
reopened by its reader while the other readers go on, within ``reconnect_timeout_s``; its
next message starts a new clock segment (``Synchroniser.begin_session``) and
:meth:`Router.outages` tells status lines what happened.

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
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from types import TracebackType
from typing import Any, Protocol, Self

from capture.errors import (
    ConfigError,
    DeviceBusy,
    DeviceDisconnected,
    DeviceNotFound,
    DeviceTimeout,
    EndOfStream,
)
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


class Reopenable(Protocol):
    """A device that can be reopened after it went away (the OAK by serial number, the
    microphone by name, the simulator): the router calls ``reconnect`` after a
    ``DeviceDisconnected`` from ``read`` until it returns.

    ``reconnect(timeout_s)`` tries once, waiting at most ``timeout_s``, and returns why the
    device had gone, as the device showed it (``"device reset"``: it came back with its
    clock and sequence numbers restarted; ``"unplugged"``: it had left the bus; ``"reopened"``:
    a stream error, the same device reopened).

    Raises (from ``reconnect``): DeviceNotFound, DeviceBusy, DeviceTimeout or
    DeviceDisconnected while it is not back (the router tries again).
    """

    def reconnect(self, timeout_s: float) -> str: ...


@dataclass(slots=True)
class Outage:
    """A device that went away during a run: when (host monotonic s), why, and whether it
    came back. Written by the device's reader thread; read by status lines."""

    device: str
    error: str
    lost_at_s: float
    back_at_s: float | None = None
    reason: str | None = None
    gave_up: bool = False
    gap_ns: int | None = None
    """Arrival of the device's first message after it came back minus its last before: the
    outage in the devices' time (also under virtual time, where wall time says nothing)."""

    @property
    def duration_s(self) -> float | None:
        """How long nothing came from the device (known once its first message is back)."""
        return None if self.gap_ns is None else self.gap_ns / 1e9

    def line(self, goes_on: str = "recording continues") -> str:
        """What happened, for the operator; ``goes_on`` says what carries on meanwhile."""
        what = {"camera": "camera (RGB + depth)", "microphone": "microphone (audio)"}.get(
            self.device, self.device
        )
        if self.gave_up:
            return f"{what} lost and did not come back: {self.error}"
        if self.back_at_s is None:
            return f"{what} lost, reopening; {goes_on}"
        after = "" if self.duration_s is None else f" after {self.duration_s:.1f} s"
        return f"{what} back{after} ({self.reason}); {goes_on}"


OUTAGE_SHOWN_S = 10.0
"""A device's outage stays on status lines this long (wall time) after it came back."""


def outage_lines(
    outages: list[Outage], now_s: float, goes_on: str = "recording continues"
) -> tuple[str, ...]:
    """The status-line texts of the outages that are current or ended recently."""
    return tuple(
        o.line(goes_on)
        for o in outages
        if o.back_at_s is None or now_s - o.back_at_s <= OUTAGE_SHOWN_S
    )


@dataclass(frozen=True, slots=True)
class _NewSession:
    """Queued by a reader after its device was reopened, before its first new message."""

    streams: tuple[StreamName, ...]
    reason: str


_STREAMS_OF = {"camera": ("rgb", "depth"), "microphone": ("audio",)}
_NOT_BACK_YET = (DeviceNotFound, DeviceBusy, DeviceTimeout, DeviceDisconnected)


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
        reconnect_timeout_s: how long a device that went away (``DeviceDisconnected``) is
            tried again (``reconnect``, see :class:`Reopenable`) while the other devices
            keep being read; 0 ends the run at the first disconnect, as does a device
            without ``reconnect``.
    """

    sync: SyncConfig = field(default_factory=SyncConfig)
    read_timeout_s: float = 1.0
    queue_size: int = 1024
    poll_s: float = 0.005
    metadata_interval_ns: int = 5_000_000_000
    block_when_full: bool | None = None
    reconnect_timeout_s: float = 30.0

    def __post_init__(self) -> None:
        if self.reconnect_timeout_s < 0:
            raise ConfigError(
                f"reconnect_timeout_s must be >= 0, got {self.reconnect_timeout_s}",
                hint="Use 0 to stop at the first disconnect, or e.g. 30.",
            )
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
    segments: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    gaps: list[dict[str, Any]] = field(default_factory=list)
    outages: tuple[Outage, ...] = ()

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
        self.queue: queue.Queue[Message | _NewSession] = queue.Queue(queue_size)
        self.head: Message | None = None  # the pump's next message from this device
        self.last_arrival_ns: int | None = None
        self.reopened: Outage | None = None  # its first message after it came back is due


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
        self._outages: list[Outage] = []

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

    def outages(self) -> list[Outage]:
        """Devices that went away during the run, oldest first (live objects: a current
        outage gets ``back_at_s`` when its device returns)."""
        return list(self._outages)

    def _reopen(self, r: _Reader, err: DeviceDisconnected) -> bool:
        """Reopen ``r``'s device after it went away, while the other readers go on; True
        when it is back (or the run is stopping), False to end the run with ``err``."""
        reconnect = getattr(r.device, "reconnect", None)
        limit_s = self.config.reconnect_timeout_s
        if reconnect is None or limit_s <= 0:
            return False
        outage = Outage(r.name, str(err), time.monotonic())
        self._outages.append(outage)
        deadline = outage.lost_at_s + limit_s
        while not self._stop.is_set():
            try:
                reason = str(reconnect(min(self.config.read_timeout_s, limit_s)))
            except _NOT_BACK_YET as e:
                if isinstance(e, EndOfStream):
                    raise
                if time.monotonic() >= deadline:
                    outage.gave_up = True
                    return False
                self._stop.wait(self.config.poll_s * 20)
                continue
            streams = _STREAMS_OF.get(r.name, ())
            self._put(r, _NewSession(streams, reason))  # type: ignore[arg-type]
            outage.reason, outage.back_at_s = reason, time.monotonic()
            r.reopened = outage
            return True
        return True

    def _put(self, r: _Reader, item: Message | _NewSession) -> None:
        """Queue a marker, waiting for room whatever ``block_when_full`` says."""
        while not self._stop.is_set():
            try:
                r.queue.put(item, timeout=self.config.poll_s)
                break
            except queue.Full:
                continue
        self._wake.set()

    def _read_loop(self, r: _Reader) -> None:
        timeout_s = self.config.read_timeout_s
        try:
            while not self._stop.is_set():
                try:
                    msg = r.device.read(timeout_s)
                except EndOfStream:
                    raise
                except DeviceDisconnected as e:
                    if self._reopen(r, e):
                        continue
                    if self.config.reconnect_timeout_s > 0 and hasattr(r.device, "reconnect"):
                        raise DeviceDisconnected(
                            f"The {r.name} went away and did not come back within "
                            f"{self.config.reconnect_timeout_s:.0f} s ({e.message}).",
                            hint="Check its cable; what was recorded before is kept.",
                        ) from e
                    raise
                t_arrival = msg.stamp.t_arrival_ns
                if r.reopened is not None and r.last_arrival_ns is not None:
                    r.reopened.gap_ns = t_arrival - r.last_arrival_ns
                r.reopened, r.last_arrival_ns = None, t_arrival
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
        """The next message of ``r``: its head, or its queue's next, or None. A reopened
        device's marker is applied on the way (it precedes the device's next message)."""
        while r.head is None:
            try:
                item = r.queue.get_nowait()
            except queue.Empty:
                return None
            if isinstance(item, _NewSession):
                self.sync.begin_session(item.streams, item.reason)
            else:
                r.head = item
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
        set_segments = getattr(self._sink, "set_segments", None)
        if set_segments is not None:
            set_segments(result.segments, result.gaps)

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
        segments = self.sync.segments()
        return RouterResult(
            loss=self.sync.accounting().with_extra_drops(extra),
            clocks=self.sync.clocks(),
            n_bundles=self._n_bundles,
            n_incomplete=self._n_incomplete,
            driver_overflows=overflows,
            error=self._error,
            segments={k: [s.as_dict() for s in v] for k, v in segments.items()},
            gaps=[g.as_dict() for g in self.sync.gaps()],
            outages=tuple(self._outages),
        )
