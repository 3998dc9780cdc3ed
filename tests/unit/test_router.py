"""Router: readers and pump threads, sink and bundle dispatch, errors and clean stops.

The devices here implement the capture protocols over a synthetic take's messages (stamps
only, as in test_synchroniser); the router, the synchroniser and the threads are the real
ones.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Mapping
from types import TracebackType
from typing import Any, Self

import numpy as np
import pytest

from capture.errors import DeviceDisconnected, DeviceTimeout
from capture.messages import (
    AudioBlock,
    AudioMode,
    CameraCalibration,
    CameraMessage,
    CameraMode,
    DepthFrame,
    DeviceInfo,
    VideoFrame,
)
from capture.protocols import Microphone, RGBDCamera
from sync.replay import EndOfStream
from sync.router import Router, RouterConfig, Sink
from sync.synchroniser import Bundle, Message, Synchroniser
from tests.unit.test_synchroniser import MS, make_take, run_virtual


class ListDevice:
    """Serves a fixed list of messages, then raises ``end`` (EndOfStream by default)."""

    def __init__(
        self, msgs: list[Message], end: Exception | None = None, delay_s: float = 0.0
    ) -> None:
        self._msgs = list(msgs)
        self._i = 0
        self._end = end if end is not None else EndOfStream("end of take")
        self._delay_s = delay_s
        self.reads = 0

    def open(self) -> None: ...

    def close(self) -> None: ...

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None: ...

    @property
    def info(self) -> DeviceInfo:
        return DeviceInfo(backend="test", name="list")

    def _next(self) -> Message:
        if self._i >= len(self._msgs):
            raise self._end
        if self._delay_s:
            time.sleep(self._delay_s)
        m = self._msgs[self._i]
        self._i += 1
        self.reads += 1
        return m


class ListCamera(ListDevice):
    @property
    def mode(self) -> CameraMode:
        return CameraMode()

    @property
    def calibration(self) -> CameraCalibration:
        return CameraCalibration(2, 2, 1.0, 1.0, 0.5, 0.5)

    def read(self, timeout_s: float) -> CameraMessage:
        m = self._next()
        assert isinstance(m, VideoFrame | DepthFrame)
        return m


class ListMicrophone(ListDevice):
    @property
    def mode(self) -> AudioMode:
        return AudioMode()

    @property
    def overflows(self) -> int:
        return 3

    def read(self, timeout_s: float) -> AudioBlock:
        m = self._next()
        assert isinstance(m, AudioBlock)
        return m


class EndlessCamera(ListCamera):
    """Paced at 0.5 ms a read, so its frames outlast the stop tests."""

    def _next(self) -> Message:
        time.sleep(0.0005)
        return super()._next()


class MemorySink:
    def __init__(self, block: threading.Event | None = None) -> None:
        self.rows: list[tuple[str, Message, int]] = []
        self.clocks: Mapping[str, Any] = {}
        self.loss: Mapping[str, Any] = {}
        self.n_meta = 0
        self._block = block

    def _add(self, kind: str, m: Message, t: int) -> None:
        if self._block is not None:
            self._block.wait()
        self.rows.append((kind, m, t))

    def write_rgb(self, frame: VideoFrame, t_host_ns: int) -> None:
        self._add("rgb", frame, t_host_ns)

    def write_depth(self, frame: DepthFrame, t_host_ns: int) -> None:
        self._add("depth", frame, t_host_ns)

    def write_audio(self, block: AudioBlock, t_host_ns: int) -> None:
        self._add("audio", block, t_host_ns)

    def set_clocks(self, clocks: Mapping[str, Any]) -> None:
        self.clocks = clocks
        self.n_meta += 1

    def set_loss(self, loss: Mapping[str, Any]) -> None:
        self.loss = loss


def _split(msgs: list[Message]) -> tuple[list[Message], list[Message]]:
    cam: list[Message] = [m for m in msgs if isinstance(m, VideoFrame | DepthFrame)]
    mic: list[Message] = [m for m in msgs if isinstance(m, AudioBlock)]
    return cam, mic


def test_fakes_satisfy_the_protocols() -> None:
    assert isinstance(ListCamera([]), RGBDCamera)
    assert isinstance(ListMicrophone([]), Microphone)
    sink: Sink = MemorySink()  # `mypy tests/unit/test_router.py` checks the match
    assert sink is not None


def test_record_writes_every_message_and_bundles_every_rgb_frame() -> None:
    take = make_take(8.0, seed=21)
    cam_msgs, mic_msgs = _split(take.messages)
    sink = MemorySink()
    bundles: list[Bundle] = []
    router = Router(
        RouterConfig(metadata_interval_ns=2_000 * MS),
        camera=ListCamera(cam_msgs),
        microphone=ListMicrophone(mic_msgs),
        sink=sink,
        on_bundle=bundles.append,
    )
    with router:
        result = router.wait(timeout_s=60)
    # Every message reached the sink once, at full rate, with a mapped host time.
    assert len(sink.rows) == len(take.messages)
    assert sorted(id(m) for _, m, _ in sink.rows) == sorted(id(m) for m in take.messages)
    for kind, m, t in sink.rows:
        if kind == "rgb":
            assert abs(t - take.rgb_true[m.stamp.seq]) < 3 * MS
    # One bundle per RGB frame, in order, the same host time as written.
    assert [b.rgb.stamp.seq for b in bundles] == sorted(take.rgb_true)
    written_rgb = {id(m): t for k, m, t in sink.rows if k == "rgb"}
    assert all(written_rgb[id(b.rgb)] == b.t_host_ns for b in bundles)
    # Clocks and loss reached the sink (periodically and at the end) and balance.
    assert set(sink.clocks) == {"rgb", "depth", "audio"} and sink.n_meta >= 2
    assert sink.loss["audio"]["driver_overflows"] == 3
    assert result.loss.balanced and result.error is None
    for s in result.loss.streams.values():
        assert s.pending == 0 and s.received == s.forwarded
    assert result.n_bundles == len(bundles)
    # The readers race each other, but under virtual time the pump merges the devices in
    # arrival order: the bundles are exactly those of a single-threaded run.
    alone, _ = run_virtual(Synchroniser(), take.messages)
    key = [(b.rgb.stamp.seq, b.t_host_ns, b.missing, b.reason, b.depth_offset_ns) for b in alone]
    assert [
        (b.rgb.stamp.seq, b.t_host_ns, b.missing, b.reason, b.depth_offset_ns) for b in bundles
    ] == key
    assert sum(b.complete for b in bundles) > 0.8 * len(bundles)


def test_a_device_error_surfaces_and_what_was_read_is_kept() -> None:
    take = make_take(4.0, seed=22)
    cam_msgs, mic_msgs = _split(take.messages)
    camera = ListCamera(cam_msgs[:200], end=DeviceDisconnected("unplugged", hint="replug"))
    sink = MemorySink()
    router = Router(camera=camera, microphone=ListMicrophone(mic_msgs), sink=sink)
    router.start()
    with pytest.raises(DeviceDisconnected):
        router.wait(timeout_s=60)
    result = router.result
    assert isinstance(result.error, DeviceDisconnected)
    n_cam_written = sum(k in ("rgb", "depth") for k, _, _ in sink.rows)
    assert n_cam_written == camera.reads == 200
    assert result.loss.balanced
    assert all(s.pending == 0 for s in result.loss.streams.values())


def test_timeout_from_a_device_stops_the_run() -> None:
    take = make_take(1.0, seed=23)
    cam_msgs, _ = _split(take.messages)
    camera = ListCamera(cam_msgs, end=DeviceTimeout("no frame in 1 s", hint="check the cable"))
    router = Router(camera=camera)
    router.start()
    with pytest.raises(DeviceTimeout):
        router.wait(timeout_s=30)


def test_clean_stop_drains_and_flushes() -> None:
    take = make_take(30.0, seed=24)
    cam_msgs, _ = _split(take.messages)
    sink = MemorySink()
    bundles: list[Bundle] = []
    router = Router(
        RouterConfig(read_timeout_s=0.05),
        camera=EndlessCamera(cam_msgs),
        sink=sink,
        on_bundle=bundles.append,
    )
    router.start()
    time.sleep(0.3)
    assert router.running
    result = router.stop(timeout_s=30)
    assert not router.running
    assert result.error is None and result.loss.balanced
    rgb = result.loss.streams["rgb"]
    assert rgb.received > 10 and rgb.pending == 0
    assert len(bundles) == rgb.forwarded
    assert len(sink.rows) == sum(s.forwarded for s in result.loss.streams.values())
    # No microphone: bundles do not wait for audio and are not marked as missing it.
    assert all("audio" not in b.missing for b in bundles)


def test_a_full_queue_drops_with_a_reason_and_accounting_holds() -> None:
    take = make_take(3.0, seed=25)
    cam_msgs, mic_msgs = _split(take.messages)
    gate = threading.Event()
    sink = MemorySink(block=gate)  # the sink stalls, so the pump stalls, so the queue fills
    router = Router(
        RouterConfig(queue_size=8, block_when_full=False),
        camera=ListCamera(cam_msgs),
        microphone=ListMicrophone(mic_msgs),
        sink=sink,
    )
    router.start()
    time.sleep(0.3)
    gate.set()
    result = router.wait(timeout_s=60)
    dropped = sum(s.dropped.get("buffer_full", 0) for s in result.loss.streams.values())
    assert dropped > 0
    assert result.loss.balanced
    assert sum(s.received for s in result.loss.streams.values()) == len(take.messages)
    assert len(sink.rows) == len(take.messages) - dropped


def test_a_failing_consumer_stops_the_run_with_its_error() -> None:
    take = make_take(2.0, seed=26)
    cam_msgs, mic_msgs = _split(take.messages)

    def consumer(b: Bundle) -> None:
        raise RuntimeError("consumer broke")

    router = Router(
        camera=ListCamera(cam_msgs), microphone=ListMicrophone(mic_msgs), on_bundle=consumer
    )
    router.start()
    with pytest.raises(RuntimeError, match="consumer broke"):
        router.wait(timeout_s=30)


def test_record_to_a_session_then_replay_through_the_same_path(tmp_path) -> None:
    from sync.replay import SessionReplay
    from sync.session_reader import SessionReader
    from sync.session_writer import SessionWriter

    take = make_take(30.0, seed=27)
    cam_msgs, mic_msgs = _split(take.messages)
    path = tmp_path / "take.mcap"
    recorded: list[Bundle] = []
    info = {"subject": "s", "take": "t", "backend": "test"}
    with SessionWriter(path, info) as writer:
        router = Router(
            camera=ListCamera(cam_msgs),
            microphone=ListMicrophone(mic_msgs),
            sink=writer,
            on_bundle=recorded.append,
        )
        router.start()
        rec = router.wait(timeout_s=60)
    with SessionReader(path) as reader:
        meta = reader.info
        meta = meta() if callable(meta) else meta
        assert set(meta.clocks) >= {"rgb", "depth", "audio"}
        assert meta.loss["rgb"]["received"] == len(take.rgb_true)
    replayed: list[Bundle] = []
    with SessionReplay(path, speed=None) as replay, replay.camera, replay.microphone:
        router = Router(
            camera=replay.camera, microphone=replay.microphone, on_bundle=replayed.append
        )
        router.start()
        rep = router.wait(timeout_s=60)
    assert rep.loss.balanced and rec.loss.balanced
    assert [b.rgb.stamp.seq for b in replayed] == [b.rgb.stamp.seq for b in recorded]
    # Replay re-bases host time by a constant. The replayed fit is a line through the
    # recorded (online) times, so it follows them within the recording's own warm-up error,
    # and after the warm-up both are as close to the truth as a live run.
    a = np.array([x.t_host_ns for x in recorded], np.int64)
    b = np.array([x.t_host_ns for x in replayed], np.int64)
    assert np.percentile(np.abs(b - a - np.median(b - a)), 99) < 1.0 * MS
    truth = np.array([take.rgb_true[x.rgb.stamp.seq] for x in replayed], np.int64)
    for got in (a, b):
        err = (got - truth)[600:]
        assert np.percentile(np.abs(err - np.median(err)), 99) < 0.5 * MS
    # The recorded times are far smoother than the live 2 ms stamps they were fitted from.
    assert rep.clocks["rgb"]["host_jitter_ns"] < 1.0 * MS
    d = [x.depth.stamp.seq if x.depth else -1 for x in recorded]
    assert [x.depth.stamp.seq if x.depth else -1 for x in replayed][60:] == d[60:]
