"""The simulated devices as capture backends: protocols, clocks, accounting, truth."""

from __future__ import annotations

import itertools
import threading
from pathlib import Path

import numpy as np
import pytest

from capture.errors import EndOfStream
from capture.messages import AudioBlock, DepthFrame, VideoFrame
from capture.protocols import Microphone, RGBDCamera
from sim.config import SimConfig
from sim.devices import SimWorld

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("speech-cache")


def _read_all(world: SimWorld) -> tuple[list, list]:
    """Read both devices to the end in two threads, as the router does."""
    cam_msgs: list = []
    mic_msgs: list = []

    def pump(dev, out) -> None:
        with dev:
            while True:
                try:
                    out.append(dev.read(timeout_s=5.0))
                except EndOfStream:
                    return

    threads = [
        threading.Thread(target=pump, args=(world.camera, cam_msgs)),
        threading.Thread(target=pump, args=(world.microphone, mic_msgs)),
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    return cam_msgs, mic_msgs


def test_sim_devices_implement_the_protocols(cache: Path) -> None:
    world = SimWorld(SimConfig(duration_s=1.0), cache_dir=cache)
    assert isinstance(world.camera, RGBDCamera)
    assert isinstance(world.microphone, Microphone)
    assert world.camera.mode.rgb_fps == 60.0 and world.camera.mode.depth_fps == 30.0
    assert world.microphone.mode.rate_hz == 16_000


def test_a_take_streams_with_clocks_drops_and_truth(cache: Path, tmp_path: Path) -> None:
    cfg = SimConfig(duration_s=2.0).replace(
        **{
            "camera.drop_rate": 0.05,
            "mic.overflow_rate": 0.02,
            "camera.drift_ppm": 200.0,
            "seed": 5,
        }
    )
    world = SimWorld(cfg, cache_dir=cache)
    cam_msgs, mic_msgs = _read_all(world)
    rgb = [m for m in cam_msgs if isinstance(m, VideoFrame)]
    depth = [m for m in cam_msgs if isinstance(m, DepthFrame)]
    assert all(isinstance(m, AudioBlock) for m in mic_msgs)
    truth = world.truth()
    n_rgb, n_depth = len(truth["rgb_seq"]), len(truth["depth_seq"])
    assert 118 <= n_rgb <= 121 and 59 <= n_depth <= 61
    # every frame not dropped is delivered, once, in sequence order; drops leave gaps
    assert [m.stamp.seq for m in rgb] == list(np.nonzero(~truth["rgb_dropped"])[0])
    assert [m.stamp.seq for m in depth] == list(np.nonzero(~truth["depth_dropped"])[0])
    counts = world.counts()
    assert counts["rgb"].generated == n_rgb and counts["rgb"].delivered == len(rgb)
    assert counts["rgb"].dropped == int(truth["rgb_dropped"].sum())
    # arrival order across both devices, as a consumer reading both would see it
    arrivals = [m.stamp.t_arrival_ns for m in cam_msgs]
    assert arrivals == sorted(arrivals)
    # the SDK's host stamp is the true mid-exposure time within the configured jitter
    t_true = truth["rgb_t_true_ns"][[m.stamp.seq for m in rgb]]
    err_ms = (np.array([m.stamp.t_host_ns for m in rgb]) - t_true) / 1e6
    assert np.abs(err_ms).max() < 5 * cfg.camera.jitter_ms
    # arrival is always after the exposure, by at least the transport latency
    lat_ms = (np.array([m.stamp.t_arrival_ns for m in rgb]) - t_true) / 1e6
    assert lat_ms.min() >= cfg.camera.latency_ms
    # audio: lost blocks leave a gap in the timeline and flag the next block
    lost = truth["audio_blocks_lost"]
    assert len(lost) > 0
    for prev, nxt in itertools.pairwise(mic_msgs):
        skipped = (nxt.first_sample - prev.first_sample) // 160 - 1
        assert skipped >= 0
        assert nxt.overflow == (skipped > 0)
    assert world.microphone.overflows == len(lost)
    assert len(mic_msgs) + len(lost) == world.n_audio_blocks
    # the frame is the rendered subject: a face-sized non-background region with depth
    d = depth[len(depth) // 2].depth_mm
    face = d[(d > 300) & (d < 1200)]
    assert face.size > 5_000
    # the truth sidecar writes and loads without pickle
    path = world.write_truth(tmp_path / "take.truth.npz")
    loaded = np.load(path, allow_pickle=False)
    for key in ("rgb_seq", "rgb_t_true_ns", "depth_seq", "depth_t_true_ns", "audio_t0_true_ns",
                "audio_rate_true_hz", "blendshapes", "head_pose", "landmarks_2d", "phones", "subject_seed"):  # fmt: skip
        assert key in loaded.files
    assert loaded["blendshapes"].shape == (n_rgb, 52) and loaded["landmarks_2d"].shape == (
        n_rgb,
        68,
        2,
    )


def test_same_seed_gives_the_same_take(cache: Path) -> None:
    def first_frames() -> tuple[np.ndarray, np.ndarray]:
        world = SimWorld(SimConfig(duration_s=0.5, seed=9), cache_dir=cache)
        with world.camera as cam:
            a = cam.read(5.0)
            while not isinstance(a, VideoFrame):
                a = cam.read(5.0)
        with world.microphone as mic:
            b = mic.read(5.0)
        return a.bgr(), b.samples

    (img1, snd1), (img2, snd2) = first_frames(), first_frames()
    assert np.array_equal(img1, img2) and np.array_equal(snd1, snd2)


def test_microphone_latency_delays_the_sound_not_the_stamps(cache: Path) -> None:
    base = SimConfig(duration_s=3.0, seed=2).replace(**{"mic.jitter_ms": 0.0})
    late = base.replace(**{"mic.latency_ms": 40.0})
    w0, w1 = SimWorld(base, cache_dir=cache), SimWorld(late, cache_dir=cache)
    with w0.microphone as m0, w1.microphone as m1:
        a = np.concatenate([m0.read(5.0).samples for _ in range(250)]).astype(np.float64)
        b = np.concatenate([m1.read(5.0).samples for _ in range(250)]).astype(np.float64)
    lags = np.arange(0, 1200)
    corr = [np.dot(a[: len(a) - 1200], b[lag : lag + len(a) - 1200]) for lag in lags]
    assert abs(int(lags[int(np.argmax(corr))]) - 640) <= 2  # 40 ms at 16 kHz


def test_realtime_pacing_delivers_every_message_on_time_with_the_virtual_stamps(
    cache: Path,
) -> None:
    """Realtime pacing renders in worker processes ahead of the timeline: every message of a
    3 s take is handed over in order, never early and mostly on time, and it is the same take as
    virtual pacing gives (device stamps, host-stamp offsets, JPEG bytes, depth, audio)."""
    import time

    cfg = SimConfig(duration_s=3.0, seed=4)
    real = SimWorld(cfg.replace(pacing="realtime"), cache_dir=cache)
    real.prepare()  # workers start and render ahead before the timeline starts
    late_ms: list[float] = []
    due = {"cam": real.camera, "mic": real.microphone}

    def lateness(msg) -> float:
        if isinstance(msg, VideoFrame):
            t = real.camera_clock.arrival(msg.stamp.seq, 0)[0]
        elif isinstance(msg, DepthFrame):
            t = real.camera_clock.arrival(msg.stamp.seq * cfg.camera.depth_every, 1)[0]
        else:
            t = real.mic_clock.arrival(msg.stamp.seq)[0]
        return (time.monotonic_ns() - int(t)) / 1e6

    got: dict[str, list] = {"cam": [], "mic": []}

    def pump(name: str) -> None:
        with due[name] as dev:
            while True:
                try:
                    msg = dev.read(timeout_s=5.0)
                except EndOfStream:
                    return
                late_ms.append(lateness(msg))
                got[name].append(msg)

    threads = [threading.Thread(target=pump, args=(n,)) for n in due]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    virt = SimWorld(cfg, cache_dir=cache)
    virt.prepare()  # the bake before the conductor's turns
    v_cam, v_mic = _read_all(virt)
    r_cam, r_mic = got["cam"], got["mic"]
    # every message, in order
    assert len(r_cam) == len(v_cam) == real.n_rgb_frames + real.n_depth_frames
    assert len(r_mic) == len(v_mic) == real.n_audio_blocks
    arrivals = [m.stamp.t_arrival_ns for m in r_cam]
    assert arrivals == sorted(arrivals)
    # never early (pacing waits for each message's arrival time), and on time for most: a
    # shared machine's stall makes a stretch late, so the median, not the mean, is the bound
    late = np.asarray(late_ms)
    print(f"lateness ms: min {late.min():.2f} median {np.median(late):.2f} "
          f"p90 {np.percentile(late, 90):.1f} max {late.max():.1f}")  # fmt: skip
    assert late.min() > -1.0, f"a message handed over {-late.min():.1f} ms before its arrival"
    assert np.median(late) < 20.0, f"median lateness {np.median(late):.0f} ms"
    # the same take: stamps relative to each world's start, images and sound
    for r, v in zip(r_cam + r_mic, v_cam + v_mic, strict=True):
        assert type(r) is type(v) and r.stamp.seq == v.stamp.seq
        # the camera's device clock starts with the take; the microphone's is its sample count
        shift = (real.t0_ns, virt.t0_ns) if not isinstance(r, AudioBlock) else (0, 0)
        assert r.stamp.t_device_ns - shift[0] == v.stamp.t_device_ns - shift[1]
        assert r.stamp.t_host_ns - real.t0_ns == v.stamp.t_host_ns - virt.t0_ns
    for r, v in zip(r_cam, v_cam, strict=True):
        if isinstance(r, VideoFrame):
            assert r.image is None and r.jpeg == v.jpeg  # MJPEG, as from an OAK
        else:
            assert np.array_equal(r.depth_mm, v.depth_mm)
    for r, v in zip(r_mic, v_mic, strict=True):
        assert np.array_equal(r.samples, v.samples)


def test_a_virtual_paced_device_goes_on_when_the_other_is_not_read(cache: Path) -> None:
    """Issue #16: waiting for the other device is a matter of order, not time: a loaded
    machine (or a camera open and never read) slows the microphone down, it does not stop it."""
    from sim.devices import RenderedFrame

    world = SimWorld(SimConfig(duration_s=1.0), cache_dir=cache)
    world._frame_maker = object()  # type: ignore[assignment]  # never renders: never read
    world.camera._render = lambda k: RenderedFrame(b"\xff\xd8\xff\xd9", None)  # type: ignore[method-assign]
    blocks = []
    with world.camera, world.microphone as mic:
        with pytest.raises(EndOfStream):
            while True:
                blocks.append(mic.read(0.02))
    assert len(blocks) == mic.counts().delivered == world.n_audio_blocks
    assert mic.out_of_turn > 0
    assert [b.first_sample for b in blocks] == [i * 160 for i in range(len(blocks))]
