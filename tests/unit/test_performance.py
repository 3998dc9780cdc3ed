"""The performance timeline: determinism, layout, looping, the microphone mix, enrollment."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from capture.errors import ConfigError
from fitting.arkit import INDEX, SPEECH_MASK
from sim.audio_mix import MixConfig, active_power, mix_microphone
from sim.performance import PerformanceConfig, build_performance

needs_festival = pytest.mark.skipif(
    shutil.which("festival") is None,
    reason="needs festival: sudo apt-get install festival festvox-kallpc16k festvox-us-slt-hts",
)


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("perf-cache")


@pytest.fixture(scope="module")
def take(cache):
    return build_performance(PerformanceConfig(seed=11, duration_s=25.0, snr_db=25.0), cache)


@needs_festival
def test_same_seed_gives_a_bit_identical_performance(cache, take):
    again = build_performance(PerformanceConfig(seed=11, duration_s=25.0, snr_db=25.0), cache)
    t = np.arange(0.0, 25.0, 1 / 30)
    assert np.array_equal(take.audio, again.audio)
    assert np.array_equal(take.mic_audio, again.mic_audio)
    assert take.phones == again.phones and take.utterances == again.utterances
    assert np.array_equal(take.blendshapes(t), again.blendshapes(t))
    assert np.array_equal(take.head_pose(t), again.head_pose(t))
    other = build_performance(PerformanceConfig(seed=12, duration_s=25.0), cache)
    assert [u.text for u in other.utterances] != [u.text for u in take.utterances]


@needs_festival
def test_phones_tile_the_take_and_audio_lies_inside_the_utterances(take):
    assert take.rate_hz == 16_000 and take.audio.dtype == np.int16
    assert len(take.audio) == 25 * 16_000 and len(take.mic_audio) == len(take.audio)
    starts = np.array([p.start_s for p in take.phones])
    ends = np.array([p.end_s for p in take.phones])
    assert starts[0] == 0.0 and ends[-1] == pytest.approx(25.0)
    assert np.allclose(starts[1:], ends[:-1]) and np.all(ends > starts)
    inside = np.zeros(len(take.audio), bool)
    for u in take.utterances:
        inside[round(u.start_s * 16_000) : round(u.end_s * 16_000)] = True
        spoken = [p for p in take.phones if u.start_s <= p.start_s < u.end_s and p.label != "pau"]
        assert spoken, u.text
    assert len(take.utterances) >= 4 and np.all(take.audio[~inside] == 0)
    gaps = [b.start_s - a.end_s for a, b in zip(take.utterances, take.utterances[1:], strict=False)]
    assert min(gaps) >= 0.3 - 1e-3 and max(gaps) <= 1.2 + 1e-3


@needs_festival
def test_blendshapes_combine_speech_and_behaviour(take):
    t = np.arange(0.0, 25.0, 1 / 30)
    w = take.blendshapes(t)
    assert w.shape == (len(t), 52) and w.dtype == np.float32
    assert w.min() >= 0.0 and w.max() <= 1.0
    assert w[:, INDEX["jawOpen"]].max() > 0.3 and w[:, INDEX["eyeBlinkLeft"]].max() > 0.9
    # between sentences the speech controls rest, while eyes keep living
    gap = max(
        zip(take.utterances, take.utterances[1:], strict=False),
        key=lambda p: p[1].start_s - p[0].end_s,
    )
    mid = np.array([0.5 * (gap[0].end_s + gap[1].start_s)])
    assert take.blendshapes(mid)[0, SPEECH_MASK].max() < 0.05
    pose = take.head_pose(t)
    assert pose.shape == (len(t), 6) and np.degrees(np.linalg.norm(pose[:, :3], axis=1)).max() < 20


@needs_festival
def test_microphone_snr_is_the_configured_one(take):
    noise = take.mic_audio.astype(np.float64) - take.audio
    snr_db = 10 * np.log10(active_power(take.audio) / np.mean(noise**2))
    assert snr_db == pytest.approx(25.0, abs=0.5)


@needs_festival
def test_long_takes_loop_a_bounded_set_of_sentences(cache):
    perf = build_performance(PerformanceConfig(seed=3, duration_s=90.0, max_syntheses=5), cache)
    texts = [u.text for u in perf.utterances]
    assert len(set(texts)) <= 5 < len(texts)
    starts = [u.start_s for u in perf.utterances]
    assert np.all(np.diff(starts) > 0) and perf.utterances[-1].start_s < 90.0


@needs_festival
def test_babble_adds_another_voice_under_the_talker(cache):
    cfg = dict(seed=5, duration_s=12.0, snr_db=40.0)
    quiet = build_performance(PerformanceConfig(**cfg), cache)
    busy = build_performance(PerformanceConfig(**cfg, babble=True, babble_db=-15.0), cache)
    assert np.array_equal(quiet.audio, busy.audio)  # the clean track is the talker alone
    p_quiet = np.mean((quiet.mic_audio.astype(float) - quiet.audio) ** 2)
    p_busy = np.mean((busy.mic_audio.astype(float) - busy.audio) ** 2)
    assert 10 * np.log10(p_busy / p_quiet) > 10.0  # -15 dB babble vs -40 dB noise


def test_mix_is_clip_safe_by_gain_not_by_wrapping():
    t = np.arange(16_000) / 16_000
    loud = (32_000 * np.sin(2 * np.pi * 220 * t)).astype(np.int16)
    mic = mix_microphone(loud, MixConfig(snr_db=0.0, hum_db=None), seed=1)
    assert mic.dtype == np.int16 and np.abs(mic.astype(int)).max() <= 32767
    assert np.corrcoef(mic, loud)[0, 1] > 0.6  # a wrapped int16 would decorrelate


def test_bad_performance_config_is_a_config_error():
    with pytest.raises(ConfigError, match="voice"):
        PerformanceConfig(seed=0, duration_s=10.0, voice="robot")
    with pytest.raises(ConfigError, match="pause_range_s"):
        PerformanceConfig(seed=0, duration_s=10.0, pause_range_s=(2.0, 1.0))


def test_room_reverberates_for_its_rt60_and_keeps_the_direct_sound_first():
    from sim.audio_mix import room_impulse_response

    for rt60 in (0.2, 0.6):
        h = room_impulse_response(rt60, drr_db=6.0, seed=3)
        assert np.argmax(np.abs(h)) == 0  # the direct sound, undelayed, is the loudest
        edc = np.cumsum(h[::-1] ** 2)[::-1]  # Schroeder's backward integral
        edc_db = 10 * np.log10(edc / edc[0])
        t = np.arange(len(h)) / 16000
        fit = (edc_db < -5) & (edc_db > -25)  # T20, extrapolated to 60 dB
        slope = np.polyfit(t[fit], edc_db[fit], 1)[0]
        measured = -60.0 / slope
        print(f"rt60 {rt60} s: measured {measured:.2f} s")
        assert measured == pytest.approx(rt60, rel=0.2)


def test_the_mic_colours_the_spectrum_but_not_the_timing():
    from sim.audio_mix import mic_response

    rng = np.random.default_rng(0)
    x = np.zeros(16000)
    x[8000:8040] = rng.standard_normal(40) * 10000  # a 2.5 ms burst
    y = mic_response(x, seed=4)
    onset = lambda s: int(np.argmax(np.abs(s) > 0.1 * np.abs(s).max()))  # noqa: E731
    assert abs(onset(y) - onset(x)) <= 16  # within 1 ms
    noise = rng.standard_normal(1 << 16)
    spec = np.abs(np.fft.rfft(mic_response(noise, seed=4))) / np.abs(np.fft.rfft(noise))
    f = np.fft.rfftfreq(1 << 16, 1 / 16000)
    band = lambda lo, hi: 20 * np.log10(np.median(spec[(f > lo) & (f < hi)]))  # noqa: E731
    assert band(20, 50) < band(1000, 1500) - 10  # the low cut
    assert band(7800, 7990) < band(1000, 1500) - 3  # the roll-off
