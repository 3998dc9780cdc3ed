"""Playing a recorded take back through the capture protocols.

:class:`SessionReplay` is a backend peer of the OAK driver and the simulator: its
``.camera`` is an :class:`~capture.protocols.RGBDCamera` and its ``.microphone`` a
:class:`~capture.protocols.Microphone`, so playback goes through the same synchroniser and
consumers as a live device.

Time on playback:

* ``t_device_ns``, ``seq`` and ``clock_id`` are the recorded ones, untouched, so clock fits and
  gap counts behave as they did live.
* Host times are re-based onto this process's monotonic clock. The camera and the microphone
  share one :class:`PlaybackClock` whose origin is set when the first of them opens: a message
  recorded at host time ``t`` is due at ``origin_host + (t - first_recorded) / speed``.
  ``t_host_ns`` of the replayed stamp is that due time; ``t_arrival_ns`` is when ``read``
  released it (real-time pacing), or the due time itself with ``speed=None``
  (as fast as possible: the recorded host times shifted, no sleeping).
* A segmented take (a device went away and came back while recording, ``avrig.segments``)
  replays the break as it happened: where the recorded device's next session begins, ``read``
  raises ``DeviceDisconnected`` and ``reconnect`` resumes (paced: once its first message is
  due) and returns the recorded reason (``device reset``, ``unplugged``), so the router and
  the synchroniser see what they saw live.
* The end of the take raises :class:`EndOfStream`, a :class:`~capture.errors.DeviceDisconnected`:
  code that already stops cleanly when a device goes away stops at the end of a take;
  code that wants to tell the two apart catches ``EndOfStream`` first.
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import statistics
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from types import TracebackType
from typing import Self

from capture.errors import DeviceDisconnected, DeviceNotFound, DeviceTimeout, EndOfStream
from capture.messages import (
    NS_PER_S,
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
from sync.clock import segment_at
from sync.session_reader import Recorded, SessionReader
from sync.session_schema import TOPIC_AUDIO, TOPIC_DEPTH, TOPIC_RGB, SessionFormatError


class PlaybackClock:
    """Maps recorded host times onto this process's host clock, shared by all streams.

    ``speed`` > 0 paces playback in real time at that speed; ``None`` plays as fast as
    possible (no sleeping; host times shifted by a constant).
    """

    def __init__(self, first_recorded_ns: int, speed: float | None) -> None:
        if speed is not None and not (speed > 0 and speed < float("inf")):
            raise ValueError(
                f"speed must be positive (or None for as fast as possible), got {speed}"
            )
        self.speed = speed
        self.first_recorded_ns = first_recorded_ns
        self._origin_host_ns: int | None = None
        self._lock = threading.Lock()

    def start(self) -> None:
        """Fix the origin now (the first call wins; later calls keep it)."""
        with self._lock:
            if self._origin_host_ns is None:
                self._origin_host_ns = time.monotonic_ns()

    def due_ns(self, t_recorded_ns: int) -> int:
        """The host time at which a message recorded at ``t_recorded_ns`` is replayed."""
        self.start()
        assert self._origin_host_ns is not None
        dt = t_recorded_ns - self.first_recorded_ns
        if self.speed is not None and self.speed != 1.0:
            dt = round(dt / self.speed)
        return self._origin_host_ns + dt


class _Stream:
    """One topic group's iterator with a one-message look-ahead and pacing."""

    def __init__(
        self,
        reader: SessionReader,
        topics: list[str],
        clock: PlaybackClock,
        window: tuple[int | None, int | None],
    ) -> None:
        self._reader = reader
        self._topics = topics
        self._clock = clock
        self._window = window
        self._it: Iterator[Recorded] | None = None
        self._next: Recorded | None = None
        self._session: int | None = None  # recorded device session of the last message out
        self._gone: str | None = None  # why the device went away here, until reconnect

    def open(self) -> None:
        self._it = self._reader.messages(self._topics, *self._window)
        self._next = None
        self._session = None  # a window may open in a later session: no break before it
        self._gone = None
        self._clock.start()

    def _session_of(self, rec: Recorded) -> tuple[int, str]:
        """The recorded device session ``rec`` belongs to, and why that session began."""
        segs = self._reader.info.segments.get(rec.topic.lstrip("/"), [])
        if len(segs) <= 1:
            return 0, "start"
        seg = segment_at(segs, rec.t_host_ns)
        return seg.index, seg.began

    def reconnect(self, timeout_s: float, what: str) -> str:
        """After the device went away in the take: wait (paced) until its next session's
        first message is due, and say why it had gone, as recorded.

        Raises:
            DeviceNotFound: paced, and it is not due within ``timeout_s``.
        """
        if self._gone is None or self._next is None:
            return "reopened"
        if self._clock.speed is not None:
            wait_ns = self._clock.due_ns(self._next.t_host_ns) - time.monotonic_ns()
            if wait_ns > timeout_s * NS_PER_S:
                time.sleep(max(timeout_s, 0.0))
                raise DeviceNotFound(
                    f"replay {what}: the recorded device is still away",
                    hint="It comes back where the take does.",
                )
        reason, self._gone = self._gone, None
        self._session = self._session_of(self._next)[0]
        return reason

    def close(self) -> None:
        self._it = None
        self._next = None

    def read(self, timeout_s: float, what: str) -> tuple[Recorded, int, int]:
        """(message, due host ns, arrival host ns), waiting for its due time when paced.

        Raises:
            DeviceDisconnected: the stream is not open.
            EndOfStream: the take has no more messages here.
            DeviceTimeout: the next message is due later than ``timeout_s`` from now.
        """
        if self._it is None:
            raise DeviceDisconnected(f"replay {what} is not open", hint="Use it inside `with`.")
        if self._next is None:
            self._next = next(self._it, None)
            if self._next is None:
                self._it = None
                raise EndOfStream(
                    f"the take {self._reader.path.name} has no more {what} messages",
                    hint="The recording ended; open it again to replay from the start.",
                )
        rec = self._next
        session, began = self._session_of(rec)
        if self._session is not None and session > self._session and began != "clock reset":
            # the recorded device went away here (a reset, an unplug): as it did live
            self._gone = began
        if self._gone is not None:
            raise DeviceDisconnected(
                f"replay {what}: the recorded device went away here ({self._gone})",
                hint="reconnect() resumes at its next session, as the router does.",
            )
        self._session = session
        due = self._clock.due_ns(rec.t_host_ns)
        if self._clock.speed is None:
            self._next = None
            return rec, due, due
        wait_ns = due - time.monotonic_ns()
        if wait_ns > timeout_s * NS_PER_S:
            time.sleep(max(timeout_s, 0.0))
            raise DeviceTimeout(
                f"replay {what}: next message is due in {wait_ns / 1e6:.0f} ms, "
                f"after the {timeout_s * 1e3:.0f} ms timeout",
                hint="The take has a gap here; read again or use a longer timeout.",
            )
        if wait_ns > 0:
            time.sleep(wait_ns / NS_PER_S)
        self._next = None
        return rec, due, time.monotonic_ns()


def _restamp(stamp: Stamp, due_ns: int, arrival_ns: int) -> Stamp:
    return dataclasses.replace(stamp, t_host_ns=due_ns, t_arrival_ns=arrival_ns)


class ReplayCamera(OpenCloseContext):
    """The RGB-D camera of a recorded take (an :class:`~capture.protocols.RGBDCamera`)."""

    def __init__(self, replay: SessionReplay) -> None:
        self._replay = replay
        self._stream = _Stream(replay.reader, [TOPIC_RGB, TOPIC_DEPTH], replay.clock, replay.window)
        self._mode: CameraMode | None = None

    def open(self) -> None:
        self._stream.open()

    def close(self) -> None:
        self._stream.close()

    @property
    def mode(self) -> CameraMode:
        """The recorded mode: sizes of the first frames, rates from their intervals."""
        if self._mode is None:
            rgb = self._replay.first_messages(TOPIC_RGB, 31)
            depth = self._replay.first_messages(TOPIC_DEPTH, 31)
            if not rgb:
                raise SessionFormatError(
                    f"{self._replay.path} has no RGB frames to replay",
                    hint="Replay needs a take recorded with the camera.",
                )
            r0 = rgb[0].message
            assert isinstance(r0, VideoFrame)
            if not depth:  # a colour-only camera (a webcam take)
                self._mode = CameraMode(
                    rgb_width=r0.width, rgb_height=r0.height, rgb_fps=_rate_hz(rgb, default=30.0),
                    depth_width=0, depth_height=0, depth_fps=0.0, has_depth=False,
                )  # fmt: skip
                return self._mode
            d0 = depth[0].message
            assert isinstance(d0, DepthFrame)
            self._mode = CameraMode(
                rgb_width=r0.width,
                rgb_height=r0.height,
                rgb_fps=_rate_hz(rgb, default=30.0),
                depth_width=d0.width,
                depth_height=d0.height,
                depth_fps=_rate_hz(depth, default=30.0),
            )
        return self._mode

    @property
    def calibration(self) -> CameraCalibration:
        cal = self._replay.reader.info.calibration
        if cal is None:
            raise SessionFormatError(
                f"{self._replay.path} has no /calibration message",
                hint="Record the take again; calibration is written when recording starts.",
            )
        return cal

    @property
    def info(self) -> DeviceInfo:
        return self._replay.device_info("camera")

    def reconnect(self, timeout_s: float) -> str:
        """Resume after the recorded camera went away (a segmented take); see ``read``.

        Raises:
            DeviceNotFound: paced, and its next session is not due within ``timeout_s``.
        """
        return self._stream.reconnect(timeout_s, "camera")

    def read(self, timeout_s: float) -> CameraMessage:
        """The next recorded frame (colour or depth, in recorded host-time order).

        Raises:
            EndOfStream: the take has ended. DeviceTimeout: the next frame is due later
            than ``timeout_s`` (a gap in the take). DeviceDisconnected: the recorded camera
            went away here (a reset in a segmented take): :meth:`reconnect` resumes.
        """
        rec, due, arrival = self._stream.read(timeout_s, "camera")
        msg = rec.message
        assert isinstance(msg, VideoFrame | DepthFrame)
        return dataclasses.replace(msg, stamp=_restamp(msg.stamp, due, arrival))


class ReplayMicrophone(OpenCloseContext):
    """The microphone of a recorded take (a :class:`~capture.protocols.Microphone`)."""

    def __init__(self, replay: SessionReplay) -> None:
        self._replay = replay
        self._stream = _Stream(replay.reader, [TOPIC_AUDIO], replay.clock, replay.window)
        self._mode: AudioMode | None = None
        self._overflows = 0

    def open(self) -> None:
        self._overflows = 0
        self._stream.open()

    def close(self) -> None:
        self._stream.close()

    @property
    def mode(self) -> AudioMode:
        if self._mode is None:
            first = self._replay.first_messages(TOPIC_AUDIO, 1)
            if not first:
                raise SessionFormatError(
                    f"{self._replay.path} has no audio to replay",
                    hint="Replay needs a take recorded with the microphone.",
                )
            block = first[0].message
            assert isinstance(block, AudioBlock)
            self._mode = AudioMode(rate_hz=block.rate_hz, block_frames=max(block.n_samples, 1))
        return self._mode

    @property
    def info(self) -> DeviceInfo:
        return self._replay.device_info("microphone")

    def reconnect(self, timeout_s: float) -> str:
        """Resume after the recorded microphone went away (a segmented take).

        Raises:
            DeviceNotFound: paced, and its next session is not due within ``timeout_s``.
        """
        return self._stream.reconnect(timeout_s, "microphone")

    @property
    def overflows(self) -> int:
        """Recorded overflow flags among the blocks replayed so far."""
        return self._overflows

    def read(self, timeout_s: float) -> AudioBlock:
        """The next recorded audio block, its ``first_sample`` as recorded.

        Raises:
            EndOfStream: the take has ended. DeviceTimeout: the next block is due later
            than ``timeout_s``. DeviceDisconnected: the recorded microphone went away here
            (an unplug in a segmented take): :meth:`reconnect` resumes.
        """
        rec, due, arrival = self._stream.read(timeout_s, "microphone")
        block = rec.message
        assert isinstance(block, AudioBlock)
        self._overflows += int(block.overflow)
        return dataclasses.replace(block, stamp=_restamp(block.stamp, due, arrival))


def _rate_hz(recs: list[Recorded], default: float) -> float:
    steps = [b.t_host_ns - a.t_host_ns for a, b in itertools.pairwise(recs)]
    steps = [s for s in steps if s > 0]
    if not steps:
        return default
    return round(NS_PER_S / statistics.median(steps), 3)


class SessionReplay:
    """A recorded take as a camera and a microphone on one playback clock.

    Args:
        path: the take's ``.mcap`` file.
        speed: 1.0 plays in real time, 2.0 twice as fast; ``None`` as fast as possible.
        start_ns, end_ns: replay only recorded host times in ``[start_ns, end_ns)``.

    Use ``with SessionReplay(path) as replay:`` and then ``with replay.camera, replay.microphone:``
    (or hand them to the same code that takes live devices).

    Raises:
        SessionFormatError: the file is not a readable take. FileNotFoundError.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        speed: float | None = 1.0,
        start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> None:
        self.path = Path(path)
        self.reader = SessionReader(self.path)
        try:
            self.window = (start_ns, end_ns)
            first = start_ns
            if first is None:
                first = self.reader.time_range_ns()[0]
            self.clock = PlaybackClock(first, speed)
            self._first: dict[str, list[Recorded]] = {}
            self.camera = ReplayCamera(self)
            self.microphone = ReplayMicrophone(self)
        except BaseException:
            self.reader.close()
            raise

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        self.camera.close()
        self.microphone.close()
        self.reader.close()

    def first_messages(self, topic: str, n: int) -> list[Recorded]:
        """The first ``n`` messages of ``topic`` in the replay window (cached)."""
        have = self._first.get(topic, [])
        if len(have) < n:
            have = []
            for rec in self.reader.messages([topic], *self.window):
                have.append(rec)
                if len(have) >= n:
                    break
            self._first[topic] = have
        return have[:n]

    def device_info(self, kind: str) -> DeviceInfo:
        s = self.reader.info.session
        return DeviceInfo(
            backend="replay",
            name=f"{self.path.name} {kind}",
            serial="",
            details={
                "path": str(self.path),
                "recorded_backend": s.get("backend", ""),
                "subject": s.get("subject", ""),
                "take": s.get("take", ""),
                "speed": "max" if self.clock.speed is None else str(self.clock.speed),
            },
        )
