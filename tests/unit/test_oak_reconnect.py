"""A stand-in OAK that drops off the bus mid-take and comes back rebooted (issue #17).

The camera is the real :class:`~capture.oak.OakCamera` (its open, read, close and
reconnect); only the device and its graph are stood in: ``_connect`` returns a stand-in
``dai.Device`` (serial number, USB speed, calibration) and ``_build_graph`` builds a
host-only ``dai.Pipeline(False)`` whose ``ThreadedHostNode`` generators send real
``dai.ImgFrame`` s through real depthai queues, stamped as a device stamps them (device clock
from its boot, host-synced stamp, sequence numbers from 0). Pulling the plug stops the
generators and closes the queues, as a device that went away leaves them, and makes the
device unfindable for a while; when it is back, ``reconnect`` finds it by serial number and
a new pipeline starts with its clock and sequence numbers restarted.
"""

from __future__ import annotations

import datetime as dt
import os
import threading
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
import pytest

os.environ.setdefault("DEPTHAI_TELEMETRY", "0")
dai = pytest.importorskip("depthai")

from capture.errors import DeviceNotFound  # noqa: E402
from capture.messages import AudioBlock, DepthFrame, VideoFrame  # noqa: E402
from capture.oak import DEPTH, RGB_LIVE, OakCamera, OakConfig  # noqa: E402
from sync.clock import segment_at  # noqa: E402
from sync.router import Router, RouterConfig  # noqa: E402

SERIAL = "18443010C1A2B3C4D5"
W, H = 64, 40
BOOT_S = 0.4  # a booted OAK's clock at its first frame
EXPOSURE_US = 4_000


class Generator(dai.node.ThreadedHostNode):
    """Frames at ``fps`` as a device sends them; ``truth`` keeps (seq, device ns, host ns)."""

    def __init__(self) -> None:
        super().__init__()
        self.out = self.createOutput()
        self.fps = 60.0
        self.kind = "rgb"
        self.stop = threading.Event()
        self.done = threading.Event()
        self.truth: list[tuple[int, int, int]] = []
        self.t_boot = 0.0  # host s at which the device's clock was 0 (one per device)

    def run(self) -> None:
        try:
            t_boot = self.t_boot
            seq = 0
            while not self.stop.is_set():
                t_mid = time.monotonic()
                f = dai.ImgFrame()
                if self.kind == "rgb":
                    f.setCvFrame(np.full((H, W, 3), seq % 250, np.uint8), dai.ImgFrame.Type.BGR888i)
                else:
                    f.setCvFrame(np.full((H, W), 900, np.uint16), dai.ImgFrame.Type.RAW16)
                half = dt.timedelta(microseconds=EXPOSURE_US / 2)
                f.setSequenceNum(seq)
                f.setTimestamp(dt.timedelta(seconds=t_mid) + half)  # end of exposure
                f.setTimestampDevice(dt.timedelta(seconds=t_mid - t_boot) + half)
                f.cam.exposureTimeUs = EXPOSURE_US
                f.cam.fps = self.fps
                self.truth.append((seq, round((t_mid - t_boot) * 1e9), round(t_mid * 1e9)))
                self.out.send(f)
                seq += 1
                self.stop.wait(1.0 / self.fps)
        finally:
            self.done.set()


class StandInDevice:
    def __init__(self) -> None:
        self.closed = 0

    def getDeviceId(self) -> str:
        return SERIAL

    def getUsbSpeed(self) -> Any:
        return dai.UsbSpeed.SUPER

    def getDeviceName(self) -> str:
        return "OAK-D (stand-in)"

    def getProductName(self) -> str:
        return "OAK-D"

    def readCalibration(self) -> Any:
        h = dai.CalibrationHandler()
        h.setCameraIntrinsics(
            dai.CameraBoardSocket.CAM_A, [[50.0, 0, 32], [0, 50.0, 20], [0, 0, 1]], W, H
        )
        h.setDistortionCoefficients(dai.CameraBoardSocket.CAM_A, [0.0] * 14)
        h.setCameraType(dai.CameraBoardSocket.CAM_A, dai.CameraModel.Perspective)
        return h

    def close(self) -> None:
        self.closed += 1


class StandInOak(OakCamera):
    """The real driver over a stand-in device; :meth:`pull_plug` takes it off the bus."""

    def __init__(self) -> None:
        super().__init__(
            OakConfig(
                rgb_width=W,
                rgb_height=H,
                depth_width=W,
                depth_height=H,
                record_jpeg=False,
                live_frames=True,
                open_timeout_s=3.0,
            )
        )
        self.back_at = 0.0
        self.sessions: list[dict[str, Generator]] = []
        self.searches: list[str | None] = []

    def _connect(self, cfg: OakConfig) -> Any:
        self.searches.append(cfg.device_id)
        if time.monotonic() < self.back_at:
            raise DeviceNotFound(f"No OAK with id or name {cfg.device_id!r} found.", hint="-")
        return StandInDevice()

    @staticmethod
    def _make_pipeline(device: Any) -> Any:
        return dai.Pipeline(False)

    def _build_graph(self, pipeline: Any, cfg: OakConfig) -> Mapping[str, Any]:
        nodes: dict[str, Generator] = {}
        queues = {}
        t_boot = time.monotonic() - BOOT_S  # the device booted; both streams share its clock
        for name, kind, fps in ((RGB_LIVE, "rgb", cfg.rgb_fps), (DEPTH, "depth", cfg.depth_fps)):
            node = pipeline.create(Generator)
            node.kind, node.fps, node.t_boot = kind, fps, t_boot
            nodes[name] = node
            queues[name] = node.out.createOutputQueue(maxSize=cfg.queue_size, blocking=False)
        self.sessions.append(nodes)
        self._queues = queues
        return queues

    def _stop_generators(self) -> None:
        if self.sessions:
            for node in self.sessions[-1].values():
                node.stop.set()
                assert node.done.wait(5)

    def pull_plug(self, outage_s: float) -> None:
        """The device goes away: its frames stop, its queues close; back after ``outage_s``."""
        self.back_at = time.monotonic() + outage_s
        self._stop_generators()
        for q in self._queues.values():
            q.close()

    def close(self) -> None:
        self._stop_generators()  # a generator inside send() while its pipeline stops hangs
        super().close()


class Sink:
    def __init__(self) -> None:
        self.rows: list[tuple[str, Any, int]] = []
        self.segments: dict[str, Any] = {}

    def write_rgb(self, frame: VideoFrame, t_host_ns: int) -> None:
        self.rows.append(("rgb", frame, t_host_ns))

    def write_depth(self, frame: DepthFrame, t_host_ns: int) -> None:
        self.rows.append(("depth", frame, t_host_ns))

    def write_audio(self, block: AudioBlock, t_host_ns: int) -> None:
        self.rows.append(("audio", block, t_host_ns))

    def set_clocks(self, clocks: Mapping[str, Any]) -> None: ...

    def set_loss(self, loss: Mapping[str, Any]) -> None:
        self.loss = loss

    def set_segments(self, segments: Mapping[str, Any], gaps: list[Mapping[str, Any]]) -> None:
        self.segments, self.gaps = dict(segments), list(gaps)


def test_a_stand_in_oak_torn_down_mid_take_is_reopened_by_serial_and_segmented() -> None:
    from sync.clock import ClockSegment

    cam = StandInOak()
    sink = Sink()
    with cam:
        router = Router(RouterConfig(reconnect_timeout_s=10.0), camera=cam, sink=sink,
                        now_ns=time.monotonic_ns)  # fmt: skip
        router.start()
        time.sleep(2.0)
        cam.pull_plug(outage_s=0.6)
        time.sleep(2.5)
        result = router.stop(timeout_s=30)
    assert result.error is None
    assert len(cam.sessions) == 2 and cam.searches[-1] == SERIAL  # reopened by serial
    assert cam.searches.count(SERIAL) >= 2  # it was not found at first: still rebooting
    (outage,) = result.outages
    assert outage.reason == "device reset" and outage.device == "camera"
    segs = {k: [ClockSegment.from_dict(d) for d in v] for k, v in sink.segments.items()}
    assert [s.began for s in segs["rgb"]] == ["start", "device reset"]
    assert [s.began for s in segs["depth"]] == ["start", "device reset"]
    gap = next(g for g in sink.gaps if g["stream"] == "rgb")
    assert 0.6e9 <= gap["duration_ns"] < 3e9
    # nothing written that the device did not send, and everything it sent that arrived
    for kind, name in (("rgb", RGB_LIVE), ("depth", DEPTH)):
        sent = [{seq for seq, _, _ in s[name].truth} for s in cam.sessions]
        got: list[set[int]] = [set(), set()]
        for k, m, t in sink.rows:
            if k == kind:
                got[segment_at(segs[kind], t).index].add(m.stamp.seq)
        for i in (0, 1):
            assert got[i] <= sent[i] and len(got[i]) >= len(sent[i]) - 3, (kind, i)
            assert min(got[i]) == 0  # each session's numbers start from 0
        # each session's model maps its own device clock to the host clock
        truth = [{seq: host for seq, _, host in s[name].truth} for s in cam.sessions]
        err = [
            abs(segment_at(segs[kind], t).model.to_host(m.stamp.t_device_ns)
                - truth[segment_at(segs[kind], t).index][m.stamp.seq])
            for k, m, t in sink.rows if k == kind
        ]  # fmt: skip
        assert np.percentile(err, 99) < 1e6, (kind, np.percentile(err, [50, 99]))


def test_a_take_recorded_from_the_torn_down_stand_in_reads_back_frame_by_frame(
    tmp_path: Any,
) -> None:
    """The same outage through the recorder and the session writer: the take's RGB frames of
    both device sessions read back once each under (segment, seq) (their sequence numbers
    collide), numbered on the take's frame grid, each at the host time its session's model
    gives, as the labeller and the dataset build read them."""
    from sync.recorder import RecordConfig, Recorder
    from sync.session_reader import SessionReader

    cam = StandInOak()
    rec = Recorder(cam, None, RecordConfig(tmp_path, "S01", "t1", backend="oak"))
    got: list[Any] = []
    worker = threading.Thread(target=lambda: got.append(rec.run()))
    worker.start()
    try:
        time.sleep(1.5)
        cam.pull_plug(outage_s=0.6)
        time.sleep(2.0)
    finally:
        rec.stop()
        worker.join(30)
    (result,) = got
    assert result.ok, result.error
    with SessionReader(result.path) as r:
        frames = r.take_frames("rgb")
        n_written = sum(1 for _ in r.raw_messages(["/rgb"]))
    assert len(frames) == n_written and sorted(set(frames.segment.tolist())) == [0, 1]
    keys = list(zip(frames.segment.tolist(), frames.seq.tolist(), strict=True))
    assert len(set(keys)) == len(keys) > len(set(frames.seq.tolist()))
    assert np.all(np.diff(frames.frame) > 0)
    sent = [{seq: host for seq, _, host in s[RGB_LIVE].truth} for s in cam.sessions]
    assert all(q in sent[g] for g, q in keys)  # nothing the device did not send
    err = [abs(int(t) - sent[g][q]) for (g, q), t in zip(keys, frames.t_host_ns, strict=True)]
    assert np.percentile(err, 99) < 1e6, np.percentile(err, [50, 99])
