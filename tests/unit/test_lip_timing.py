"""Speech the way people do it, measured from what the sim renders (weights and audio):
/p b/ releases at the audio burst, a lead that varies with the phone, per-subject and
per-utterance articulation, and expressions and mouth actions the audio does not reveal."""

from __future__ import annotations

import dataclasses
import itertools
import shutil

import numpy as np
import pytest

from fitting.arkit import INDEX
from sim.config import load_sim_config
from sim.performance import PerformanceConfig, build_performance
from sim.visemes import Delivery, lips_closed, speech_controls

needs_festival = pytest.mark.skipif(
    shutil.which("festival") is None,
    reason="needs festival: sudo apt-get install festival festvox-kallpc16k festvox-us-slt-hts",
)


@pytest.fixture(scope="module")
def perf(tmp_path_factory):
    cfg = load_sim_config(None, seed=5, duration_s=40.0)
    return build_performance(PerformanceConfig.from_sim(cfg))


def _high_band_db(x: np.ndarray, t_s: float, before: bool, rate: int = 16_000) -> float:
    from scipy.signal import butter, sosfiltfilt

    i = round(t_s * rate)
    seg = x[max(0, i - 800) : i + 800].astype(np.float64)
    y = sosfiltfilt(butter(4, 2500, "highpass", fs=rate, output="sos"), seg)
    k = min(800, i)
    part = y[k - 48 : k] if before else y[k : k + 48]  # 3 ms either side
    return 10 * np.log10(np.mean(part**2) + 1.0)


@needs_festival
def test_bilabial_release_is_at_the_audio_burst(perf):
    releases = perf.bilabial_release_s()
    labels = [p.label for p in perf.phones]
    opening = sum(1 for a, b in itertools.pairwise(labels) if a in ("p", "b") and b not in
                  ("p", "b", "m", "em", "pau"))  # fmt: skip
    assert len(releases) >= 15 and len(releases) >= 0.8 * opening
    errors_ms, rises_db = [], []
    for r in releases:
        t = r + np.arange(-0.03, 0.03, 0.0001)
        closed = lips_closed(perf.blendshapes(t))
        opens = np.nonzero(closed[:-1] & ~closed[1:])[0]
        assert len(opens), f"lips never part near the release at {r:.3f} s"
        errors_ms.append(1000 * (t[opens[np.argmin(np.abs(t[opens] - r))]] + 0.00005 - r))
        rises_db.append(_high_band_db(perf.audio, r, False) - _high_band_db(perf.audio, r, True))
    errors_ms, rises_db = np.abs(errors_ms), np.array(rises_db)
    print(f"{len(releases)} releases: lip opening - burst max {errors_ms.max():.2f} ms; "
          f"audio rises {np.median(rises_db):.1f} dB (median) at the release")  # fmt: skip
    assert errors_ms.max() <= 2.0
    # the instants are acoustic onsets: high-band energy jumps across them
    assert np.mean(rises_db > 6.0) >= 0.9


@needs_festival
def test_sealed_lips_let_out_no_formants(perf):
    # while the lips are sealed before a release, the mouth radiates nothing above 1 kHz (a
    # voiced /b/'s voice bar is under 500 Hz): the sound returns when they part. The diphone
    # synthesiser's own /b/ sounded their vowels up to 40 ms before the steepest rise the
    # release is pinned to; the sim now seals them (sim.speech.seal_bilabials).
    from scipy.signal import butter, sosfiltfilt

    x = sosfiltfilt(butter(4, 1000.0, "highpass", fs=16_000, output="sos"),
                    perf.audio.astype(np.float64))  # fmt: skip
    gains = []
    for r in perf.bilabial_release_s():
        i = round(r * 16_000)
        before, after = x[i - 400 : i - 16], x[i : i + 400]  # 24 ms sealed (to 1 ms before)
        gains.append(10 * np.log10((np.mean(after**2) + 1.0) / (np.mean(before**2) + 1.0)))
    gains = np.array(gains)
    print(f"{len(gains)} releases: high band {np.median(gains):.1f} dB (median) louder after")
    assert np.all(gains > 15.0), np.round(gains, 1)


def _vowel_lags(perf) -> list[float]:
    """How far each long open vowel's jaw plateau is ahead of the vowel's sound (ms)."""
    lags = []
    for p in perf.phones:
        if p.label in ("aa", "ae", "ao") and p.end_s - p.start_s >= 0.12:
            t = np.linspace(p.start_s - 0.1, p.end_s + 0.1, 400)
            jaw = perf.blendshapes(t)[:, INDEX["jawOpen"]]
            plateau = t[jaw >= jaw.max() - 0.01]
            lags.append(1000 * (0.5 * (p.start_s + p.end_s) - 0.5 * (plateau[0] + plateau[-1])))
    return lags


@needs_festival
def test_lead_is_long_at_onsets_and_near_zero_on_steady_vowels(perf):
    phones = perf.phones
    onset_leads = []
    for k, p in enumerate(phones[1:], 1):
        prev = phones[k - 1]
        if prev.label == "pau" and prev.end_s - prev.start_s > 0.3 and p.label != "pau":
            t = p.start_s + np.arange(-0.3, 0.0, 0.001)
            w = perf.blendshapes(t)
            moved = np.abs(w[:, INDEX["jawOpen"]] - w[0, INDEX["jawOpen"]]) > 0.03
            moved |= np.abs(w[:, INDEX["mouthClose"]] - w[0, INDEX["mouthClose"]]) > 0.03
            if moved.any():
                onset_leads.append(-1000 * t[np.argmax(moved)] + 1000 * p.start_s)
    vowel_lags = _vowel_lags(perf)
    print(
        f"onset leads {np.median(onset_leads):.0f} ms (median of {len(onset_leads)}); "
        f"steady vowels {np.median(vowel_lags):.0f} ms (median of {len(vowel_lags)})"
    )
    assert len(onset_leads) >= 5 and len(vowel_lags) >= 5
    assert 50 <= np.median(onset_leads) <= 200
    # a vowel's own shape is in step with its sound; what is left is its neighbours' anticipation,
    # half of what one constant shift by the same mean lead gives on the same phones
    constant = dataclasses.replace(
        perf, delivery=Delivery.constant(len(phones), perf.config.lead_ms)
    )
    const_lags = _vowel_lags(constant)
    print(f"steady vowels with one constant lead: {np.median(const_lags):.0f} ms")
    assert abs(np.median(vowel_lags)) <= 0.6 * np.median(const_lags)
    lead = perf.delivery.lead_s[[p.label != "pau" for p in phones]]
    assert abs(1000 * lead.mean() - perf.config.lead_ms) < 2.0 and lead.std() > 0.02


def test_subjects_articulate_with_their_own_jaw_range():
    phones = [(0.0, 0.3, "pau"), (0.3, 0.4, "b"), (0.4, 0.7, "aa"), (0.7, 0.8, "d"),
              (0.8, 1.1, "ae"), (1.1, 1.5, "pau")]  # fmt: skip
    t = np.linspace(0, 1.5, 600)
    base = speech_controls(phones, t)[:, INDEX["jawOpen"]].max()
    ranges = []
    for subject in range(40):
        pc = PerformanceConfig.from_sim(load_sim_config(None, **{"subject.seed": subject}))
        w = speech_controls(phones, t, style=pc.style)
        ranges.append(w[:, INDEX["jawOpen"]].max() / base)
        left, right = w[:, INDEX["mouthLowerDownLeft"]], w[:, INDEX["mouthLowerDownRight"]]
        if abs(pc.style.asymmetry) > 0.1:
            assert np.sign(left.max() - right.max()) == np.sign(pc.style.asymmetry)
    print(f"jaw range over 40 subjects: {min(ranges):.2f}x .. {max(ranges):.2f}x")
    assert min(ranges) < 0.6 and max(ranges) > 1.3 and 0.3 < min(ranges)


def test_utterance_gains_scale_each_utterance():
    phones = [(0.0, 0.3, "pau"), (0.3, 0.6, "aa"), (0.6, 1.2, "pau"), (1.2, 1.5, "aa"),
              (1.5, 2.0, "pau")]  # fmt: skip
    d = Delivery(np.zeros(5), np.array([1, 1.3, 1, 0.7, 1.0]), np.ones(5), np.full(5, np.nan))
    w = speech_controls(phones, np.array([0.45, 1.35]), delivery=d)
    ratio = w[0, INDEX["jawOpen"]] / w[1, INDEX["jawOpen"]]
    assert ratio == pytest.approx(1.3 / 0.7, rel=0.05)


@needs_festival
def test_expressions_and_mouth_actions_are_not_in_the_audio():
    cfg = load_sim_config(
        None, seed=4, duration_s=25.0, **{"behaviour.mouth_actions_per_min": 20.0}
    )
    plain = build_performance(
        PerformanceConfig.from_sim(cfg.replace(**{"behaviour.emotion_p": 0.0}))
    )
    felt = build_performance(
        PerformanceConfig.from_sim(cfg.replace(**{"behaviour.emotion_p": 1.0}))
    )
    assert np.array_equal(plain.audio, felt.audio)
    emotions = [e for e in felt.layer.events if e.kind not in ("lip_press", "lip_bite", "pout",
                "smile", "jaw_drop", "swallow")]  # fmt: skip
    assert len(emotions) == len(felt.utterances)
    t = np.array([0.5 * (u.start_s + u.end_s) for u in felt.utterances])
    moved = np.abs(felt.blendshapes(t) - plain.blendshapes(t)).max(axis=1)
    assert np.all(moved > 0.1)
    actions = [e for e in felt.layer.events if e not in emotions]
    assert actions, "no silent mouth action in 25 s"
    for e in actions:
        mid = 0.5 * (e.start_s + e.end_s)
        quiet = felt.audio[round(e.start_s * 16000) : round(e.end_s * 16000)]
        assert np.all(quiet == 0), "a mouth action overlaps speech"
        delta = np.abs(felt.blendshapes([mid]) - felt.blendshapes([e.start_s - 0.05]))
        assert delta.max() > 0.2, e
