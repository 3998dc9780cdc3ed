"""Webcam backend: stamps from V4L2 buffer times or arrival minus latency, a video file and
a pipe as stand-ins for a camera (every frame, in order, no depth), a recorded webcam take
(RGB and audio-free, no depth, the time source in the session), and the devices listing."""

from __future__ import annotations

import os
import shutil
import subprocess
import threading
from pathlib import Path

import numpy as np
import pytest

from capture.errors import DeviceNotFound, EndOfStream, ModeMismatch
from capture.messages import VideoFrame
from capture.webcam import FrameStamper, WebcamCamera, WebcamConfig, list_webcams

MS = 1_000_000
N = 12
W, H = 160, 120


def marker_frame(k: int) -> np.ndarray:
    """Frame k: a white bar k * 10 px wide from the left, on black."""
    img = np.zeros((H, W, 3), np.uint8)
    img[:, : 10 * (k + 1)] = 255
    return img


def bar_width(img: np.ndarray) -> int:
    return int((img[H // 2, :, 1] > 128).sum())


@pytest.fixture(scope="module")
def clip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    import cv2

    path = tmp_path_factory.mktemp("webcam") / "clip.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30, (W, H))
    for k in range(N):
        w.write(marker_frame(k))
    w.release()
    return path


def stamper(**kw: object) -> FrameStamper:
    args = dict(clock_label="cam", fps=30.0, exposure_ns=10 * MS, latency_ns=None,
                max_buffer_age_ns=500 * MS)  # fmt: skip
    args.update(kw)
    return FrameStamper(**args)  # type: ignore[arg-type]


def test_buffer_stamps_on_the_host_clock_give_mid_exposure_and_reveal_dropped_frames() -> None:
    st = stamper()
    t0 = 5_000 * MS  # host monotonic, as the V4L2 buffer stamps are
    stamps = []
    for k in (0, 1, 2, 4, 5):  # the driver lost frame 3
        buf_ns = t0 + round(k * 1e9 / 30)
        stamps.append(st.stamp(buf_ns / MS, buf_ns + 7 * MS))  # dequeued 7 ms later
    assert st.time_source == "v4l2_buffer"
    assert [s.seq for s in stamps] == [0, 1, 2, 4, 5], "the gap shows as a sequence gap"
    # mid-exposure = buffer stamp - half the 10 ms exposure, to the ms resolution of POS_MSEC
    expected = [t0 + round(k * 1e9 / 30) - 5 * MS for k in (0, 1, 2, 4, 5)]
    np.testing.assert_allclose([s.t_host_ns for s in stamps], expected, atol=1_000)
    assert all(s.t_host_ns == s.t_device_ns for s in stamps)
    assert stamps[0].clock_id == "webcam:cam:v4l2_buffer"
    assert st.details()["time_source"] == "v4l2_buffer"


def test_without_host_clock_stamps_frames_are_arrival_minus_the_latency() -> None:
    # a file's POS_MSEC is its position (0, 33, 67 ms ...), nowhere near the host clock
    st = stamper(latency_ns=None)
    arrivals = [9_000 * MS + k * 33 * MS for k in range(4)]
    stamps = [st.stamp(k * 33.3, a) for k, a in enumerate(arrivals)]
    assert st.time_source == "arrival_minus_latency"
    assumed = round(1e9 / 30) * 3 // 2
    assert [s.t_host_ns for s in stamps] == [a - assumed for a in arrivals]
    assert [s.seq for s in stamps] == [0, 1, 2, 3]
    d = st.details()
    assert d["latency_ns"] == str(assumed) and d["latency"].startswith("assumed")
    given = stamper(latency_ns=42 * MS)
    assert given.stamp(0.0, 10**10).t_host_ns == 10**10 - 42 * MS
    assert given.details()["latency"] == "given"


def test_a_stamp_after_its_arrival_or_too_old_is_not_a_buffer_time() -> None:
    st = stamper()
    now = 100_000 * MS
    assert st.buffer_ns((now + 2 * MS) / MS, now) is None, "from the future"
    assert st.buffer_ns((now - 600 * MS) / MS, now) is None, "older than 500 ms"
    assert st.buffer_ns((now - 20 * MS) / MS, now) == now - 20 * MS


def test_a_video_file_stands_in_for_a_camera_every_frame_in_order_without_depth(clip: Path) -> None:
    frames: list[VideoFrame] = []
    with WebcamCamera(WebcamConfig(source=str(clip))) as cam:
        mode = cam.mode
        info = cam.info
        with pytest.raises(EndOfStream):
            while True:
                f = cam.read(2.0)
                assert isinstance(f, VideoFrame)
                frames.append(f)
    assert (mode.rgb_width, mode.rgb_height, mode.has_depth) == (W, H, False)
    assert mode.rgb_fps == pytest.approx(30.0)
    assert info.backend == "webcam" and info.details["time_source"] == "arrival_minus_latency"
    assert [f.stamp.seq for f in frames] == list(range(N))
    assert [bar_width(f.bgr()) for f in frames] == [10 * (k + 1) for k in range(N)]
    t = np.array([f.stamp.t_host_ns for f in frames])
    assert np.all(np.diff(t) > 0)
    # paced at the file's own rate on the host clock: N frames take at least (N-1)/30 s
    assert t[-1] - t[0] >= (N - 1) * 1e9 / 30 - 5 * MS


@pytest.mark.skipif(shutil.which("ffmpeg") is None, reason="needs ffmpeg")
def test_a_pipe_stands_in_for_a_camera(clip: Path, tmp_path: Path) -> None:
    fifo = tmp_path / "cam.y4m"
    os.mkfifo(fifo)
    writer = subprocess.Popen(
        ["ffmpeg", "-loglevel", "error", "-y", "-i", str(clip), "-f", "yuv4mpegpipe",
         "-pix_fmt", "yuv420p", str(fifo)],
        stdin=subprocess.DEVNULL,
    )  # fmt: skip
    frames = []
    try:
        # OpenCV's open of a FIFO blocks until the writer opens it: give it a thread
        cam = WebcamCamera(WebcamConfig(source=str(fifo), open_timeout_s=20.0))
        opened = threading.Event()

        def open_cam() -> None:
            cam.open()
            opened.set()

        th = threading.Thread(target=open_cam, daemon=True)
        th.start()
        th.join(30)
        assert opened.is_set(), "the pipe opened"
        try:
            assert cam.info.details["source_kind"] == "pipe"
            with pytest.raises(EndOfStream):
                while True:
                    frames.append(cam.read(5.0))
        finally:
            cam.close()
    finally:
        writer.wait(timeout=30)
    assert len(frames) == N
    widths = [bar_width(f.bgr()) for f in frames]
    assert all(abs(w - 10 * (k + 1)) <= 2 for k, w in enumerate(widths)), widths


def test_a_missing_source_and_a_refused_size_are_clear_errors(clip: Path, tmp_path: Path) -> None:
    with pytest.raises(DeviceNotFound, match="No camera or file") as e:
        WebcamCamera(WebcamConfig(source=str(tmp_path / "none.mp4"))).open()
    assert "avrig devices" in (e.value.hint or "")
    with pytest.raises(ModeMismatch, match="640x480"):
        WebcamCamera(WebcamConfig(source=str(clip), width=640, height=480)).open()


def test_recording_a_webcam_take_keeps_rgb_and_says_how_it_was_timed(
    clip: Path, tmp_path: Path
) -> None:
    from sync.recorder import RecordConfig, Recorder
    from sync.router import RouterConfig
    from sync.session_reader import SessionReader
    from sync.synchroniser import SyncConfig

    cfg = RecordConfig(
        out_dir=tmp_path, subject="me", take="cam", backend="webcam",
        router=RouterConfig(read_timeout_s=3.0, sync=SyncConfig(expect_depth=False)),
    )  # fmt: skip
    result = Recorder(WebcamCamera(WebcamConfig(source=str(clip))), None, cfg).run()
    assert result.error is None
    with SessionReader(result.path) as r:
        info = r.info
        topics = set(r.topics())
        rgb = [m for m in r.messages() if m.topic == "/rgb"]
    assert "/rgb" in topics and "/depth" not in topics
    # frames the camera dropped before the recorder read it (oldest first, at most its
    # queue of 4) are missing from the start; the rest are all there, in order
    first = N - len(rgb)
    assert 0 <= first <= 4
    assert [m.message.stamp.seq for m in rgb] == list(range(first, N))
    assert [bar_width(m.message.bgr()) for m in rgb] == [10 * (k + 1) for k in range(first, N)]
    cam = next(d for d in info.devices if d.get("backend") == "webcam")
    assert cam["details"]["time_source"] == "arrival_minus_latency"
    assert info.backend == "webcam"


def test_a_webcam_take_replays_through_the_live_path(clip: Path, tmp_path: Path) -> None:
    import torch

    from inference.export import export_onnx
    from inference.features import NormStats
    from inference.live import LiveConfig, run_live
    from inference.model import AVNet, NetConfig
    from sync.recorder import RecordConfig, Recorder
    from sync.replay import SessionReplay
    from sync.router import RouterConfig
    from sync.session_reader import SessionReader
    from sync.synchroniser import SyncConfig

    cfg = RecordConfig(
        out_dir=tmp_path, subject="me", take="cam", backend="webcam",
        router=RouterConfig(read_timeout_s=3.0, sync=SyncConfig(expect_depth=False)),
    )  # fmt: skip
    take = Recorder(WebcamCamera(WebcamConfig(source=str(clip))), None, cfg).run().path
    torch.manual_seed(0)
    model = export_onnx(
        AVNet(NetConfig(context="causal")), NormStats.identity(), tmp_path / "m.onnx"
    )
    frames = []
    with SessionReplay(take, speed=None) as replay:
        assert replay.camera.mode.has_depth is False
        live = LiveConfig(model_path=model, virtual_time=True, read_timeout_s=5.0)
        stats = run_live(live, replay.camera, None, on_frame=frames.append)
    with SessionReader(take) as r:
        recorded = [m.message.stamp.seq for m in r.messages() if m.topic == "/rgb"]
    assert stats.n_outputs == stats.n_bundles == len(recorded) >= N - 4
    assert stats.dropped_frames == 0 and [f.seq for f in frames] == recorded
    assert all(f.modalities in ("video", "none") for f in frames), "no microphone: no audio"


def test_webcams_are_listed_from_sysfs_without_opening_them(tmp_path: Path) -> None:
    for node, name, index in (("video0", "Integrated Camera", "0"), ("video1", "Integrated Camera", "1"),
                              ("video2", "USB Cam", "0")):  # fmt: skip
        d = tmp_path / node
        d.mkdir()
        (d / "name").write_text(name + "\n")
        (d / "index").write_text(index + "\n")
    found = list_webcams(tmp_path)
    assert [(c["device"], c["name"]) for c in found] == [
        ("/dev/video0", "Integrated Camera"),
        ("/dev/video2", "USB Cam"),
    ], "the metadata node (index 1) is not a camera"
    from avrig.commands.devices import collect, render

    listing = collect(list_audio_inputs=list, video4linux=tmp_path)
    text = render(listing)
    assert "USB Cam" in text and "/dev/video2" in text


def test_cli_records_from_a_webcam_stand_in_and_a_missing_camera_is_a_clear_error(
    clip: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from avrig.cli import main
    from sync.session_reader import SessionReader

    code = main(["record", "--backend", "webcam", "--camera", str(clip), "--no-mic",
                 "--subject", "me", "--take", "t1", "--out", str(tmp_path)])  # fmt: skip
    assert code == 0
    with SessionReader(tmp_path / "me" / "t1.mcap") as r:
        seqs = [m.message.stamp.seq for m in r.messages() if m.topic == "/rgb"]
        assert "/depth" not in r.topics()
    # a camera drops its oldest frames while nobody reads it (before the recorder starts;
    # at most its queue of 4): the rest are all there, in order
    assert seqs == list(range(N - len(seqs), N)) and len(seqs) >= N - 4
    capsys.readouterr()
    code = main(["live", "--backend", "webcam", "--camera", str(tmp_path / "none.mp4"),
                 "--no-mic", "--model", str(tmp_path / "none.onnx")])  # fmt: skip
    assert code == 2
    assert "No model file" in capsys.readouterr().err, "the model is checked first"
