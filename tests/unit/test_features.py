"""Log-mel features: filterbank, frame timing, streaming equals offline, windows, statistics."""

from __future__ import annotations

import numpy as np
import pytest

from inference import features as F


def tone(freq_hz: float, n: int, amp: float = 0.5) -> np.ndarray:
    t = np.arange(n) / F.SAMPLE_RATE_HZ
    return (amp * 32767 * np.sin(2 * np.pi * freq_hz * t)).astype(np.int16)


def test_constants_are_the_papers():
    assert (F.WIN_SAMPLES, F.HOP_SAMPLES, F.N_MELS, F.SAMPLE_RATE_HZ) == (400, 160, 40, 16_000)
    assert F.context_frames("noncausal") == 21 and F.context_frames("causal") == 11
    with pytest.raises(ValueError):
        F.context_frames("future")


def test_filterbank_is_40_ordered_triangles_up_to_nyquist():
    fb = F.mel_filterbank()
    assert fb.shape == (40, 257)
    assert np.all(fb >= 0) and np.all(fb.max(axis=1) <= 1.0)
    assert np.all(fb.max(axis=1) > 0.3)  # every band catches at least one FFT bin
    peaks = fb.argmax(axis=1)
    assert np.all(np.diff(peaks) >= 0) and peaks[-1] > peaks[0]
    # HTK mel: 1000 Hz is 1000 mel (by construction of the 2595/700 constants)
    assert F.hz_to_mel(1000.0) == pytest.approx(1000.0, abs=0.1)
    assert F.mel_to_hz(F.hz_to_mel(3456.0)) == pytest.approx(3456.0)


@pytest.mark.parametrize("freq_hz", [300.0, 1000.0, 4000.0])
def test_a_tone_peaks_in_the_band_whose_centre_is_nearest(freq_hz):
    lm = F.log_mel(tone(freq_hz, 8000))
    centres_hz = F.mel_to_hz(np.linspace(F.hz_to_mel(0), F.hz_to_mel(8000), 42))[1:-1]
    expect = int(np.argmin(np.abs(centres_hz - freq_hz)))
    assert abs(int(np.median(lm.argmax(axis=1))) - expect) <= 1


def test_frame_count_and_centres():
    assert F.n_frames_for(399) == 0 and F.n_frames_for(400) == 1 and F.n_frames_for(16_000) == 98
    assert F.frame_centre_sample(0) == 200 and F.frame_centre_sample(3) == 680
    assert (
        F.frame_at_sample(680) == 3
        and F.frame_at_sample(680 + 79) == 3
        and F.frame_at_sample(680 + 81) == 4
    )
    assert F.log_mel(np.zeros(100, np.int16)).shape == (0, 40)


def test_silence_hits_the_log_floor():
    lm = F.log_mel(np.zeros(4000, np.int16))
    assert np.allclose(lm, np.log(F.LOG_FLOOR))


def test_streaming_gives_identical_frames_for_any_block_sizes():
    rng = np.random.default_rng(3)
    x = (rng.normal(0, 4000, 16_000 * 3)).astype(np.int16)
    offline = F.log_mel(x)
    stream = F.StreamingLogMel()
    parts, i = [], 0
    while i < x.size:
        k = int(rng.integers(1, 1200))
        parts.append(stream.push(x[i : i + k]))
        i += k
    online = np.concatenate(parts)
    assert online.shape == offline.shape
    assert np.array_equal(online, offline)  # bit for bit, not just close
    assert stream.next_frame_index == offline.shape[0]


def test_window_is_centred_on_the_video_frame_and_causal_is_its_past():
    # A 20 ms click at sample 8000: the current frame of a video frame at that sample must
    # be the loudest row of the window, and it sits at row 10 in both contexts.
    x = np.zeros(16_000, np.int16)
    rng = np.random.default_rng(0)
    x[7840:8160] = rng.normal(0, 8000, 320).astype(np.int16)
    lm = F.log_mel(x)
    nc = F.extract_window(lm, 8000, "noncausal")
    c = F.extract_window(lm, 8000, "causal")
    assert nc.shape == (21, 40) and c.shape == (11, 40)
    assert int(nc.sum(axis=1).argmax()) == 10
    assert np.array_equal(c, nc[:11])
    assert F.frame_centre_sample(F.frame_at_sample(8000)) == pytest.approx(8000, abs=80)


@pytest.mark.parametrize("context", ["noncausal", "causal"])
def test_live_windows_equal_offline_windows_once_their_frames_are_in(context):
    rng = np.random.default_rng(4)
    x = rng.normal(0, 3000, 16_000).astype(np.int16)
    offline = F.log_mel(x)
    stream = F.StreamingLogMel(keep_frames=40)
    video_samples = [2000.0 + 533.3 * i for i in range(22)]  # 30 fps, all inside the take
    got, pending = {}, list(video_samples)
    for i in range(0, x.size, 256):
        stream.push(x[i : i + 256])
        while pending:
            w = stream.window(pending[0], context)
            if w is None:
                break  # its future frames are not in yet
            got[pending.pop(0)] = w
    assert len(got) == len(video_samples)
    for s, w in got.items():
        assert np.array_equal(w, F.extract_window(offline, s, context))
    with pytest.raises(ValueError, match="older"):
        stream.window(2000.0, context)  # long gone from the 40 frames kept


def test_window_outside_the_take_raises():
    lm = np.zeros((50, 40), np.float32)
    with pytest.raises(ValueError, match="outside"):
        F.extract_window(lm, 200, "causal")  # needs 10 frames before frame 0
    with pytest.raises(ValueError, match="outside"):
        F.extract_window(lm, F.frame_centre_sample(45), "noncausal")  # 10 after frame 45
    assert F.extract_window(lm, F.frame_centre_sample(49), "causal").shape == (11, 40)


def test_norm_stats_normalise_to_zero_mean_unit_std_and_round_trip():
    rng = np.random.default_rng(1)
    frames = rng.normal(loc=np.linspace(-10, 3, 40), scale=np.linspace(0.5, 4, 40), size=(5000, 40))
    stats = F.NormStats.from_frames(frames)
    z = stats.apply(frames)
    assert np.allclose(z.mean(axis=0), 0, atol=1e-4) and np.allclose(z.std(axis=0), 1, atol=1e-3)
    again = F.NormStats.from_json(stats.to_json())
    assert again == stats
    with pytest.raises(ValueError):
        F.NormStats(mean=(0.0,) * 40, std=(0.0,) * 40)
