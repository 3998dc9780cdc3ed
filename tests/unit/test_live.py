"""Live runtime pieces: streaming features on the audio timeline, smoothing and easing, model
checks, and the CLI's errors for a bad model, a busy port and a missing camera."""

from __future__ import annotations

import os
import queue
import shutil
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from avrig.cli import main
from capture.errors import ConfigError
from capture.messages import AudioBlock, Stamp
from fitting.arkit import INDEX, OTHER_INDICES, SPEECH_INDICES
from inference.features import HOP_SAMPLES, log_mel, window_bounds
from inference.live import AudioFeatures, LiveConfig, load_model
from inference.runtime import ModelError
from inference.smoothing import OneEuroConfig, OneEuroFilter, OutputSmoother, SmoothingConfig

REPO = Path(__file__).resolve().parents[2]
FRAME_NS = 16_666_667


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Untrained causal and non-causal networks exported as the runtime reads them."""
    import torch

    from inference.export import export_onnx
    from inference.features import NormStats
    from inference.model import AVNet, NetConfig

    d = tmp_path_factory.mktemp("models")
    torch.manual_seed(0)
    return {
        ctx: export_onnx(AVNet(NetConfig(context=ctx)), NormStats.identity(), d / f"{ctx}.onnx")
        for ctx in ("causal", "noncausal")
    }


def block(first: int, samples: np.ndarray, arrival_ns: int) -> AudioBlock:
    stamp = Stamp(t_device_ns=first, seq=first // 160, clock_id="t", t_arrival_ns=arrival_ns)
    return AudioBlock(stamp, samples.astype(np.int16), 16_000, first)


# -- streaming features ------------------------------------------------------------------------


def test_streaming_features_equal_the_offline_log_mel_on_the_take_timeline() -> None:
    rng = np.random.default_rng(1)
    audio = (rng.normal(0, 3000, 16_000)).astype(np.int16)
    q: queue.SimpleQueue = queue.SimpleQueue()
    # A stream that starts mid-take (sample 1000, not on the hop grid), in odd block sizes.
    first = 1000
    pos = first
    for n in (160, 77, 512, 1, 2000, 160, 3000):
        q.put(block(pos, audio[pos : pos + n], arrival_ns=pos))
        pos += n
    feats = AudioFeatures(q)
    feats.poll()
    offline = log_mel(audio[:pos])
    lo, hi = -(-first // HOP_SAMPLES) + 3, feats.n_frames  # frames entirely after the start
    w = feats.window(lo, hi)
    assert w is not None and w.shape == (hi - lo, 40)
    np.testing.assert_allclose(w, offline[lo:hi], rtol=0, atol=1e-5)
    assert feats.window(lo, hi + 1) is None  # a frame not yet computed is never invented
    # The block holding a window's last sample is the one whose arrival counts.
    assert feats.arrival_of(3800) == 3750  # block [3750, 3910) holds sample 3799
    assert feats.arrival_of(4000) == 3910  # block [3910, 6910) holds sample 3999
    assert feats.arrival_of(6910) == 3910
    assert feats.arrival_of(6911) is None  # not arrived yet


def test_a_gap_in_the_audio_is_zeros_and_the_frame_grid_stays_put() -> None:
    rng = np.random.default_rng(2)
    audio = (rng.normal(0, 3000, 8000)).astype(np.int16)
    q: queue.SimpleQueue = queue.SimpleQueue()
    q.put(block(0, audio[:3200], 0))
    q.put(block(4800, audio[4800:8000], 1))  # 1600 samples lost (an overflow)
    feats = AudioFeatures(q)
    feats.poll()
    with_gap = audio.copy()
    with_gap[3200:4800] = 0
    offline = log_mel(with_gap)
    np.testing.assert_allclose(feats.window(0, feats.n_frames), offline, atol=1e-5)


def test_a_reopened_microphone_whose_count_starts_again_is_taken_up_not_left_queued() -> None:
    """The microphone came back (a new stream, its sample count from 0 again) while the
    features still hold the old timeline, seconds further on: a frame asking for a window of
    the new timeline drains the queue to it instead of finding the old count 'far enough'."""
    rng = np.random.default_rng(4)
    audio = (rng.normal(0, 3000, 80_000)).astype(np.int16)
    q: queue.SimpleQueue = queue.SimpleQueue()
    for pos in range(0, 72_000, 1600):  # 4.5 s of the first session
        q.put(block(pos, audio[pos : pos + 1600], pos))
    feats = AudioFeatures(q)
    feats.poll()
    assert feats.n_frames > 400
    for pos in range(0, 16_000, 1600):  # the second session, from sample 0
        q.put(block(pos, audio[pos : pos + 1600], 100_000 + pos))
    feats.poll(until_frame=50)  # a frame 0.5 s into the new session
    assert feats.window(20, 50) is not None
    np.testing.assert_allclose(feats.window(20, 50), log_mel(audio[:16_000])[20:50], atol=1e-5)
    # and waiting for it does the same
    feats2 = AudioFeatures(q2 := queue.SimpleQueue())
    for pos in range(0, 72_000, 1600):
        q2.put(block(pos, audio[pos : pos + 1600], pos))
    feats2.poll()
    for pos in range(0, 16_000, 1600):
        q2.put(block(pos, audio[pos : pos + 1600], 100_000 + pos))
    assert feats2.wait_for(50, lambda: False) and feats2.window(20, 50) is not None


def test_causal_window_ends_within_17_5_ms_after_the_frame() -> None:
    for s in np.linspace(3000, 3160, 17):
        _, stop = window_bounds(s, "causal")
        end = (stop - 1) * HOP_SAMPLES + 400
        assert 0 < end - s <= 280  # 17.5 ms at 16 kHz: what a causal frame waits for
        _, stop_nc = window_bounds(s, "noncausal")
        assert (stop_nc - stop) * HOP_SAMPLES == 1600  # 100 ms more for the look-ahead


# -- smoothing -----------------------------------------------------------------------------------


def test_one_euro_removes_jitter_when_still_and_follows_a_fast_step() -> None:
    rng = np.random.default_rng(3)
    f = OneEuroFilter(OneEuroConfig(min_cutoff_hz=2.0, beta=4.0))
    still = 0.3 + rng.normal(0, 0.02, 300)
    out = np.array([f(np.array([v]), i * FRAME_NS)[0] for i, v in enumerate(still)])
    assert np.std(np.diff(out[60:])) < np.std(np.diff(still[60:])) / 4
    # A jaw opening by 0.6 in one frame is at 90 % within 4 frames (67 ms).
    t0 = 300 * FRAME_NS
    steps = [f(np.array([0.9]), t0 + i * FRAME_NS)[0] for i in range(1, 10)]
    assert steps[3] > 0.3 + 0.9 * 0.6


def test_face_lost_eases_video_controls_to_neutral_and_speech_follows_the_network() -> None:
    sm = OutputSmoother(SmoothingConfig(enabled=False, neutral_ease_s=0.25))
    w = np.full(52, 0.6)
    pose = np.array([0.2, -0.1, 0.05, 10.0, -5.0, 620.0])
    sm.update(w, pose, 0, video_ok=True)
    garbage = np.full(52, 0.9)  # what the network says from a zero crop
    garbage[INDEX["jawOpen"]] = 0.4
    out_w = out_p = None
    for i in range(1, 61):  # one second of face lost
        out_w, out_p = sm.update(garbage, np.zeros(6), i * FRAME_NS, video_ok=False)
    assert out_w is not None and out_p is not None
    assert np.all(out_w[list(OTHER_INDICES)] < 0.9 * np.exp(-1.0 / 0.25) + 1e-3)
    np.testing.assert_allclose(out_w[list(SPEECH_INDICES)], garbage[list(SPEECH_INDICES)])
    assert np.abs(out_p[:3]).max() < 0.01  # facing the camera
    np.testing.assert_allclose(out_p[3:], pose[3:], atol=0.5)  # held where it was last seen
    # Face back: the network's video outputs return smoothly, not in one jump.
    back, _ = sm.update(w, pose, 61 * FRAME_NS, video_ok=True)
    assert back[INDEX["eyeBlinkLeft"]] < 0.1


# -- config and model checks ---------------------------------------------------------------------


def test_live_config_refuses_nonsense() -> None:
    with pytest.raises(ConfigError):
        LiveConfig(model_path=Path("m.onnx"), context="lookahead")
    with pytest.raises(ConfigError):
        LiveConfig(model_path=Path("m.onnx"), seconds=0)
    cfg = LiveConfig(model_path=Path("m.onnx"))
    assert cfg.sync_config().expect_depth is False  # live inference does not wait for depth
    assert cfg.wait_ns < LiveConfig(model_path=Path("m"), context="noncausal").wait_ns


def test_model_of_the_other_context_is_refused_with_the_flag_to_use(models) -> None:
    with pytest.raises(ModelError) as e:
        load_model(LiveConfig(model_path=models["noncausal"]))
    assert "--noncausal" in (e.value.hint or "")
    m = load_model(LiveConfig(model_path=models["noncausal"], context="noncausal"))
    assert m.audio_frames == 21


def _cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    rc = main(argv)
    return rc, capsys.readouterr().err


def test_cli_missing_corrupt_and_mismatched_models_are_clear_errors(
    models, tmp_path: Path, capsys
) -> None:
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    for model, says in (
        (tmp_path / "none.onnx", "No model file"),
        (bad, "not a readable ONNX model"),
        (models["noncausal"], "is a noncausal model"),
    ):
        rc, err = _cli(
            ["live", "--backend", "sim", "--model", str(model), "--seconds", "1"], capsys
        )
        assert rc == 2 and says in err, err
        # the same checks before a replay opens anything
        rc, err = _cli(["replay", str(tmp_path / "no.mcap"), "--model", str(model)], capsys)
        assert rc == 2


def test_cli_preview_port_in_use_is_a_clear_error(models, capsys) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        rc, err = _cli(["live", "--backend", "sim", "--model", str(models["causal"]),
                        "--preview", str(port), "--seconds", "1"], capsys)  # fmt: skip
    assert rc == 2
    assert f"preview port {port}" in err and "in use" in err


def test_cli_missing_oak_camera_is_a_clear_error(models) -> None:
    """No OAK attached: depthai's discovery runs in a private network namespace."""
    if shutil.which("unshare") is None:
        pytest.skip("unshare is not installed")
    argv = None
    for a in (["unshare", "-n"], ["unshare", "-rn"]):
        if subprocess.run([*a, "true"], capture_output=True).returncode == 0:
            argv = a
            break
    if argv is None:
        pytest.skip("unshare -n is not permitted here")
    code = textwrap.dedent(
        f"""
        import sys
        from avrig.cli import main
        sys.exit(main(["live", "--backend", "oak", "--model", {str(models["causal"])!r},
                       "--no-mic", "--seconds", "1"]))
        """
    )
    env = dict(os.environ, DEPTHAI_TELEMETRY="0")
    r = subprocess.run([*argv, sys.executable, "-c", code], capture_output=True, text=True,
                       env=env, timeout=90, cwd=REPO)  # fmt: skip
    assert r.returncode == 2, r.stderr[-2000:]
    assert "avrig live: No OAK" in r.stderr


def test_a_microphone_far_ahead_of_the_camera_keeps_each_frames_window() -> None:
    """A take replayed as fast as it reads can queue seconds of audio before the camera's
    frame asks for its window: taking only what the frame needs keeps the window in the ring."""
    rng = np.random.default_rng(4)
    audio = (rng.normal(0, 3000, 16_000 * 8)).astype(np.int16)
    q: queue.SimpleQueue = queue.SimpleQueue()
    for pos in range(0, audio.size, 1024):  # 8 s queued at once: more than the ring holds
        q.put(block(pos, audio[pos : pos + 1024], arrival_ns=pos))
    feats = AudioFeatures(q)
    offline = log_mel(audio)
    for s in (8000.0, 16_000.0 * 3, 16_000.0 * 6.5):  # frames in take order
        first, stop = window_bounds(s, "noncausal")
        assert feats.wait_for(stop, deadline=lambda: False)
        w = feats.window(first, stop)
        assert w is not None, (s, feats.n_frames, stop)
        np.testing.assert_allclose(w, offline[first:stop], atol=1e-5)


def test_the_hand_over_keeps_the_newest_bundle_and_counts_every_drop() -> None:
    from types import SimpleNamespace

    from inference.live import BundleSlot

    now = [0]
    slot = BundleSlot(shed=True, max_age_ns=25_000_000, now_ns=lambda: now[0])
    b = [SimpleNamespace(name=k) for k in range(5)]
    for x in b[:3]:  # the worker is busy while three frames come
        slot.put(x)  # type: ignore[arg-type]
    assert slot.get() is b[2], "latest frame wins"
    assert slot.shed == {"stale": 2, "late": 0, "overtaken": 0}
    slot.put(b[3])  # type: ignore[arg-type]
    now[0] = 30_000_000  # it waited 30 ms in the slot: late, dropped when taken
    slot.put(b[4])  # type: ignore[arg-type]
    assert slot.shed["stale"] == 3
    now[0] = 70_000_000
    slot.put(None)  # the end: the one still held is delivered, not dropped as late
    assert slot.get() is b[4] and slot.get() is None
    assert slot.n_shed == 3
    # late: a bundle that waited past max_age while more frames keep coming
    slot2 = BundleSlot(shed=True, max_age_ns=25_000_000, now_ns=lambda: now[0])
    now[0] = 0
    slot2.put(b[0])  # type: ignore[arg-type]
    now[0] = 40_000_000
    import threading

    got: list = []
    th = threading.Thread(target=lambda: got.append(slot2.get()))
    th.start()
    th.join(0.2)
    assert slot2.shed["late"] == 1 and not got, "the stale one is dropped; it waits for a fresh one"
    slot2.put(b[1])  # type: ignore[arg-type]
    th.join(2.0)
    assert got == [b[1]]


def test_without_a_real_clock_nothing_is_shed() -> None:
    from types import SimpleNamespace

    from inference.live import BundleSlot

    slot = BundleSlot(shed=False, max_age_ns=1, now_ns=None)
    items = [SimpleNamespace(k=k) for k in range(100)]
    for x in items:
        slot.put(x)  # type: ignore[arg-type]
    slot.put(None)
    out = []
    while (x := slot.get()) is not None:
        out.append(x)
    assert out == items and slot.n_shed == 0


def test_an_empty_slot_times_out_like_a_queue() -> None:
    """The worker waits on the slot with a timeout (to go on from audio alone while the
    camera is away): an empty slot raises queue.Empty after it, a put wakes it."""
    import threading
    import time
    from types import SimpleNamespace

    from inference.live import BundleSlot

    slot = BundleSlot(shed=True, max_age_ns=10**12, now_ns=time.monotonic_ns)
    with pytest.raises(queue.Empty):
        slot.get(timeout=0.05)
    b = SimpleNamespace(k=1)
    threading.Timer(0.05, slot.put, args=(b,)).start()
    assert slot.get(timeout=5.0) is b
    slot.put(None)
    assert slot.get(timeout=0.05) is None


# -- shedding at every stage (issue #14): fake clocks, no timing ---------------------------


class _FakeModel:
    def __init__(self) -> None:
        self.calls = 0

    def predict(self, crop, mel, audio_present, video_present):  # type: ignore[no-untyped-def]
        self.calls += 1
        return {"blendshapes": np.zeros(52, np.float32), "head_pose": np.zeros(6, np.float32)}


class _FakeTracker:
    def __init__(self) -> None:
        self.images: list[np.ndarray] = []

    def update(self, image, t_host_ns):  # type: ignore[no-untyped-def]
        from inference.face_track import Track

        self.images.append(image)
        return Track(t_host_ns, None, None, False, 1, False)


class _FakePreview:
    image_period_s = 1.0 / 15.0

    def __init__(self) -> None:
        self.images: list[np.ndarray | None] = []

    def publish(self, live_frame, bgr=None, audio_level_db=None, stats=None):  # type: ignore[no-untyped-def]
        self.images.append(bgr)


def _bundle(k: int, *, arrival_ns: int | None = None, audio=None, jpeg: bytes | None = None):  # type: ignore[no-untyped-def]
    from capture.messages import VideoFrame
    from sync.synchroniser import Bundle

    t = k * FRAME_NS
    stamp = Stamp(
        t_device_ns=t, seq=k, clock_id="t", t_arrival_ns=t if arrival_ns is None else arrival_ns
    )
    rgb = (
        VideoFrame(stamp, 16, 8, jpeg=jpeg)
        if jpeg is not None
        else VideoFrame(stamp, 16, 8, image=np.zeros((8, 16, 3), np.uint8))
    )
    return Bundle(rgb, t, None, None, None, audio, frozenset({"depth"}), "complete")


def _worker(now: list[int] | None, features: AudioFeatures | None = None, preview=None):  # type: ignore[no-untyped-def]
    from inference.live import _Worker

    cfg = LiveConfig(model_path=Path("unused.onnx"), virtual_time=now is None)
    clock = None if now is None else (lambda: now[0])
    model, tracker = _FakeModel(), _FakeTracker()
    feats = features if features is not None else AudioFeatures(None)
    w = _Worker(cfg, model, tracker, feats, [], preview, None, clock)  # type: ignore[arg-type]
    return w, model, tracker


def test_a_frame_overtaken_before_the_network_is_dropped_and_counted() -> None:
    """Its inputs were ready more than shed_age_ns ago and a newer frame waits: the network
    call would only delay the newer one. A late frame with nothing newer, or a fresh one
    with something newer, still goes out."""
    now = [0]
    w, model, _ = _worker(now)
    w.bundles.put(_bundle(1))
    assert w.bundles.get(timeout=1.0) is not None
    now[0] = FRAME_NS + 30 * 1_000_000  # 30 ms after its arrival: older than the 25 ms budget
    w.process(_bundle(1))
    assert w.n_outputs == 1 and model.calls == 1, "late, but nothing newer waits: it goes out"
    w.bundles.put(_bundle(2))  # now a newer one waits
    now[0] = 3 * FRAME_NS
    w.process(_bundle(2, arrival_ns=3 * FRAME_NS - 5_000_000))  # fresh (5 ms): goes out
    assert w.n_outputs == 2 and w.bundles.shed["overtaken"] == 0
    now[0] = 3 * FRAME_NS + 26_000_000
    w.process(_bundle(3, arrival_ns=3 * FRAME_NS))
    assert w.bundles.shed["overtaken"] == 1 and w.n_outputs == 2 and model.calls == 2
    # without shedding (or under virtual time) nothing is dropped there
    v, vmodel, _ = _worker(None)
    v.bundles.put(_bundle(4))
    v.process(_bundle(3, arrival_ns=0))
    assert v.n_outputs == 1 and vmodel.calls == 1 and v.bundles.shed["overtaken"] == 0


class _SlowModel(_FakeModel):
    """A network call that takes ``ns`` on the fake clock (the worker lost its core)."""

    def __init__(self, now: list[int], ns: int) -> None:
        super().__init__()
        self.now, self.ns = now, ns

    def predict(self, crop, mel, audio_present, video_present):  # type: ignore[no-untyped-def]
        self.now[0] += self.ns
        return super().predict(crop, mel, audio_present, video_present)


def test_a_frame_whose_network_call_ran_past_the_budget_is_dropped_before_the_sends() -> None:
    """Fresh at the network (5 ms), but the call took 30 ms: with a newer frame waiting it
    would go out 35 ms after its last input, past the budget (1.75 frame intervals, 29.2
    ms), so it is dropped as overtaken before the sends, and the rest-of-work estimate
    learns the slow call. With nothing newer waiting, or a call that stays inside the budget, it goes out."""
    now = [0]
    w, _, _ = _worker(now)
    slow = _SlowModel(now, 30_000_000)
    w.model = slow
    w.bundles.put(_bundle(2))  # a newer frame waits
    now[0] = FRAME_NS + 5_000_000
    w.process(_bundle(1))
    assert w.bundles.shed["overtaken"] == 1 and slow.calls == 1 and w.n_outputs == 0
    assert w._rest_ns == 30_000_000 // 5
    slow.ns = 10_000_000  # 5 + 10 ms: inside the budget, goes out
    now[0] = FRAME_NS + 5_000_000
    w.process(_bundle(1))
    assert w.n_outputs == 1 and w.bundles.shed["overtaken"] == 1
    u, _, _ = _worker(now)  # nothing newer waits: late, but it goes out
    u.model = _SlowModel(now, 30_000_000)
    now[0] = 2 * FRAME_NS + 5_000_000
    u.process(_bundle(2))
    assert u.n_outputs == 1 and u.bundles.shed["overtaken"] == 0
    # under virtual time nothing is dropped there
    v, _, _ = _worker(None)
    v.model = _SlowModel(now, 30_000_000)
    v.bundles.put(_bundle(4))
    v.process(_bundle(3, arrival_ns=0))
    assert v.n_outputs == 1 and v.bundles.shed["overtaken"] == 0


def test_a_frame_that_would_pass_the_budget_with_the_rest_of_its_work_is_dropped() -> None:
    """10 ms old at the network, when the network and the sends have lately taken 30 ms:
    it would go out 40 ms after its last input, past the budget (1.75 frame intervals, 29.2
    ms), so with a newer frame waiting it is dropped; with the rest taking 15 ms it goes
    out."""
    now = [0]
    w, model, _ = _worker(now)
    w._rest_ns = 30_000_000
    w.bundles.put(_bundle(2))
    now[0] = FRAME_NS + 10_000_000
    w.process(_bundle(1))
    assert w.bundles.shed["overtaken"] == 1 and model.calls == 0
    w._rest_ns = 15_000_000
    w.process(_bundle(1))
    assert w.n_outputs == 1 and model.calls == 1
    # the rest of the work is measured: here it took no time on the fake clock
    assert w._rest_ns == 15_000_000 - 15_000_000 // 5
    with pytest.raises(ConfigError):
        LiveConfig(model_path=Path("m.onnx"), budget_frames=0.1)


def test_with_a_tracking_thread_every_frame_is_sent_or_shed_in_order() -> None:
    """track_thread: decode and track a frame ahead on a thread of their own; the two
    hand-overs' drops are counted together, the frames sent stay in order."""
    from inference.live import _Worker

    now = [0]
    cfg = LiveConfig(model_path=Path("unused.onnx"), track_thread=True)
    model, tracker = _FakeModel(), _FakeTracker()
    sent: list[int] = []
    w = _Worker(cfg, model, tracker, AudioFeatures(None), [], None,  # type: ignore[arg-type]
                lambda f: sent.append(f.seq), lambda: now[0])  # fmt: skip
    assert w.pipelined
    w.start()
    for k in range(200):
        w.bundles.put(_bundle(k))
    w.bundles.put(None)
    w.join()
    assert w.error is None
    assert len(sent) == w.n_outputs and len(sent) + sum(w.shed.values()) == 200
    assert sent == sorted(sent) and sent[-1] == 199, "the newest frame always goes out"
    assert set(w.shed) == {"stale", "late", "overtaken"} and w.shed["late"] == 0


def test_the_slot_says_which_frame_came_before_the_one_taken_even_if_shed() -> None:
    from inference.live import BundleSlot

    now = [0]
    slot = BundleSlot(shed=True, max_age_ns=25_000_000, now_ns=lambda: now[0])
    assert slot.since_last_put_ns() is None
    for k in range(5):  # the worker is busy: four are shed as stale
        slot.put(_bundle(k))
    now[0] = 7
    assert slot.newer_waiting and slot.n_waiting == 1 and slot.since_last_put_ns() == 7
    b = slot.get(timeout=1.0)
    assert b is not None and b.t_host_ns == 4 * FRAME_NS
    assert slot.prev_t_host_ns == 3 * FRAME_NS, "the shed frame 3 came just before"
    assert not slot.newer_waiting and slot.shed["stale"] == 4
    slot.drop("overtaken")
    assert slot.shed["overtaken"] == 1 and slot.n_shed == 5


def _audio_stream(seconds: float, mic_latency_ns: int) -> tuple[queue.SimpleQueue, object]:
    """Blocks of 10 ms on a timeline whose sample s is at host time s / 16 kHz, each arriving
    ``mic_latency_ns`` after its last sample; and the bundles' audio clock model."""
    from sync.synchroniser import AudioWindow

    rng = np.random.default_rng(7)
    q: queue.SimpleQueue = queue.SimpleQueue()
    for pos in range(0, int(16_000 * seconds), 160):
        t_last = round((pos + 159) * 1e9 / 16_000)
        q.put(block(pos, rng.normal(0, 2000, 160), arrival_ns=t_last + mic_latency_ns))
    window = AudioWindow(np.zeros(0, np.int16), 0, 0, 16_000, 16_000.0, 0)
    return q, window


def test_frames_the_slot_shed_are_no_hole_to_fill_with_audio_only_outputs() -> None:
    """Under overload the slot sheds frames; the gap between the frames the worker takes is
    not a hole in the camera's stream, and filling it (a network call per shed frame) made
    the worker fall further behind with each fill (0.1 fps at load 15 before this fix)."""
    q, window = _audio_stream(1.0, 10_000_000)
    now = [0]
    w, model, _ = _worker(now, AudioFeatures(q))
    now[0] = 10 * FRAME_NS + 40_000_000
    w.bundles.put(_bundle(10, audio=window))
    w.process(w.bundles.get(timeout=1.0))  # type: ignore[arg-type]
    for k in range(11, 30):  # 19 frames (317 ms) while the worker was busy: 18 shed
        now[0] = k * FRAME_NS + 40_000_000
        w.bundles.put(_bundle(k, audio=window))
    w.process(w.bundles.get(timeout=1.0))  # type: ignore[arg-type]
    assert w.bundles.shed["stale"] == 18
    assert w.n_audio_only == 0 and w.n_hole_skipped == 0 and model.calls == 2


def test_outputs_go_on_from_the_audio_100_ms_after_the_last_frame() -> None:
    """Before the router calls the camera away (its read timeout, seconds), the worker goes
    on from the audio once no frame has come for 100 ms: live, not filled in late."""
    q, window = _audio_stream(1.0, 10_000_000)
    now = [0]
    w, model, _ = _worker(now, AudioFeatures(q))
    assert not w._no_frames(), "no frame yet: nothing to go on from"
    now[0] = 10 * FRAME_NS
    w.bundles.put(_bundle(10, audio=window))
    w.process(w.bundles.get(timeout=1.0))  # type: ignore[arg-type]
    now[0] += 90_000_000
    assert not w._no_frames()
    now[0] += 20_000_000
    assert w._no_frames()
    w.process_audio_only()
    assert w.n_audio_only == 1 and model.calls == 2


def test_a_real_hole_is_filled_but_not_with_stale_outputs_under_a_real_clock() -> None:
    """The camera lost 19 frames: under virtual time the hole is filled a frame period
    apart; under a real clock the hole frames whose audio came more than shed_age_ns ago
    are skipped and counted, and only the recent ones go out."""
    frames = {}
    for clock in ("virtual", "real"):
        q, window = _audio_stream(1.0, 10_000_000)
        now = [0] if clock == "real" else None
        w, model, _ = _worker(now, AudioFeatures(q))
        if now is not None:
            now[0] = 10 * FRAME_NS + 40_000_000
        w.process(_bundle(10, audio=window))
        if now is not None:
            now[0] = 30 * FRAME_NS + 25_000_000  # frame 29's audio came 14 ms ago, 28's 25.1
        w.process(_bundle(30, audio=window))  # frames 11..29 never came
        frames[clock] = (w.n_audio_only, w.n_hole_skipped, model.calls)
    filled, skipped, calls = frames["virtual"]
    assert filled == 19 and skipped == 0 and calls == 21
    filled, skipped, calls = frames["real"]
    assert skipped > 12 and filled + skipped == 19 and filled >= 1 and calls == 2 + filled


def test_the_preview_gets_a_colour_image_at_its_own_rate_the_tracker_grey_for_each_frame() -> None:
    import cv2

    rng = np.random.default_rng(3)
    img = rng.integers(0, 255, (8, 16, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    now = [0]
    preview = _FakePreview()
    w, _, tracker = _worker(now, preview=preview)
    for k in range(60):  # one second at 60 fps; the preview encodes 15 images a second
        now[0] = k * FRAME_NS + 1_000_000
        w.process(_bundle(k, jpeg=buf.tobytes()))
    shown = [b for b in preview.images if b is not None]
    assert len(preview.images) == 60 and len(shown) == 15
    assert all(b.shape == (8, 16, 3) for b in shown)
    assert all(t.ndim == 2 for t in tracker.images), "the tracker gets the luma only"
    colour = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    grey = cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY).astype(int)
    # within rounding, but for colours a decode clips (this noise has many; a sim frame at
    # 1280x720 differs in 0.004 % of its pixels by more than 1, at most by 5)
    diff = np.abs(tracker.images[0].astype(int) - grey)
    assert diff.mean() < 0.5 and np.mean(diff > 2) < 0.05


def test_a_preview_that_takes_jpegs_gets_the_cameras_own_at_its_rate_and_no_decode() -> None:
    import cv2

    class JpegPreview(_FakePreview):
        def __init__(self) -> None:
            super().__init__()
            self.jpegs: list[tuple[bytes, tuple[int, int]]] = []

        def publish_jpeg(self, jpeg: bytes, size: tuple[int, int]) -> None:
            self.jpegs.append((jpeg, size))

    ok, buf = cv2.imencode(".jpg", np.full((8, 16, 3), 90, np.uint8))
    assert ok
    now = [0]
    preview = JpegPreview()
    w, _, _ = _worker(now, preview=preview)
    for k in range(60):
        now[0] = k * FRAME_NS + 1_000_000
        w.process(_bundle(k, jpeg=buf.tobytes()))
    assert all(b is None for b in preview.images) and len(preview.images) == 60
    assert len(preview.jpegs) == 15 and all(j == (buf.tobytes(), (16, 8)) for j in preview.jpegs)


def test_the_preview_server_shows_a_jpeg_as_it_is() -> None:
    import base64

    from inference.preview import PreviewServer

    with PreviewServer(port=0) as server:
        assert server.image_period_s == pytest.approx(1 / 15)
        server.publish_jpeg(b"\xff\xd8jpeg", (1280, 720))
        assert server.stats.jpegs == 1
        assert base64.b64decode(server._jpeg or "") == b"\xff\xd8jpeg"
        assert server._jpeg_size == (1280, 720)


def test_a_background_thread_is_made_nicer_and_the_others_are_not() -> None:
    import threading

    from inference.runtime import BACKGROUND_NICE, lower_thread_priority

    if not hasattr(os, "getpriority"):
        pytest.skip("no per-thread priorities here")
    mine = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    seen: list[tuple[bool, int]] = []

    def body() -> None:
        ok = lower_thread_priority()
        seen.append((ok, os.getpriority(os.PRIO_PROCESS, threading.get_native_id())))

    th = threading.Thread(target=body)
    th.start()
    th.join()
    assert seen == [(True, min(19, mine + BACKGROUND_NICE))]
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == mine


def test_opencv_threads_are_set_for_the_run_and_put_back() -> None:
    import cv2

    from inference.live import _opencv_threads

    before = cv2.getNumThreads()
    with _opencv_threads(1):
        assert cv2.getNumThreads() == 1
    assert cv2.getNumThreads() == before
    with _opencv_threads(None):
        assert cv2.getNumThreads() == before
    with pytest.raises(ConfigError):
        LiveConfig(model_path=Path("m.onnx"), opencv_threads=0)
