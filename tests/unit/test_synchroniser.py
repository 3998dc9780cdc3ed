"""Synchroniser: clock mapping on a 10-minute synthetic take, bundling, stalls, accounting.

The synthetic take simulates stamps only (tiny payloads), with this timing model (also in
docs/sync.md):

* The device stamps are exact on the device's clock (hardware counters): video at
  mid-exposure, audio by sample count. The device clock runs at ``1 + drift`` host ns per
  device ns, from an offset of seconds.
* "2 ms timestamp jitter" is on the host-side stamps: the host-clock stamp the SDK claims for
  each message (depthai's ``getTimestamp()``, PortAudio's ADC time) is the truth plus
  Gaussian noise of 2 ms, and the arrival stamp carries a further positive scheduling delay
  (half-normal, 2 ms).
* Transport latency is uniform in 5-30 ms, and each stream's transport is FIFO (a message
  never overtakes the one before it), so arrival is the running maximum of truth + latency.
  An audio block arrives after its last sample.
* 0.5 % of the frames and audio blocks are lost before the host (sequence gaps; a lost audio
  block makes the next one an overflow that skips ahead).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from capture.errors import ConfigError
from capture.messages import AudioBlock, DepthFrame, Stamp, VideoFrame
from sync.synchroniser import Bundle, Forwarded, Message, SyncConfig, Synchroniser

MS = 1_000_000
WARM_UP_NS = 5_000 * MS  # the fits' first seconds after a start or a reset (docs/sync.md)
_JPEG = b"\xff\xd8\xff\xd9"
_DEPTH = np.zeros((2, 2), np.uint16)


@dataclass
class Take:
    messages: list[Message]
    rgb_true: dict[int, int]  # seq -> true host ns
    depth_true: dict[int, int]
    audio_t0_true_ns: float  # true host ns of sample 0
    audio_period_true_ns: float  # true sample period in host ns
    cam_drift_ppm: float
    mic_drift_ppm: float

    def audio_true(self, index: npt.ArrayLike) -> npt.NDArray[np.float64]:
        return self.audio_t0_true_ns + np.asarray(index, np.float64) * self.audio_period_true_ns


def _arrivals(
    rng: np.random.Generator, true_ns: npt.NDArray[np.int64], jitter_ns: float, lat_ns: tuple
) -> npt.NDArray[np.int64]:
    lat = rng.uniform(lat_ns[0], lat_ns[1], len(true_ns))
    sched = np.abs(rng.normal(0.0, jitter_ns, len(true_ns)))
    return np.maximum.accumulate(true_ns + (lat + sched).astype(np.int64))


def audio_value(index: npt.ArrayLike) -> npt.NDArray[np.int16]:
    """The synthetic signal: sample i is a known function of i, so windows can be checked."""
    return ((np.asarray(index, np.int64) * 7919) % 65521 - 32760).astype(np.int16)


def make_take(
    duration_s: float,
    *,
    seed: int,
    cam_drift_ppm: float = 280.0,
    mic_drift_ppm: float = -300.0,
    jitter_ns: float = 2 * MS,
    latency_ns: tuple[float, float] = (5 * MS, 30 * MS),
    drop: float = 0.005,
    block: int = 160,
    rate_hz: int = 16_000,
    host_stamps: bool = True,
) -> Take:
    """A take of 60 fps RGB, 30 fps depth and audio blocks, stamps only, in arrival order."""
    rng = np.random.default_rng(seed)
    host0 = 7_000_000_000_000 + int(rng.integers(0, 10**9))
    cam_dev0 = 3_000_000_000 + int(rng.integers(0, 10**9))  # the camera booted seconds ago
    n_rgb = round(duration_s * 60)
    rgb_dev = cam_dev0 + np.rint(np.arange(n_rgb) * 1e9 / 60).astype(np.int64)
    # Depth at 30 fps, mid-exposure 4 ms after every other RGB frame.
    n_depth = n_rgb // 2
    depth_dev = cam_dev0 + 4 * MS + np.rint(np.arange(n_depth) * 1e9 / 30).astype(np.int64)

    def cam_true(dev: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
        return host0 + np.rint((dev - cam_dev0) * (1 + cam_drift_ppm * 1e-6)).astype(np.int64)

    msgs: list[tuple[int, Message]] = []
    truths: list[dict[int, int]] = []
    for kind, dev in (("rgb", rgb_dev), ("depth", depth_dev)):
        true = cam_true(dev)
        keep = rng.random(len(dev)) >= drop
        arr = _arrivals(rng, true, jitter_ns, latency_ns)
        host = true + np.rint(rng.normal(0.0, jitter_ns, len(dev))).astype(np.int64)
        truths.append({int(s): int(true[s]) for s in np.flatnonzero(keep)})
        for s in np.flatnonzero(keep):
            stamp = Stamp(
                t_device_ns=int(dev[s]),
                seq=int(s),
                clock_id="synth:cam",
                t_arrival_ns=int(arr[s]),
                t_host_ns=int(host[s]) if host_stamps else None,
            )
            m: Message
            if kind == "rgb":
                m = VideoFrame(stamp=stamp, width=2, height=2, jpeg=_JPEG)
            else:
                m = DepthFrame(stamp=stamp, depth_mm=_DEPTH)
            msgs.append((int(arr[s]), m))
    # Audio: the ADC starts 0.3 s after the camera's first frame.
    period = 1e9 / rate_hz * (1 + mic_drift_ppm * 1e-6)
    audio_t0 = float(host0 + 300 * MS)
    n_blocks = int(duration_s * rate_hz) // block
    first = np.arange(n_blocks, dtype=np.int64) * block
    true_first = np.rint(audio_t0 + first * period).astype(np.int64)
    true_end = np.rint(audio_t0 + (first + block) * period).astype(np.int64)
    arr = _arrivals(rng, true_end, jitter_ns, latency_ns)
    adc = true_first + np.rint(rng.normal(0.0, jitter_ns, n_blocks)).astype(np.int64)
    keep = rng.random(n_blocks) >= drop
    keep[0] = True
    lost_before = False
    for b in range(n_blocks):
        if not keep[b]:
            lost_before = True
            continue
        stamp = Stamp(
            t_device_ns=int(first[b]) * 1_000_000_000 // rate_hz,
            seq=b,
            clock_id="synth:mic",
            t_arrival_ns=int(arr[b]),
            t_host_ns=int(adc[b]) if host_stamps else None,
        )
        samples = audio_value(np.arange(first[b], first[b] + block))
        msgs.append(
            (
                int(arr[b]),
                AudioBlock(
                    stamp=stamp,
                    samples=samples,
                    rate_hz=rate_hz,
                    first_sample=int(first[b]),
                    overflow=lost_before,
                ),
            )
        )
        lost_before = False
    msgs.sort(key=lambda am: am[0])  # stable: each stream stays in its own order
    return Take(
        messages=[m for _, m in msgs],
        rgb_true=truths[0],
        depth_true=truths[1],
        audio_t0_true_ns=audio_t0,
        audio_period_true_ns=period,
        cam_drift_ppm=cam_drift_ppm,
        mic_drift_ppm=mic_drift_ppm,
    )


def run_virtual(
    sync: Synchroniser, messages: list[Message]
) -> tuple[list[Bundle], list[Forwarded]]:
    """Push in arrival order with "now" = the latest arrival stamp, then flush."""
    bundles: list[Bundle] = []
    fwd: list[Forwarded] = []
    for m in messages:
        sync.push(m)
        bundles += sync.pop_ready(sync.latest_arrival_ns)
        fwd += sync.pop_forwarded()
    bundles += sync.flush()
    fwd += sync.pop_forwarded()
    return bundles, fwd


# --- the 10-minute take ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def ten_minutes() -> tuple[Take, Synchroniser, list[Bundle], list[Forwarded], float]:
    take = make_take(600.0, seed=11, cam_drift_ppm=280.0, mic_drift_ppm=-300.0, block=160)
    sync = Synchroniser()
    t0 = time.process_time()  # CPU time: the build machine is shared, wall time is noisy
    bundles, fwd = run_virtual(sync, take.messages)
    return take, sync, bundles, fwd, time.process_time() - t0


def test_ten_minute_take_sizes_and_speed(ten_minutes) -> None:
    take, _sync, bundles, fwd, elapsed_s = ten_minutes
    n_audio = sum(isinstance(m, AudioBlock) for m in take.messages)
    assert len(take.rgb_true) > 35_700 and len(take.depth_true) > 17_850 and n_audio > 59_500
    # Every delivered RGB frame has exactly one bundle, in order.
    assert [b.rgb.stamp.seq for b in bundles] == sorted(take.rgb_true)
    assert len(fwd) == len(take.messages)
    # 114k messages; the synchroniser must be far faster than real time (600 s of take).
    assert elapsed_s < 15.0, f"{elapsed_s:.1f} s of CPU for a 10-minute take"


def test_rgb_and_depth_host_times_within_half_a_millisecond(ten_minutes) -> None:
    take, _sync, bundles, fwd, _ = ten_minutes
    rgb_err = np.array([b.t_host_ns - take.rgb_true[b.rgb.stamp.seq] for b in bundles])
    depth_err = np.array(
        [f.t_host_ns - take.depth_true[f.msg.stamp.seq] for f in fwd if f.stream == "depth"]
    )
    assert len(depth_err) == len(take.depth_true)
    assert np.percentile(np.abs(rgb_err), 99) < 0.5 * MS
    assert np.percentile(np.abs(depth_err), 99) < 0.5 * MS
    # And no bias worth speaking of: the mean error is well below the jitter.
    assert abs(rgb_err.mean()) < 0.1 * MS and abs(depth_err.mean()) < 0.1 * MS


def test_audio_sample_times_within_half_a_millisecond(ten_minutes) -> None:
    take, _sync, bundles, fwd, _ = ten_minutes
    blocks = [f for f in fwd if f.stream == "audio"]
    idx = np.array([f.msg.first_sample for f in blocks])
    err = np.array([f.t_host_ns for f in blocks]) - take.audio_true(idx)
    assert np.percentile(np.abs(err), 99) < 0.5 * MS
    # The windows' first samples, as bundles report them.
    wins = [b.audio for b in bundles if b.audio is not None]
    werr = np.array([w.t0_host_ns for w in wins]) - take.audio_true([w.first_sample for w in wins])
    assert np.percentile(np.abs(werr), 99) < 0.5 * MS


def test_drift_estimated_within_5_ppm(ten_minutes) -> None:
    take, sync, *_ = ten_minutes
    models = sync.models()
    assert abs(models["rgb"].drift_ppm - take.cam_drift_ppm) < 5.0
    # Depth is mapped through the RGB fit (one camera clock); its own fit agrees.
    assert models["depth"] == models["rgb"]
    assert abs(sync.own_models()["depth"].drift_ppm - take.cam_drift_ppm) < 5.0
    assert abs(models["audio"].drift_ppm - take.mic_drift_ppm) < 5.0
    # The audio model's rate is the true sample rate measured in host time.
    true_rate = 1e9 / take.audio_period_true_ns
    assert abs(models["audio"].rate_hz - true_rate) < 16_000 * 5e-6
    assert models["rgb"].source == "host_stamps"


def test_bundles_carry_the_right_audio_and_nearest_depth(ten_minutes) -> None:
    take, _sync, bundles, _fwd, _ = ten_minutes
    complete = [b for b in bundles if b.complete]
    # Audio that is missing from a window is exactly the lost blocks' samples (or what lies
    # before the microphone started), never samples that arrived.
    have = np.zeros(600 * 16_000 + 3200, bool)
    for m in take.messages:
        if isinstance(m, AudioBlock):
            have[m.first_sample : m.first_sample + m.n_samples] = True
    for b in bundles:
        assert b.audio is not None or b.t_host_ns < take.audio_t0_true_ns + 200 * MS
        if b.audio is not None:
            lo, hi = b.audio.first_sample, b.audio.first_sample + 3200
            expected = int((~have[max(lo, 0) : max(hi, 0)]).sum()) + max(0, min(hi, 0) - lo)
            assert b.audio.missing_samples == expected
            assert ("audio" in b.missing) == (expected > 0)
    assert sum("depth" in b.missing for b in bundles) == 0
    assert len(complete) > 0.8 * len(bundles)
    depth_seqs = np.array(sorted(take.depth_true))
    depth_t = np.array([take.depth_true[s] for s in depth_seqs])
    wrong_depth = 0
    lead_err: list[float] = []
    warm = take.rgb_true[min(take.rgb_true)] + WARM_UP_NS
    for b in bundles[::3]:
        t_true = take.rgb_true[b.rgb.stamp.seq]
        k = int(np.argmin(np.abs(depth_t - t_true)))
        if abs(depth_t[k] - t_true) <= 50 * MS:
            assert b.depth is not None
            # Ties (equal distance to two depth frames) cannot happen here: offsets are 4/12 ms.
            wrong_depth += b.depth.stamp.seq != depth_seqs[k]
            # RGB and depth share the camera clock and so one fit: their offset is a
            # device-clock difference times (1 + drift), exact to nanoseconds, from the start.
            assert abs(b.depth_offset_ns - (depth_t[k] - t_true)) < 20_000
        if t_true < warm:
            continue
        if b.audio is not None and b.audio.missing_samples == 0:
            w = b.audio
            assert len(w.samples) == 3200
            assert np.array_equal(w.samples, audio_value(np.arange(3200) + w.first_sample))
            # The window starts 100 ms (1600 samples) before the frame's true time.
            lead_err.append(t_true - take.audio_true(w.first_sample) - 100 * MS)
    assert wrong_depth == 0
    # Two mappings (RGB and audio) and rounding to a sample: still within 0.5 ms at p99.
    assert np.percentile(np.abs(lead_err), 99) < 0.5 * MS, np.percentile(np.abs(lead_err), 99)
    # Signed offsets: RGB frames sit 4 ms before or 12.67 ms after a depth frame.
    offs = np.array([b.depth_offset_ns for b in complete if b.t_host_ns > warm]) / MS
    near4 = np.abs(offs - 4.0) < 1.0
    near_m127 = np.abs(offs + 12.67) < 1.0
    assert near4.mean() > 0.45 and (near4 | near_m127).mean() > 0.97


def test_accounting_balances_on_the_take(ten_minutes) -> None:
    take, sync, *_ = ten_minutes
    loss = sync.accounting()
    assert loss.balanced
    for name in ("rgb", "depth", "audio"):
        s = loss.streams[name]
        assert s.pending == 0 and s.n_dropped == 0 and s.received == s.forwarded
    n_rgb_lost = 36_000 - len(take.rgb_true)
    assert loss.streams["rgb"].seq_missing == n_rgb_lost
    audio = loss.streams["audio"]
    firsts = np.array([m.first_sample for m in take.messages if isinstance(m, AudioBlock)])
    jumps = np.diff(firsts) - 160
    assert audio.seq_gaps == np.count_nonzero(jumps) == audio.audio_overflows > 0
    assert audio.audio_missing_samples == jumps.sum() and audio.seq_missing == 0
    assert loss.as_dict()["rgb"]["received"] == len(take.rgb_true)


# --- behaviour on short takes ---------------------------------------------------------------


def test_late_audio_gives_incomplete_bundles_not_drops() -> None:
    take = make_take(5.0, seed=3, drop=0.0)
    # Hold back the audio: it all arrives 2 s late, after every bundle has timed out.
    late = 2_000 * MS
    msgs = []
    for m in take.messages:
        if isinstance(m, AudioBlock):
            s = m.stamp
            st2 = Stamp(s.t_device_ns, s.seq, s.clock_id, s.t_arrival_ns + late, s.t_host_ns)
            m = AudioBlock(st2, m.samples, m.rate_hz, m.first_sample, m.overflow)
        msgs.append(m)
    msgs.sort(key=lambda m: m.stamp.t_arrival_ns)
    sync = Synchroniser()
    bundles, _ = run_virtual(sync, msgs)
    assert [b.rgb.stamp.seq for b in bundles] == sorted(take.rgb_true)
    timed_out = [b for b in bundles if b.reason == "timeout"]
    assert len(timed_out) > 0.5 * len(bundles)
    assert all("audio" in b.missing for b in timed_out)
    assert sync.accounting().balanced


def test_no_rgb_frame_dropped_when_depth_stops() -> None:
    take = make_take(6.0, seed=4, drop=0.0)
    stop_t = take.depth_true[60]  # depth stops two seconds in
    msgs = [m for m in take.messages if not (isinstance(m, DepthFrame) and m.stamp.seq > 60)]
    sync = Synchroniser()
    bundles, _ = run_virtual(sync, msgs)
    assert [b.rgb.stamp.seq for b in bundles] == sorted(take.rgb_true)
    after = [b for b in bundles if take.rgb_true[b.rgb.stamp.seq] > stop_t + 60 * MS]
    assert len(after) > 200
    assert all("depth" in b.missing and b.depth is None for b in after)
    assert all(b.reason == "timeout" for b in after)
    before = [b for b in bundles if take.rgb_true[b.rgb.stamp.seq] < stop_t - 30 * MS]
    assert all(b.depth is not None for b in before[2:])


def test_memory_bounded_when_rgb_stalls() -> None:
    cfg = SyncConfig(max_depth_frames=16)
    take = make_take(20.0, seed=5, drop=0.0)
    msgs = [m for m in take.messages if not (isinstance(m, VideoFrame) and m.stamp.seq > 60)]
    sync = Synchroniser(cfg)
    peak_depth = peak_audio = 0
    for m in msgs:
        sync.push(m)
        sync.pop_ready(sync.latest_arrival_ns)
        sync.pop_forwarded()
        loss = sync.accounting()
        if "depth" in loss.streams and "audio" in loss.streams:
            peak_depth = max(peak_depth, loss.streams["depth"].pending)
            peak_audio = max(peak_audio, loss.streams["audio"].pending)
    assert 0 < peak_depth <= 16
    # The audio ring holds 2 s: at 100 blocks/s, at most ~200 blocks plus one.
    assert peak_audio <= 202
    sync.flush()
    assert sync.accounting().balanced


def test_pending_rgb_bounded_when_audio_stalls() -> None:
    cfg = SyncConfig(max_pending_rgb=10, timeout_ns=1_000 * MS)
    take = make_take(5.0, seed=6, drop=0.0)
    msgs = [m for m in take.messages if not isinstance(m, AudioBlock)]
    sync = Synchroniser(cfg)
    bundles: list[Bundle] = []
    for m in msgs:
        sync.push(m)
        bundles += sync.pop_ready(sync.latest_arrival_ns)
        assert sync.accounting().streams["rgb"].pending <= 10
    bundles += sync.flush()
    assert len(bundles) == len(take.rgb_true)
    assert any(b.reason == "overflow" for b in bundles)


def test_duplicates_and_bad_timestamps_are_dropped_with_reasons() -> None:
    take = make_take(3.0, seed=7, drop=0.0)
    rgb = [m for m in take.messages if isinstance(m, VideoFrame)]
    dup = rgb[50]
    s = rgb[51].stamp
    back = VideoFrame(
        Stamp(s.t_device_ns - 30 * MS, s.seq + 1000, s.clock_id, s.t_arrival_ns), 2, 2, jpeg=_JPEG
    )
    msgs = list(take.messages)
    i = msgs.index(rgb[51])
    msgs[i + 1 : i + 1] = [dup, back]
    sync = Synchroniser()
    bundles, _ = run_virtual(sync, msgs)
    rgb_loss = sync.accounting().streams["rgb"]
    assert rgb_loss.dropped == {"duplicate_seq": 1, "bad_timestamp": 1}
    assert rgb_loss.received == len(rgb) + 2 and rgb_loss.balanced
    assert len(bundles) == len(rgb)


def test_camera_clock_reset_detected_and_mapping_recovers() -> None:
    take = make_take(40.0, seed=8, drop=0.0)
    # The camera reboots 20 s in: device time and sequence numbers restart near zero.
    cut = take.rgb_true[1200]
    msgs: list[Message] = []
    for m in take.messages:
        if isinstance(m, VideoFrame | DepthFrame) and m.stamp.t_arrival_ns > cut + 30 * MS:
            s = m.stamp
            back = 10_000_000_000
            st2 = Stamp(s.t_device_ns - back, s.seq, s.clock_id, s.t_arrival_ns, s.t_host_ns)
            if isinstance(m, VideoFrame):
                m = VideoFrame(st2, 2, 2, jpeg=_JPEG)
            else:
                m = DepthFrame(st2, _DEPTH)
        msgs.append(m)
    sync = Synchroniser()
    bundles, _ = run_virtual(sync, msgs)
    loss = sync.accounting()
    assert loss.streams["rgb"].clock_resets == 1 and loss.streams["depth"].clock_resets == 1
    assert loss.streams["audio"].clock_resets == 0
    assert [e.kind for e in sync.events() if e.kind == "reset"] == ["reset", "reset"]
    err = np.array([b.t_host_ns - take.rgb_true[b.rgb.stamp.seq] for b in bundles])
    # Good before the reset (after the warm-up) and again a few seconds after it.
    assert np.percentile(np.abs(err[300:1100]), 99) < 0.5 * MS
    assert np.percentile(np.abs(err[1200 + 5 * 60 :]), 99) < 0.5 * MS
    assert sync.models()["rgb"].epoch == 1


def test_audio_clock_reset_restarts_the_timeline() -> None:
    take = make_take(20.0, seed=9, drop=0.0)
    msgs: list[Message] = []
    for m in take.messages:
        if isinstance(m, AudioBlock) and m.first_sample >= 160_000:
            s = m.stamp
            st2 = Stamp(s.t_device_ns, s.seq, s.clock_id, s.t_arrival_ns, s.t_host_ns)
            m = AudioBlock(st2, m.samples, m.rate_hz, m.first_sample - 160_000)
        msgs.append(m)
    sync = Synchroniser()
    bundles, _fwd = run_virtual(sync, msgs)
    assert sync.accounting().streams["audio"].clock_resets == 1
    late = [b for b in bundles if take.rgb_true[b.rgb.stamp.seq] > take.audio_true(165_000)]
    assert late and all(b.audio is not None for b in late)
    # After the reset, sample k of the new epoch is sample k + 160000 of the old timeline.
    errs = [
        b.audio.t0_host_ns - take.audio_true(b.audio.first_sample + 160_000)
        for b in late[300:]
        if b.audio is not None
    ]
    assert np.percentile(np.abs(errs), 99) < 0.5 * MS
    assert sync.accounting().balanced


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    drop=st.floats(0.0, 0.2),
    dup=st.floats(0.0, 0.2),
    shuffle_window=st.integers(0, 40),
)
def test_accounting_holds_for_random_interleavings(
    seed: int, drop: float, dup: float, shuffle_window: int
) -> None:
    take = make_take(1.5, seed=seed, drop=drop)
    rng = np.random.default_rng(seed)
    # Interleave the streams arbitrarily (each stream keeps its own order) and repeat some.
    by_stream: dict[type, list[Message]] = {}
    for m in take.messages:
        by_stream.setdefault(type(m), []).append(m)
        if rng.random() < dup:
            by_stream[type(m)].append(m)
    keys = [k for k, v in by_stream.items() for _ in v]
    order = np.array([hash(k) for k in keys])
    order = order[rng.permutation(len(order))]
    iters = {k: iter(v) for k, v in by_stream.items()}
    ks = {hash(k): k for k in by_stream}
    msgs = [next(iters[ks[h]]) for h in order]
    sync = Synchroniser()
    received = 0
    for i, m in enumerate(msgs):
        sync.push(m)
        received += 1
        if shuffle_window and i % (shuffle_window + 1) == 0:
            sync.pop_ready(sync.latest_arrival_ns)
        loss = sync.accounting()
        assert loss.balanced
    sync.flush()
    loss = sync.accounting()
    assert loss.balanced
    assert sum(s.received for s in loss.streams.values()) == received
    assert all(s.pending == 0 for s in loss.streams.values())
    fwd = sync.pop_forwarded()
    assert len(fwd) == sum(s.forwarded for s in loss.streams.values())


def test_config_rejects_a_timeout_shorter_than_the_lookahead() -> None:
    with pytest.raises(ConfigError):
        SyncConfig(timeout_ns=50 * MS, audio_future_ns=100 * MS)
    with pytest.raises(ConfigError):
        SyncConfig(audio_buffer_ns=300 * MS)


def test_blocks_of_256_samples_map_and_window_exactly() -> None:
    take = make_take(60.0, seed=12, block=256, mic_drift_ppm=150.0)
    sync = Synchroniser()
    bundles, fwd = run_virtual(sync, take.messages)
    aud = [f for f in fwd if f.stream == "audio"]
    err = np.array([f.t_host_ns for f in aud]) - take.audio_true([f.msg.first_sample for f in aud])
    assert np.percentile(np.abs(err), 99) < 0.5 * MS
    assert abs(sync.models()["audio"].drift_ppm - 150.0) < 5.0
    full = [b.audio for b in bundles if b.audio is not None and b.audio.missing_samples == 0]
    assert len(full) > 0.7 * len(bundles)
    for w in full[::50]:
        assert np.array_equal(w.samples, audio_value(np.arange(3200) + w.first_sample))


def test_stored_clock_models_map_as_the_live_ones() -> None:
    from sync.clock import ClockModel, audio_sample_time

    take = make_take(20.0, seed=13)
    sync = Synchroniser()
    run_virtual(sync, take.messages)
    stored = {k: ClockModel.from_dict(v) for k, v in sync.clocks().items()}
    assert stored == sync.models()
    idx = np.arange(0, 300_000, 1_000)
    assert np.array_equal(
        audio_sample_time(stored["audio"], idx), sync.models()["audio"].to_host(idx)
    )
    # Offline, the final model maps the whole take's second half within 0.5 ms.
    seqs = np.array(sorted(take.rgb_true))[600:]
    dev_by_seq = {
        m.stamp.seq: m.stamp.t_device_ns for m in take.messages if isinstance(m, VideoFrame)
    }
    mapped = stored["rgb"].to_host(np.array([dev_by_seq[s] for s in seqs]))
    truth = np.array([take.rgb_true[s] for s in seqs])
    assert np.percentile(np.abs(mapped - truth), 99) < 0.5 * MS


def test_arrivals_alone_give_the_drift_and_an_offset_late_by_the_latency_floor() -> None:
    from sync.clock import ClockFitConfig

    take = make_take(120.0, seed=14, host_stamps=False)
    floor = 5 * MS
    sync = Synchroniser(SyncConfig(clock=ClockFitConfig(latency_floor_ns=floor)))
    bundles, _ = run_virtual(sync, take.messages)
    m = sync.models()
    assert m["rgb"].source == "arrival_envelope"
    assert abs(m["rgb"].drift_ppm - take.cam_drift_ppm) < 5.0
    assert abs(m["audio"].drift_ppm - take.mic_drift_ppm) < 5.0
    err = np.array([b.t_host_ns - take.rgb_true[b.rgb.stamp.seq] for b in bundles])[600:]
    # Causal: never early by more than the envelope's quantile; late by at most ~1 ms (the
    # lowest latency seen in a bucket lies a little above the floor).
    assert np.percentile(err, 1) > -0.3 * MS
    assert 0 <= np.median(err) < 1.0 * MS
