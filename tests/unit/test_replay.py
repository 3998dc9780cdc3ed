"""SessionReplay: a recorded take back through the capture protocols."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

from capture.errors import DeviceDisconnected, DeviceTimeout
from capture.messages import (
    NS_PER_S,
    AudioBlock,
    CameraCalibration,
    DepthFrame,
    Stamp,
    VideoFrame,
)
from capture.protocols import Microphone, RGBDCamera
from sync.replay import EndOfStream, SessionReplay
from sync.session import SessionWriter

T0_NS = 777 * NS_PER_S
FRAME_NS = 33_333_333
CAL = CameraCalibration(32, 24, 30.0, 30.0, 15.5, 11.5)


def _write(path: Path, seconds: float, gap_after_s: float | None = None) -> int:
    """30 fps RGB + depth (32x24) and 16 kHz audio in 20 ms blocks; ``gap_after_s`` inserts
    a 1 s hole in all streams. Returns the number of RGB frames."""
    rng = np.random.default_rng(5)
    n = int(seconds * 30)
    events = []
    for i in range(n):
        events.append((i * FRAME_NS, "v", i))
    for b in range(int(seconds * 50)):
        events.append((b * 20_000_000, "a", b))
    with SessionWriter(path, {"subject": "r", "take": "r", "backend": "sim"}) as w:
        w.write_calibration(CAL, T0_NS)
        for dt, kind, i in sorted(events):
            if gap_after_s is not None and dt > gap_after_s * NS_PER_S:
                dt += NS_PER_S
            t = T0_NS + dt
            if kind == "v":
                s = Stamp(1_000 + i * FRAME_NS, i, "oak:X:device", t)
                w.write_rgb(
                    VideoFrame(s, 32, 24, image=rng.integers(0, 255, (24, 32, 3), np.uint8)), t
                )
                w.write_depth(DepthFrame(s, np.full((12, 16), i, np.uint16)), t)
            else:
                s = Stamp(i * 20_000_000, i, "usb-mic", t)
                w.write_audio(AudioBlock(s, np.full(320, i, np.int16), 16_000, 320 * i), t)
    return n


@pytest.fixture(scope="module")
def take(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("replay") / "take.mcap"
    _write(path, 1.0)
    return path


def test_replay_backends_are_the_capture_protocols(take: Path) -> None:
    with SessionReplay(take) as replay:
        assert isinstance(replay.camera, RGBDCamera)
        assert isinstance(replay.microphone, Microphone)
        m = replay.camera.mode
        assert (m.rgb_width, m.rgb_height, m.depth_width, m.depth_height) == (32, 24, 16, 12)
        assert m.rgb_fps == pytest.approx(30.0, rel=1e-3)
        assert replay.microphone.mode.rate_hz == 16_000
        assert replay.microphone.mode.block_frames == 320
        assert replay.camera.calibration == CAL
        assert replay.camera.info.backend == "replay"
        assert replay.camera.info.details["recorded_backend"] == "sim"


def test_as_fast_as_possible_keeps_device_stamps_and_shifts_host_times(take: Path) -> None:
    with SessionReplay(take, speed=None) as replay, replay.camera as cam:
        t = time.monotonic()
        got: list[VideoFrame | DepthFrame] = []
        with pytest.raises(EndOfStream, match="no more camera"):
            while True:
                got.append(cam.read(timeout_s=0.1))
        assert time.monotonic() - t < 2.0  # no pacing
    rgb = [f for f in got if isinstance(f, VideoFrame)]
    depth = [f for f in got if isinstance(f, DepthFrame)]
    assert [f.stamp.seq for f in rgb] == list(range(30)) == [f.stamp.seq for f in depth]
    assert all(f.stamp.t_device_ns == 1_000 + f.stamp.seq * FRAME_NS for f in rgb)
    assert {f.stamp.clock_id for f in got} == {"oak:X:device"}
    shifts = {f.stamp.t_host_ns - (T0_NS + f.stamp.seq * FRAME_NS) for f in got}
    assert len(shifts) == 1  # one constant shift onto this process's clock
    assert all(f.stamp.t_arrival_ns == f.stamp.t_host_ns for f in got)
    assert rgb[5].bgr().shape == (24, 32, 3)
    assert int(depth[7].depth_mm[0, 0]) == 7


def test_real_time_pacing_at_speed_keeps_camera_and_microphone_in_step(take: Path) -> None:
    speed = 2.0
    arrivals: dict[str, list[tuple[int, int, int]]] = {"cam": [], "mic": []}

    def pump(dev: RGBDCamera | Microphone, key: str) -> None:
        try:
            while True:
                msg = dev.read(timeout_s=1.0)
                if isinstance(msg, DepthFrame):
                    continue
                s = msg.stamp
                assert s.t_host_ns is not None
                arrivals[key].append((s.t_arrival_ns, s.t_host_ns, s.seq))
        except EndOfStream:
            pass

    with SessionReplay(take, speed=speed) as replay, replay.camera, replay.microphone:
        threads = [
            threading.Thread(target=pump, args=(replay.camera, "cam")),
            threading.Thread(target=pump, args=(replay.microphone, "mic")),
        ]
        t = time.monotonic()
        for th in threads:
            th.start()
        for th in threads:
            th.join(timeout=10)
        wall_s = time.monotonic() - t
    assert len(arrivals["cam"]) == 30 and len(arrivals["mic"]) == 50
    assert wall_s == pytest.approx(1.0 / speed, abs=0.15)
    # each message arrives at its due time (the recorded host time / speed), not early
    late_ms = [(a - due) / 1e6 for key in arrivals for a, due, _ in arrivals[key]]
    assert min(late_ms) >= 0 and float(np.median(late_ms)) < 20
    # one playback clock: a frame and a block recorded at the same instant are due together
    cam_due = {seq: due for _, due, seq in arrivals["cam"]}
    mic_due = {seq: due for _, due, seq in arrivals["mic"]}
    # frame 15 was recorded at 0.5 s, audio block 25 at 0.5 s too (15 * 33.3 ms vs 25 * 20 ms)
    assert abs(cam_due[15] - mic_due[25]) < 1_000_000 / speed + 5


def test_end_of_stream_is_a_disconnect_and_reads_after_it_keep_failing(take: Path) -> None:
    assert issubclass(EndOfStream, DeviceDisconnected)
    with SessionReplay(take, speed=None) as replay, replay.microphone as mic:
        blocks = []
        with pytest.raises(EndOfStream):
            while True:
                blocks.append(mic.read(timeout_s=0.1))
        assert [b.first_sample for b in blocks] == [320 * i for i in range(50)]
        assert all(np.all(b.samples == i) for i, b in enumerate(blocks))
        with pytest.raises(DeviceDisconnected):
            mic.read(timeout_s=0.1)


def test_a_gap_longer_than_the_timeout_is_a_device_timeout(tmp_path: Path) -> None:
    path = tmp_path / "gap.mcap"
    _write(path, 0.4, gap_after_s=0.2)
    with SessionReplay(path, speed=1.0) as replay, replay.microphone as mic:
        seen = 0
        with pytest.raises(DeviceTimeout, match="due in"):
            while True:
                mic.read(timeout_s=0.3)
                seen += 1
        assert seen == 11  # blocks at 0..200 ms, then a 1 s hole
        block = mic.read(timeout_s=1.5)  # the take goes on after the hole
        assert block.stamp.seq == 11


def test_replay_window_starts_mid_take(take: Path) -> None:
    start = T0_NS + 15 * FRAME_NS
    with SessionReplay(take, speed=None, start_ns=start) as replay, replay.camera as cam:
        first = cam.read(timeout_s=0.1)
    assert first.stamp.seq == 15
