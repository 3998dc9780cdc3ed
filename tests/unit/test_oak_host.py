"""The OAK driver's conversions, driven by a host-only depthai pipeline.

``dai.Pipeline(False)`` has no device: ``ThreadedHostNode`` generators below send real
``dai.ImgFrame`` / ``dai.EncodedFrame`` objects (timestamps, device timestamps, sequence
numbers, exposure, NV12 / BGR888i / RAW16 / JPEG payloads) through real depthai queues, and
``capture.oak`` turns what comes out into avrig's messages, as it does with a device's queues.
Such a pipeline opens no network socket (checked below under strace), so no unshare is needed.
"""

from __future__ import annotations

import datetime as dt
import os
import shutil
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator, Sequence

import numpy as np
import pytest

os.environ.setdefault("DEPTHAI_TELEMETRY", "0")
dai = pytest.importorskip("depthai")
cv2 = pytest.importorskip("cv2")

from capture.errors import ConfigError, DeviceTimeout, ModeMismatch  # noqa: E402
from capture.messages import CameraMode, DepthFrame, VideoFrame  # noqa: E402
from capture.oak import (  # noqa: E402
    DEPTH,
    RGB_JPEG,
    RGB_LIVE,
    OakStreams,
    check_mode,
    depth_frame_from_imgframe,
    timedelta_to_ns,
    video_frame_from_encoded,
)

US = 1_000  # ns per microsecond
CLOCK = "oak:TESTDEVICE:device"
# Host steady-clock stamps after weeks of uptime, where a float conversion loses nanoseconds.
T0_END = dt.timedelta(days=25, seconds=4321, microseconds=987_653)
T0_DEVICE_END = dt.timedelta(seconds=812, microseconds=5)


class Emit(dai.node.ThreadedHostNode):
    """Sends a prepared list of messages, then stops (the queue stays open, empty)."""

    def __init__(self) -> None:
        super().__init__()
        self.out = self.createOutput()
        self.messages: list[object] = []
        self.done = threading.Event()

    def run(self) -> None:
        try:
            for m in self.messages:
                self.out.send(m)
        finally:
            self.done.set()


def _meta(
    msg: object, seq: int, end: dt.timedelta, device_end: dt.timedelta, exp_us: int, fps: float
) -> None:
    msg.setSequenceNum(seq)
    msg.setTimestamp(end)  # depthai's stamp is the end of exposure
    msg.setTimestampDevice(device_end)
    msg.cam.exposureTimeUs = exp_us
    msg.cam.fps = fps


def colour_frame(
    seq: int,
    *,
    bgr: np.ndarray,
    kind: str = "NV12",
    end: dt.timedelta = T0_END,
    device_end: dt.timedelta = T0_DEVICE_END,
    exp_us: int = 8_333,
    fps: float = 60.0,
) -> object:
    f = dai.ImgFrame()
    f.setCvFrame(bgr, getattr(dai.ImgFrame.Type, kind))
    _meta(f, seq, end, device_end, exp_us, fps)
    return f


def depth_imgframe(
    seq: int, depth: np.ndarray, *, kind: str = "RAW16", exp_us: int = 4_001, fps: float = 30.0
) -> object:
    f = dai.ImgFrame()
    f.setCvFrame(depth, getattr(dai.ImgFrame.Type, kind))
    _meta(f, seq, T0_END, T0_DEVICE_END, exp_us, fps)
    return f


def jpeg_frame(
    seq: int, bgr: np.ndarray, *, exp_us: int = 8_333, profile: str = "JPEG", fps: float = 60.0
) -> tuple[object, bytes]:
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    e = dai.EncodedFrame()
    e.setData(buf.reshape(-1))
    e.setSize(bgr.shape[1], bgr.shape[0])
    e.setProfile(getattr(dai.EncodedFrame.Profile, profile))
    _meta(e, seq, T0_END + dt.timedelta(milliseconds=16 * seq), T0_DEVICE_END, exp_us, fps)
    return e, buf.tobytes()


def test_pattern(h: int = 72, w: int = 128) -> np.ndarray:
    """Smooth colour gradients plus a bright square: survives JPEG/NV12, easy to compare."""
    y, x = np.mgrid[0:h, 0:w]
    img = np.stack([x * 255 // (w - 1), y * 255 // (h - 1), (x + y) * 255 // (w + h - 2)], -1)
    img = img.astype(np.uint8)
    img[h // 4 : h // 2, w // 4 : w // 2] = (240, 240, 240)
    return img


test_pattern.__test__ = False  # type: ignore[attr-defined] - a helper, not a test


@pytest.fixture
def host_streams() -> Iterator[callable]:
    """Builds a started host-only pipeline with one Emit node per stream name."""
    pipelines: list[tuple[object, list[Emit]]] = []

    def make(
        messages: dict[str, Sequence[object]], *, rgb_size: tuple[int, int] = (128, 72), **kw
    ) -> OakStreams:
        p = dai.Pipeline(False)
        queues, nodes = {}, []
        for name, msgs in messages.items():
            node = p.create(Emit)
            node.messages = list(msgs)
            nodes.append(node)
            queues[name] = node.out.createOutputQueue(maxSize=64, blocking=True)
        p.start()
        pipelines.append((p, nodes))
        return OakStreams(queues, clock_id=CLOCK, rgb_size=rgb_size, **kw)

    yield make
    # Stop only once every generator has sent all it had: a node thread still inside
    # send() when the pipeline is torn down deadlocks with the destructor (seen 1 run in 12).
    for p, nodes in pipelines:
        for node in nodes:
            assert node.done.wait(10), "a generator node did not finish sending"
        p.stop()


def read_all(streams: OakStreams, n: int) -> list:
    return [streams.read(2.0) for _ in range(n)]


# ---------------------------------------------------------------------------------------------


def test_timedelta_to_ns_is_exact_where_float_is_not() -> None:
    values = [
        T0_END,
        dt.timedelta(days=90, microseconds=999_999),
        dt.timedelta(days=1234, seconds=86_399, microseconds=1),
    ]
    exact = [((v.days * 86_400 + v.seconds) * 10**6 + v.microseconds) * 1000 for v in values]
    assert [timedelta_to_ns(v) for v in values] == exact
    # The float route really does lose nanoseconds at these magnitudes (the test has teeth).
    assert any(int(v.total_seconds() * 1e9) != e for v, e in zip(values, exact, strict=True))


def test_stamps_are_mid_exposure_in_exact_ns(host_streams) -> None:
    exposures_us = [8_333, 10_000, 1]  # odd, even, shortest
    frames = [
        colour_frame(
            i,
            bgr=test_pattern(),
            end=T0_END + dt.timedelta(microseconds=16_667 * i),
            device_end=T0_DEVICE_END + dt.timedelta(microseconds=16_667 * i),
            exp_us=e,
        )
        for i, e in enumerate(exposures_us)
    ]
    # What depthai itself says the start and end of each exposure are.
    start = dai.CameraExposureOffset.START
    end = dai.CameraExposureOffset.END
    starts_ns = [timedelta_to_ns(f.getTimestamp(start)) for f in frames]
    ends_ns = [timedelta_to_ns(f.getTimestamp(end)) for f in frames]
    dev_ends_ns = [timedelta_to_ns(f.getTimestampDevice()) for f in frames]

    streams = host_streams({RGB_LIVE: frames})
    before = time.monotonic_ns()
    got = read_all(streams, 3)
    after = time.monotonic_ns()

    for f, e_us, s_ns, e_ns, d_ns in zip(
        got, exposures_us, starts_ns, ends_ns, dev_ends_ns, strict=True
    ):
        assert isinstance(f, VideoFrame) and f.exposure_us == e_us
        # depthai's MIDDLE is end - exposure // 2 in whole microseconds ...
        assert f.stamp.t_host_ns == e_ns - (e_us // 2) * US
        assert f.stamp.t_host_ns == s_ns + ((e_us + 1) // 2) * US
        # ... i.e. within half a microsecond of the true middle of the exposure.
        assert abs(2 * f.stamp.t_host_ns - (s_ns + e_ns)) <= US
        assert f.stamp.t_device_ns == d_ns - (e_us // 2) * US
        assert f.stamp.clock_id == CLOCK
        assert before <= f.stamp.t_arrival_ns <= after
    # Exactly the integers that were set, not a float's neighbour.
    assert got[0].stamp.t_host_ns == timedelta_to_ns(T0_END) - 4_166 * US
    assert got[0].stamp.t_host_ns != int((T0_END.total_seconds() - 0.004166) * 1e9)


def test_sequence_gaps_are_counted(host_streams) -> None:
    seqs = [0, 1, 2, 5, 6, 9, 4]  # 3,4 and 7,8 missing; the late 4 is out of order
    frames = [colour_frame(s, bgr=test_pattern(), kind="BGR888i") for s in seqs]
    streams = host_streams({RGB_LIVE: frames})
    got = read_all(streams, len(seqs))
    assert [f.stamp.seq for f in got] == seqs
    c = streams.counters[RGB_LIVE]
    assert (c.received, c.missing, c.out_of_order) == (7, 4, 1)


def test_colour_frames_arrive_as_bgr(host_streams) -> None:
    pattern = test_pattern()
    streams = host_streams(
        {RGB_LIVE: [colour_frame(0, bgr=pattern, kind="BGR888i"), colour_frame(1, bgr=pattern)]}
    )
    bgr888, nv12 = read_all(streams, 2)
    assert (bgr888.width, bgr888.height) == (128, 72)
    np.testing.assert_array_equal(bgr888.image, pattern)
    # NV12 halves the chroma resolution: colours survive, edges blur a little.
    err = np.abs(nv12.image.astype(int) - pattern.astype(int))
    assert nv12.image.shape == pattern.shape and err.mean() < 4


def test_depth_is_millimetres(host_streams) -> None:
    depth_mm = (np.arange(40 * 64, dtype=np.uint32).reshape(40, 64) * 7 % 6000).astype(np.uint16)
    streams = host_streams({DEPTH: [depth_imgframe(3, depth_mm)]})
    (d,) = read_all(streams, 1)
    assert isinstance(d, DepthFrame) and d.registered
    np.testing.assert_array_equal(d.depth_mm, depth_mm)
    assert (d.width, d.height, d.exposure_us, d.stamp.seq) == (64, 40, 4_001, 3)
    assert d.stamp.t_host_ns == timedelta_to_ns(T0_END) - 2_000 * US


def test_depth_in_other_units_is_scaled_to_mm_and_disparity_is_refused() -> None:
    cm = np.array([[0, 1, 250], [6553, 6554, 65535]], dtype=np.uint16)
    d = depth_frame_from_imgframe(
        depth_imgframe(0, cm), clock_id=CLOCK, t_arrival_ns=0, depth_unit="CENTIMETER"
    )
    # 6554 cm does not fit uint16 in millimetres: no measurement rather than a wrapped value.
    np.testing.assert_array_equal(d.depth_mm, [[0, 10, 2500], [65530, 0, 0]])
    with pytest.raises(ConfigError, match="MILLIMETER"):
        depth_frame_from_imgframe(
            depth_imgframe(0, cm), clock_id=CLOCK, t_arrival_ns=0, depth_unit="INCH"
        )
    disparity = depth_imgframe(1, np.zeros((4, 6), np.uint8), kind="RAW8")
    with pytest.raises(ModeMismatch, match=r"RAW8.*StereoDepth\.depth"):
        depth_frame_from_imgframe(disparity, clock_id=CLOCK, t_arrival_ns=0)


def test_jpeg_bytes_kept_and_decode_to_the_picture(host_streams) -> None:
    pattern = test_pattern()
    msgs, raw = zip(*(jpeg_frame(i, pattern) for i in range(3)), strict=True)
    streams = host_streams({RGB_JPEG: msgs})
    got = read_all(streams, 3)
    for i, f in enumerate(got):
        assert f.image is None and f.jpeg == raw[i]  # the encoder's bytes, untouched
        assert (f.width, f.height, f.stamp.seq) == (128, 72, i)
        # EncodedFrame takes no exposure offset: the stamp comes from its ImgFrame metadata.
        end_ns = timedelta_to_ns(T0_END + dt.timedelta(milliseconds=16 * i))
        assert f.stamp.t_host_ns == end_ns - 4_166 * US
    decoded = got[0].bgr()
    assert decoded.shape == pattern.shape
    assert np.abs(decoded.astype(int) - pattern.astype(int)).mean() < 3
    assert decoded[27, 48].min() > 220  # the bright square is where it was painted


def test_bitstream_imgframe_takes_its_size_from_the_config() -> None:
    pattern = test_pattern()
    _, buf = cv2.imencode(".jpg", pattern)
    f = dai.ImgFrame()
    f.setData(buf.reshape(-1))
    f.setType(dai.ImgFrame.Type.BITSTREAM)
    _meta(f, 5, T0_END, T0_DEVICE_END, 2_000, 60.0)
    v = video_frame_from_encoded(f, clock_id=CLOCK, t_arrival_ns=1, width=128, height=72)
    assert (v.width, v.height, v.stamp.seq) == (128, 72, 5) and v.bgr().shape == pattern.shape


def test_non_jpeg_encoder_output_is_refused() -> None:
    h264, _ = jpeg_frame(0, test_pattern(), profile="AVC")
    with pytest.raises(ModeMismatch, match="MJPEG"):
        video_frame_from_encoded(h264, clock_id=CLOCK, t_arrival_ns=0)


def test_live_frames_pair_with_their_jpeg(host_streams) -> None:
    pattern = test_pattern()
    live = [colour_frame(s, bgr=pattern, kind="BGR888i") for s in range(10)]
    # The JPEG of frame 2 was dropped (full queue): frame 2 must still come out, image only.
    jpegs = [jpeg_frame(s, pattern)[0] for s in range(10) if s != 2]
    streams = host_streams({RGB_LIVE: live, RGB_JPEG: jpegs}, pair_window=16)
    got = read_all(streams, 10)
    assert sorted(f.stamp.seq for f in got) == list(range(10))  # each frame once
    by_seq = {f.stamp.seq: f for f in got}
    assert by_seq[2].image is not None and by_seq[2].jpeg is None
    for s in set(range(10)) - {2}:
        assert by_seq[s].image is not None and by_seq[s].jpeg is not None
        assert by_seq[s].stamp.t_host_ns == timedelta_to_ns(T0_END) - 4_166 * US  # image's
    assert streams.unpaired == 1 and streams.counters[RGB_JPEG].missing == 1
    with pytest.raises(DeviceTimeout):
        streams.read(0.1)  # nothing left over


@pytest.mark.parametrize("order", ["jpegs_first", "images_first", "interleaved"])
def test_pairing_does_not_depend_on_which_queue_is_read_first(order) -> None:
    """Whatever the interleaving of two FIFO queues, each frame comes out once, paired
    where its partner exists; a frame whose partner was dropped still comes out."""
    from capture.messages import Stamp
    from capture.oak import RgbPairer

    def half(seq: int, image: bool) -> VideoFrame:
        stamp = Stamp(t_device_ns=seq, seq=seq, clock_id=CLOCK, t_arrival_ns=0, t_host_ns=seq)
        if image:
            return VideoFrame(stamp, 4, 2, image=np.zeros((2, 4, 3), np.uint8))
        return VideoFrame(stamp, 4, 2, jpeg=b"\xff\xd8%d" % seq)

    images = [half(s, True) for s in range(10) if s != 7]  # image 7 dropped
    jpegs = [half(s, False) for s in range(10) if s != 2]  # JPEG 2 dropped
    if order == "jpegs_first":
        arrivals = jpegs + images
    elif order == "images_first":
        arrivals = images + jpegs
    else:
        arrivals = [f for pair in zip(images, jpegs, strict=True) for f in pair]
    pairer = RgbPairer(max_pending=16)
    out = [f for a in arrivals for f in pairer.add(a)]
    assert sorted(f.stamp.seq for f in out) == list(range(10))
    lone = {f.stamp.seq: f for f in out if f.image is None or f.jpeg is None}
    assert sorted(lone) == [2, 7] and lone[2].image is not None and lone[7].jpeg is not None
    assert pairer.unpaired == 2


def test_granted_mode_read_from_frames_and_checked(host_streams) -> None:
    asked = CameraMode(rgb_width=128, rgb_height=72, rgb_fps=60, depth_width=64, depth_height=40)
    depth = np.full((40, 64), 800, np.uint16)
    # The sensor reports 30 fps although 60 were asked: a mismatch open() must refuse.
    rgb = [colour_frame(s, bgr=test_pattern(), kind="BGR888i", fps=30.0) for s in range(3)]
    streams = host_streams({RGB_LIVE: rgb, DEPTH: [depth_imgframe(s, depth) for s in range(3)]})
    granted = streams.granted_mode(3.0)
    assert (granted.rgb_width, granted.rgb_height, granted.rgb_fps) == (128, 72, 30.0)
    assert (granted.depth_width, granted.depth_height, granted.depth_fps) == (64, 40, 30.0)
    with pytest.raises(ModeMismatch, match=r"rgb 30 fps \(asked 60\)"):
        check_mode(asked, granted)
    # The frames that showed the mode are still handed out, none lost.
    assert sorted(m.stamp.seq for m in read_all(streams, 6)) == [0, 0, 1, 1, 2, 2]


def test_granted_fps_from_device_time_when_frames_report_none(host_streams) -> None:
    period_us = 16_667  # 60 fps in device time; seq 1 dropped
    rgb = [
        colour_frame(
            s,
            bgr=test_pattern(),
            kind="BGR888i",
            device_end=T0_DEVICE_END + dt.timedelta(microseconds=period_us * s),
            fps=0.0,
        )
        for s in (0, 2, 3)
    ]
    depth = [depth_imgframe(s, np.ones((40, 64), np.uint16), fps=30.0) for s in range(2)]
    granted = host_streams({RGB_LIVE: rgb, DEPTH: depth}).granted_mode(3.0)
    assert granted.rgb_fps == pytest.approx(60.0, rel=1e-3)


def test_read_times_out_when_nothing_comes(host_streams) -> None:
    streams = host_streams({RGB_LIVE: []})
    t = time.monotonic()
    with pytest.raises(DeviceTimeout, match=r"within 0\.2 s"):
        streams.read(0.2)
    assert 0.15 < time.monotonic() - t < 1.5


@pytest.mark.skipif(shutil.which("strace") is None, reason="needs strace to watch syscalls")
def test_host_only_pipeline_opens_no_network_socket(tmp_path) -> None:
    """Pipeline(False) + host nodes do no device discovery (no UDP broadcast on port 11491)."""
    script = tmp_path / "host_only.py"
    script.write_text(
        textwrap.dedent(
            """
            import datetime as dt, os
            os.environ["DEPTHAI_TELEMETRY"] = "0"
            import depthai as dai
            class Emit(dai.node.ThreadedHostNode):
                def __init__(self):
                    super().__init__()
                    self.out = self.createOutput()
                def run(self):
                    f = dai.ImgFrame()
                    f.setSequenceNum(7)
                    self.out.send(f)
            with dai.Pipeline(False) as p:
                q = p.create(Emit).out.createOutputQueue()
                p.start()
                assert q.get(dt.timedelta(seconds=5)).getSequenceNum() == 7
                p.stop()
            print("ok")
            """
        )
    )

    def inet_calls(*argv: str) -> list[str]:
        trace = tmp_path / "trace.txt"
        r = subprocess.run(
            ["strace", "-f", "-e", "trace=socket,sendto,sendmsg", "-o", str(trace), *argv],
            capture_output=True,
            text=True,
            timeout=60,
        )
        if r.returncode != 0 and "ptrace" in r.stderr:
            pytest.skip(f"strace not permitted here: {r.stderr.strip()[:200]}")
        assert r.returncode == 0, r.stderr
        lines = trace.read_text().splitlines()
        return [line for line in lines if "AF_INET" in line or "sin_port" in line]

    # The watch works: a process that opens a UDP socket is seen doing so.
    control = "import socket; socket.socket(socket.AF_INET, socket.SOCK_DGRAM)"
    assert inet_calls(sys.executable, "-c", control)
    assert inet_calls(sys.executable, str(script)) == []
