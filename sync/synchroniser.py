"""Bundling: each RGB frame with its nearest depth frame and the audio around it.

Messages come in any interleaving across streams (each stream in its own order). Per stream
the synchroniser fits a clock model (``sync.clock``), checks sequence numbers, and buffers
what a bundle may still need. For each RGB frame, in order, it emits a :class:`Bundle`:

* the RGB frame's host time, through the RGB stream's fitted model;
* the depth frame nearest in host time, with its signed offset (depth minus RGB), if one
  lies within ``depth_max_offset_ns``;
* the audio covering ``[t - audio_past_ns, t + audio_future_ns)`` as int16 samples, with the
  index and host time of its first sample (the audio timeline is its sample count, mapped
  through the audio stream's model).

A bundle waits until the next depth frame after it and the audio up to its future edge have
arrived, or until ``now_host_ns >= t + timeout_ns``; it is then emitted marked with what is
missing. No RGB frame is dropped because depth or audio is late. The synchroniser never reads
a clock: ``now_host_ns`` comes from the caller (the max arrival stamp in a virtual-time
simulation, ``time.monotonic_ns()`` live), so tests are fast and deterministic.

Every accepted message also leaves exactly once through :meth:`Synchroniser.pop_forwarded`
(with its mapped host time, once no bundle can need it any more) so that a recorder writes
every stream at full rate; refused messages are counted with a reason (``sync.accounting``).
Memory is bounded: pending RGB frames, buffered depth frames and the audio ring are sized
from the config; the oldest is forced out (emitted or forwarded, never lost) when full.

A device session (the span between a device's start, a reset or reopen, and the next) is a
clock segment: each stream's fit starts again at a reset its ticks show or at
:meth:`Synchroniser.begin_session` (the router reopened the device), and
:meth:`Synchroniser.segments` gives each session's own final model and span (``gaps``: the
spans between them, with their reasons).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from capture.errors import ConfigError
from capture.messages import NS_PER_S, AudioBlock, DepthFrame, VideoFrame
from sync.accounting import LossReport, StreamCounters, freeze
from sync.clock import (
    ClockEvent,
    ClockFitConfig,
    ClockModel,
    ClockSegment,
    OnlineClockFit,
    StreamGap,
    gaps_between,
)

Message = VideoFrame | DepthFrame | AudioBlock
StreamName = Literal["rgb", "depth", "audio"]
EmitReason = Literal["complete", "timeout", "overflow", "flush"]
STREAMS: tuple[StreamName, ...] = ("rgb", "depth", "audio")
_MS = 1_000_000


def stream_of(msg: Message) -> StreamName:
    """The stream a message belongs to, by its type.

    Raises:
        TypeError: not a VideoFrame, DepthFrame or AudioBlock.
    """
    if isinstance(msg, VideoFrame):
        return "rgb"
    if isinstance(msg, DepthFrame):
        return "depth"
    if isinstance(msg, AudioBlock):
        return "audio"
    raise TypeError(f"not a capture message: {type(msg).__name__}")


@dataclass(frozen=True, slots=True)
class SyncConfig:
    """How the synchroniser bundles and how much it may hold.

    Attributes:
        audio_past_ns, audio_future_ns: the audio context around each RGB frame.
        timeout_ns: host time past an RGB frame after which its bundle goes out incomplete.
        depth_max_offset_ns: a depth frame farther than this from the RGB frame is no match.
        expect_depth, expect_audio: whether bundles wait for these streams at all.
        max_pending_rgb: RGB frames waiting for lookahead; beyond it the oldest is emitted.
        max_depth_frames: depth frames buffered for matching; beyond it the oldest is
            forwarded (and can no longer be matched).
        audio_buffer_ns: length of the audio ring; must hold a window plus the timeout.
        clock: how each stream's clock is fitted.
    """

    audio_past_ns: int = 100 * _MS
    audio_future_ns: int = 100 * _MS
    timeout_ns: int = 250 * _MS
    depth_max_offset_ns: int = 50 * _MS
    expect_depth: bool = True
    expect_audio: bool = True
    max_pending_rgb: int = 120
    max_depth_frames: int = 64
    audio_buffer_ns: int = 2 * NS_PER_S
    clock: ClockFitConfig = field(default_factory=ClockFitConfig)

    def __post_init__(self) -> None:
        if min(self.audio_past_ns, self.audio_future_ns) < 0 or self.timeout_ns <= 0:
            raise ConfigError(
                "audio context must be >= 0 and timeout_ns > 0",
                hint="Use e.g. audio_past_ns=audio_future_ns=100 ms, timeout_ns=250 ms.",
            )
        if self.audio_past_ns + self.audio_future_ns == 0 and self.expect_audio:
            raise ConfigError(
                "an empty audio window with expect_audio=True",
                hint="Give an audio context or set expect_audio=False.",
            )
        if self.timeout_ns < self.audio_future_ns:
            raise ConfigError(
                f"timeout_ns ({self.timeout_ns}) is shorter than the audio lookahead "
                f"({self.audio_future_ns}): every bundle would time out",
                hint="Make timeout_ns at least audio_future_ns plus the transport latency.",
            )
        need = self.audio_past_ns + self.audio_future_ns + self.timeout_ns
        if self.audio_buffer_ns < need:
            raise ConfigError(
                f"audio_buffer_ns ({self.audio_buffer_ns}) cannot hold a window plus the "
                f"timeout ({need})",
                hint="Raise audio_buffer_ns (2 s is plenty).",
            )
        if self.max_pending_rgb < 1 or self.max_depth_frames < 2 or self.depth_max_offset_ns < 0:
            raise ConfigError(
                "max_pending_rgb >= 1, max_depth_frames >= 2, depth_max_offset_ns >= 0",
                hint="Use the defaults.",
            )


@dataclass(frozen=True, slots=True)
class AudioWindow:
    """The audio around an RGB frame: a fixed number of samples from ``first_sample``.

    Samples that were never received (a gap, an overflow, not yet arrived at the timeout,
    before the stream started) are zeros and counted in ``missing_samples``.
    """

    samples: npt.NDArray[np.int16]
    first_sample: int
    t0_host_ns: int
    nominal_rate_hz: int
    rate_host_hz: float
    missing_samples: int


@dataclass(frozen=True, slots=True)
class Bundle:
    """One RGB frame with what the synchroniser found for it.

    ``missing`` holds ``"depth"`` (no depth frame within tolerance) and/or ``"audio"`` (no
    audio model yet, or some samples of the window missing). ``reason`` says why the bundle
    went out: everything it waits for had arrived (``complete``: the next depth frame and
    the audio past the window's end; samples lost in a gap are still marked missing),
    ``timeout``, ``overflow`` of the pending queue, or ``flush`` at the end.
    """

    rgb: VideoFrame
    t_host_ns: int
    depth: DepthFrame | None
    depth_t_host_ns: int | None
    depth_offset_ns: int | None
    audio: AudioWindow | None
    missing: frozenset[str]
    reason: EmitReason

    @property
    def complete(self) -> bool:
        return not self.missing


@dataclass(frozen=True, slots=True)
class Forwarded:
    """An accepted message on its way to a recorder, with its mapped host time."""

    stream: StreamName
    msg: Message
    t_host_ns: int


@dataclass(slots=True)
class _Item:
    msg: Message
    tick: int
    pinned_ns: int | None = None  # host time fixed with a model from before a clock reset
    model: ClockModel | None = None  # the model ``t_host_ns`` was mapped with
    t_host_ns: int = 0
    epoch: int = 0  # the clock fit's epoch (device session) the message belongs to


class _AudioRing:
    """The newest ``capacity`` samples of the audio timeline, with a validity mask."""

    def __init__(self, capacity: int) -> None:
        self.cap = capacity
        self.data = np.zeros(capacity, np.int16)
        self.valid = np.zeros(capacity, bool)
        self.start: int | None = None  # first sample index of the epoch
        self.end = 0  # one past the newest sample written

    def reset(self) -> None:
        self.start = None
        self.end = 0
        self.valid[:] = False

    def _put(self, lo: int, values: npt.NDArray[np.int16]) -> None:
        a, b = lo % self.cap, (lo + len(values) - 1) % self.cap + 1
        if a < b:
            self.data[a:b], self.valid[a:b] = values, True
        else:
            k = self.cap - a
            self.data[a:], self.data[:b] = values[:k], values[k:]
            self.valid[a:], self.valid[:b] = True, True

    def write(self, first: int, samples: npt.NDArray[np.int16]) -> None:
        if self.start is None:
            self.start = self.end = first
        gap = first - self.end
        if gap > 0:
            lo = max(self.end, first - self.cap)
            if first - lo >= self.cap:
                self.valid[:] = False
            elif first > lo:
                self._mark_invalid(lo, first)
        if len(samples) >= self.cap:
            samples = samples[-self.cap :]
            first = first + len(samples) - self.cap
        self._put(first, samples)
        self.end = first + len(samples)

    def _mark_invalid(self, lo: int, hi: int) -> None:
        a, b = lo % self.cap, (hi - 1) % self.cap + 1
        if a < b:
            self.valid[a:b] = False
        else:
            self.valid[a:] = False
            self.valid[:b] = False

    def read(self, first: int, n: int) -> tuple[npt.NDArray[np.int16], int]:
        out = np.zeros(n, np.int16)
        if self.start is None:
            return out, n
        lo = max(first, self.end - self.cap, self.start)
        hi = min(first + n, self.end)
        got = 0
        if hi > lo:
            a, b = lo % self.cap, (hi - 1) % self.cap + 1
            o = lo - first
            if a < b:
                out[o : o + hi - lo] = self.data[a:b] * self.valid[a:b]
                got = int(np.count_nonzero(self.valid[a:b]))
            else:
                k = self.cap - a
                out[o : o + k] = self.data[a:] * self.valid[a:]
                out[o + k : o + hi - lo] = self.data[:b] * self.valid[:b]
                got = int(np.count_nonzero(self.valid[a:])) + int(np.count_nonzero(self.valid[:b]))
        return out, n - got


class _Stream:
    def __init__(self) -> None:
        self.counters = StreamCounters()
        self.fit: OnlineClockFit | None = None
        self.last_seq: int | None = None
        self.new_session: str | None = None  # the device was reopened: why (begin_session)
        # per epoch: [t_first, t_last, tick_first, tick_last, n] of the released messages
        self.seg_stats: dict[int, list[int]] = {}
        self.seg_models: dict[int, ClockModel] = {}  # final model of each ended epoch
        self.seg_began: dict[int, str] = {0: "start"}

    def seen(self, item: _Item, t_host_ns: int) -> None:
        st = self.seg_stats.get(item.epoch)
        if st is None:
            self.seg_stats[item.epoch] = [t_host_ns, t_host_ns, item.tick, item.tick, 1]
            return
        st[0], st[1] = min(st[0], t_host_ns), max(st[1], t_host_ns)
        st[2], st[3] = min(st[2], item.tick), max(st[3], item.tick)
        st[4] += 1


class Synchroniser:
    """Bundles RGB frames with depth and audio; accounts for every message.

    Not thread-safe: one thread pushes and pops (the router's pump).
    """

    def __init__(self, config: SyncConfig | None = None) -> None:
        self.config = config or SyncConfig()
        self._streams = {name: _Stream() for name in STREAMS}
        self._rgb: deque[_Item] = deque()
        self._depth: deque[_Item] = deque()
        self._audio_blocks: deque[_Item] = deque()
        self._ring: _AudioRing | None = None
        self._audio_rate_hz = 0
        self._audio_next: int | None = None
        self._forwarded: list[Forwarded] = []
        self._last_rgb_t: int | None = None
        self._bundles: list[Bundle] = []
        self._models: dict[StreamName, ClockModel | None] = dict.fromkeys(STREAMS)
        self._win_model: ClockModel | None = None
        self._win_cache: dict[int, tuple[int, int]] = {}
        self._audio_window_n = 0
        self.latest_arrival_ns = 0
        """The largest arrival stamp pushed: "now" for a virtual-time run."""

    # --- input ---------------------------------------------------------------------------

    def begin_session(
        self, streams: tuple[StreamName, ...] | list[StreamName], reason: str
    ) -> None:
        """The device delivering ``streams`` was reopened (``reason``: ``device reset``,
        ``unplugged``, ``reopened``): the next message of each starts a new clock segment,
        whatever its ticks say, so no model is fitted across the two sessions.

        Raises:
            ValueError: an unknown stream or reason.
        """
        from sync.clock import SEGMENT_STARTS

        if reason not in SEGMENT_STARTS or reason == "start":
            raise ValueError(f"unknown session start {reason!r}; known: {SEGMENT_STARTS[1:]}")
        for name in streams:
            if name not in self._streams:
                raise ValueError(f"unknown stream {name!r}")
            self._streams[name].new_session = reason

    def push(self, msg: Message) -> bool:
        """Take one message; False when it was dropped (and counted with its reason).

        Raises:
            TypeError: not a capture message.
            ValueError: an audio block's rate differs from the stream's.
        """
        name = stream_of(msg)
        st = self._streams[name]
        c = st.counters
        c.received += 1
        stamp = msg.stamp
        self.latest_arrival_ns = max(self.latest_arrival_ns, stamp.t_arrival_ns)
        if isinstance(msg, AudioBlock):
            tick, span = msg.first_sample, msg.n_samples
            if st.fit is None:
                self._start_audio(msg)
            elif msg.rate_hz != self._audio_rate_hz:
                c.received -= 1
                raise ValueError(f"audio rate changed from {self._audio_rate_hz} to {msg.rate_hz}")
        else:
            tick, span = stamp.t_device_ns, 0
            if st.fit is None:
                st.fit = OnlineClockFit(stamp.clock_id, self.config.clock)
        fit = st.fit
        assert fit is not None
        verdict = fit.classify(tick, stamp.t_arrival_ns, span_ticks=span)
        reopened, st.new_session = st.new_session, None
        old_model = self._models[name]
        forced = reopened is not None and old_model is not None
        if forced:
            verdict = "reset"
        if verdict == "reset":
            assert old_model is not None
            st.seg_models[fit.epoch] = old_model
            st.seg_began[fit.epoch + 1] = reopened if reopened is not None else "clock reset"
            self._on_reset(name, fit)
            st.last_seq = None
        elif st.last_seq is not None and stamp.seq <= st.last_seq:
            c.drop("duplicate_seq")
            return False
        elif verdict == "bad_timestamp":
            c.drop("bad_timestamp")
            return False
        if isinstance(msg, AudioBlock) and self._audio_next is not None:
            if msg.first_sample < self._audio_next:
                c.drop("sample_overlap")
                return False
        fit.add(tick, stamp.t_arrival_ns, stamp.t_host_ns, span_ticks=span, new_session=forced)
        self._refresh_model(name)
        c.clock_resets = fit.n_resets
        c.time_gaps = fit.n_gaps
        # Audio gaps are counted on the sample timeline (in _push_audio): drivers number
        # audio blocks differently (block count, or first sample index).
        if name != "audio" and st.last_seq is not None and stamp.seq > st.last_seq + 1:
            c.seq_gaps += 1
            c.seq_missing += stamp.seq - st.last_seq - 1
        st.last_seq = stamp.seq
        item = _Item(msg, tick, epoch=fit.epoch)
        if isinstance(msg, VideoFrame):
            self._rgb.append(item)
            while len(self._rgb) > self.config.max_pending_rgb:
                self._emit(self._rgb.popleft(), self.latest_arrival_ns, "overflow")
        elif isinstance(msg, DepthFrame):
            self._depth.append(item)
            while len(self._depth) > self.config.max_depth_frames:
                self._forward("depth", self._depth.popleft())
        else:
            self._push_audio(msg, item)
        return True

    def _start_audio(self, block: AudioBlock) -> None:
        st = self._streams["audio"]
        self._audio_rate_hz = block.rate_hz
        st.fit = OnlineClockFit(
            block.stamp.clock_id,
            self.config.clock,
            unit="sample",
            nominal_ns_per_tick=NS_PER_S / block.rate_hz,
        )
        cap = math.ceil(self.config.audio_buffer_ns * block.rate_hz / NS_PER_S)
        self._ring = _AudioRing(cap)
        cfg = self.config
        self._audio_window_n = round(
            (cfg.audio_past_ns + cfg.audio_future_ns) * block.rate_hz / NS_PER_S
        )

    def _push_audio(self, block: AudioBlock, item: _Item) -> None:
        c = self._streams["audio"].counters
        assert self._ring is not None
        if block.overflow:
            c.audio_overflows += 1
        if self._audio_next is not None and block.first_sample > self._audio_next:
            c.seq_gaps += 1
            c.audio_missing_samples += block.first_sample - self._audio_next
        self._ring.write(block.first_sample, block.samples)
        self._audio_next = block.first_sample + block.n_samples
        self._audio_blocks.append(item)
        # Blocks whose samples the ring no longer holds cannot be bundled: forward them.
        oldest = self._ring.end - self._ring.cap
        while self._audio_blocks:
            b = self._audio_blocks[0].msg
            assert isinstance(b, AudioBlock)
            if b.first_sample + b.n_samples > oldest:
                break
            self._forward("audio", self._audio_blocks.popleft())

    def _refresh_model(self, name: StreamName) -> None:
        """Update the model each stream is mapped with after ``name``'s fit took a reading.

        RGB and depth frames of one camera share its clock (same ``clock_id``): depth is then
        mapped through the RGB fit, which has twice the readings, so the two streams agree
        exactly (the RGB-depth offsets are device-clock differences times the drift) and the
        depth mapping converges as fast as the RGB one. Each stream keeps its own fit for
        resets and as a cross-check; while their epochs differ (one saw a reset, the other
        not yet), each maps through its own.
        """
        fit = self._streams[name].fit
        assert fit is not None
        self._models[name] = fit.model
        if name == "audio":
            return
        rgb, depth = self._streams["rgb"].fit, self._streams["depth"].fit
        if depth is None:
            return
        shared = (
            rgb is not None
            and rgb.clock_id == depth.clock_id
            and rgb.epoch == depth.epoch
            and rgb.n_points > 0
        )
        if shared and rgb is not None:
            self._models["depth"] = rgb.model
        elif rgb is not None and rgb.clock_id == depth.clock_id and rgb.epoch > depth.epoch:
            # the camera was reopened and RGB is already in its new session, depth not yet:
            # depth's last frames of the old session map through RGB's final model of it
            old = self._streams["rgb"].seg_models.get(depth.epoch)
            self._models["depth"] = old if old is not None else depth.model
        else:
            self._models["depth"] = depth.model

    def _on_reset(self, name: StreamName, fit: OnlineClockFit) -> None:
        """Fix the host times of this stream's buffered messages with the old model."""
        old = self._models[name]
        assert old is not None
        if name == "rgb":
            items: deque[_Item] = self._rgb
        elif name == "depth":
            items = self._depth
        else:
            # A new audio epoch is a new timeline: the old samples go out as they are.
            while self._audio_blocks:
                it = self._audio_blocks.popleft()
                if it.pinned_ns is None:
                    it.pinned_ns = old.to_host(it.tick)
                self._forward("audio", it)
            assert self._ring is not None
            self._ring.reset()
            self._audio_next = None
            return
        for it in items:
            if it.pinned_ns is None:
                it.pinned_ns = old.to_host(it.tick)

    # --- output --------------------------------------------------------------------------

    def _host(self, name: StreamName, item: _Item) -> int:
        if item.pinned_ns is not None:
            return item.pinned_ns
        model = self._models[name]
        if item.model is not model:
            assert model is not None
            item.model, item.t_host_ns = model, int(model.to_host(item.tick))
        return item.t_host_ns

    def _forward(self, name: StreamName, item: _Item) -> None:
        st = self._streams[name]
        st.counters.forwarded += 1
        t = self._host(name, item)
        st.seen(item, t)
        self._forwarded.append(Forwarded(name, item.msg, t))

    def _audio_window_start(self, t_host_ns: int) -> tuple[int, int] | None:
        model = self._models["audio"]
        if model is None:
            return None
        if self._win_model is not model or len(self._win_cache) > 512:
            self._win_model, self._win_cache = model, {}
        w = self._win_cache.get(t_host_ns)
        if w is None:
            cfg = self.config
            first = math.floor(model.to_tick(t_host_ns - cfg.audio_past_ns) + 0.5)
            w = first, self._audio_window_n
            self._win_cache[t_host_ns] = w
        return w

    def _ready(self, t: int, now_host_ns: int) -> EmitReason | None:
        """``complete`` when every input a bundle at ``t`` waits for is in, ``timeout``
        when not but its time is up, else None (wait)."""
        cfg = self.config
        if cfg.expect_depth:
            if not self._depth or self._host("depth", self._depth[-1]) < t:
                return "timeout" if now_host_ns >= t + cfg.timeout_ns else None
        if cfg.expect_audio:
            w = self._audio_window_start(t)
            if w is None or self._ring is None or self._ring.end < w[0] + w[1]:
                return "timeout" if now_host_ns >= t + cfg.timeout_ns else None
        return "complete"

    def _emit(self, item: _Item, now_host_ns: int, reason: EmitReason) -> Bundle:
        cfg = self.config
        t = self._host("rgb", item)
        missing: set[str] = set()
        depth_item, depth_t = None, None
        best = cfg.depth_max_offset_ns + 1
        for d in self._depth:
            td = self._host("depth", d)
            if abs(td - t) < best:
                best, depth_item, depth_t = abs(td - t), d, td
            elif td > t:
                break
        if depth_item is None:
            missing.add("depth")
        audio = None
        w = self._audio_window_start(t)
        audio_model = self._models["audio"]
        if w is not None and self._ring is not None and audio_model is not None:
            samples, n_missing = self._ring.read(*w)
            samples.flags.writeable = False
            audio = AudioWindow(
                samples=samples,
                first_sample=w[0],
                t0_host_ns=int(audio_model.to_host(w[0])),
                nominal_rate_hz=self._audio_rate_hz,
                rate_host_hz=audio_model.rate_hz,
                missing_samples=n_missing,
            )
            if n_missing:
                missing.add("audio")
        elif cfg.expect_audio:
            missing.add("audio")
        assert isinstance(item.msg, VideoFrame)
        depth = None if depth_item is None else depth_item.msg
        assert depth is None or isinstance(depth, DepthFrame)
        bundle = Bundle(
            rgb=item.msg,
            t_host_ns=t,
            depth=depth,
            depth_t_host_ns=depth_t,
            depth_offset_ns=None if depth_t is None else depth_t - t,
            audio=audio,
            missing=frozenset(missing),
            reason=reason,
        )
        self._streams["rgb"].counters.forwarded += 1
        self._streams["rgb"].seen(item, t)
        self._forwarded.append(Forwarded("rgb", item.msg, t))
        self._last_rgb_t = t
        self._bundles.append(bundle)
        return bundle

    def pop_ready(self, now_host_ns: int) -> list[Bundle]:
        """The bundles that are complete or timed out at ``now_host_ns``, in RGB order.

        Also moves depth frames and audio blocks that no future bundle can need to the
        forwarded list (:meth:`pop_forwarded`).
        """
        out = self._take_bundles()
        while self._rgb:
            item = self._rgb[0]
            t = self._host("rgb", item)
            reason = self._ready(t, now_host_ns)
            if reason is None:
                break
            self._rgb.popleft()
            self._emit(item, now_host_ns, reason)
        self._release()
        return out + self._take_bundles()

    def _take_bundles(self) -> list[Bundle]:
        out = self._bundles
        self._bundles = []
        return out

    def _release(self) -> None:
        if self._rgb:
            t_ref: int | None = self._host("rgb", self._rgb[0])
        else:
            t_ref = self._last_rgb_t
        if t_ref is None:
            return
        # A depth frame followed by another at or before every future RGB frame can never be
        # the nearest again.
        while len(self._depth) >= 2 and self._host("depth", self._depth[1]) <= t_ref:
            self._forward("depth", self._depth.popleft())
        w = self._audio_window_start(t_ref)
        if w is not None:
            while self._audio_blocks:
                b = self._audio_blocks[0].msg
                assert isinstance(b, AudioBlock)
                if b.first_sample + b.n_samples > w[0]:
                    break
                self._forward("audio", self._audio_blocks.popleft())

    def pop_forwarded(self) -> list[Forwarded]:
        """Accepted messages released since the last call, each with its mapped host time."""
        out = self._forwarded
        self._forwarded = []
        return out

    def flush(self) -> list[Bundle]:
        """End of input: emit every pending bundle (``reason="flush"``), forward the rest."""
        out = self._take_bundles()
        while self._rgb:
            self._emit(self._rgb.popleft(), self.latest_arrival_ns, "flush")
        while self._depth:
            self._forward("depth", self._depth.popleft())
        while self._audio_blocks:
            self._forward("audio", self._audio_blocks.popleft())
        return out + self._take_bundles()

    # --- reports -------------------------------------------------------------------------

    def accounting(self) -> LossReport:
        """Per-stream counts; ``received == forwarded + dropped + pending`` for each."""
        pending = {"rgb": len(self._rgb), "depth": len(self._depth)}
        pending["audio"] = len(self._audio_blocks)
        return LossReport(
            {
                name: freeze(st.counters, pending[name])
                for name, st in self._streams.items()
                if st.counters.received
            }
        )

    def models(self) -> dict[str, ClockModel]:
        """The model each stream is mapped with now (depth: the RGB fit on a shared clock)."""
        return {name: m for name, m in self._models.items() if m is not None}

    def own_models(self) -> dict[str, ClockModel]:
        """Each stream's own fit, also where depth is mapped through the RGB fit."""
        out: dict[str, ClockModel] = {}
        for name, st in self._streams.items():
            model = None if st.fit is None else st.fit.model
            if model is not None:
                out[name] = model
        return out

    def clocks(self) -> dict[str, Any]:
        """The clock models as JSON-able dicts (for the session's ``avrig.clocks``)."""
        return {name: m.as_dict() for name, m in self.models().items()}

    def segments(self) -> dict[str, list[ClockSegment]]:
        """Each stream's device sessions so far, each with its own final clock model and the
        host-time span of the messages released in it (``avrig.segments``)."""
        out: dict[str, list[ClockSegment]] = {}
        for name, st in self._streams.items():
            if st.fit is None:
                continue
            segs = []
            for i, epoch in enumerate(sorted(st.seg_stats)):
                model = st.seg_models.get(epoch)
                if model is None and epoch == st.fit.epoch:
                    model = self._models[name]
                if model is None:
                    continue
                t0, t1, k0, k1, n = st.seg_stats[epoch]
                began = st.seg_began.get(epoch, "clock reset")
                segs.append(ClockSegment(name, i, model, t0, t1, k0, k1, n, began))
            if segs:
                out[name] = segs
        return out

    def gaps(self) -> list[StreamGap]:
        """The spans between device sessions of every stream, with their reasons."""
        return [g for segs in self.segments().values() for g in gaps_between(segs)]

    def events(self) -> list[ClockEvent]:
        """Recent clock resets and gaps of every stream, oldest first per stream."""
        return [e for st in self._streams.values() if st.fit for e in st.fit.events]
