"""Visemes on real Festival phones: closure on /p b m/, lip tuck on /f v/, rest, lead."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from capture.errors import ConfigError
from fitting.arkit import INDEX, SPEECH_MASK
from sim import corpus, speech
from sim.visemes import (
    LIPS_CLOSED_GAP,
    PHONE_TO_VISEME,
    SpeechStyle,
    lip_aperture,
    lips_closed,
    speech_controls,
)

needs_festival = pytest.mark.skipif(
    shutil.which("festival") is None,
    reason="needs festival: sudo apt-get install festival festvox-kallpc16k festvox-us-slt-hts",
)
LEAD_MS = 80.0


needs_espeak = pytest.mark.skipif(
    shutil.which("espeak-ng") is None, reason="needs espeak-ng: sudo apt-get install espeak-ng"
)


@pytest.fixture(
    scope="module",
    params=["kal", "ked", "slt", pytest.param("espeak:en-us+m3", marks=needs_espeak)],
)
def utterances(request, tmp_path_factory) -> list[speech.Utterance]:
    cache: Path = tmp_path_factory.mktemp(f"visemes-{request.param}")
    return speech.synthesize_many(list(corpus.sentences()[:10]), request.param, cache_dir=cache)


def _centres_minus_lead(phones, labels) -> tuple[list, np.ndarray]:
    picked = [p for p in phones if p.label in labels]
    t = np.array([0.5 * (p.start_s + p.end_s) - LEAD_MS / 1000 for p in picked])
    return picked, t


@needs_festival
def test_lips_close_on_every_bilabial(utterances):
    closed = []
    for u in utterances:
        _, t = _centres_minus_lead(u.phones, {"p", "b", "m"})
        closed.extend(lips_closed(speech_controls(u.phones, t, LEAD_MS)))
    rate = float(np.mean(closed))
    print(f"lips closed at {rate:.1%} of {len(closed)} bilabials")
    assert len(closed) >= 50 and rate >= 0.95


@needs_festival
def test_labiodentals_tuck_the_lower_lip(utterances):
    roll, up, other_roll = [], [], []
    for u in utterances:
        _, t = _centres_minus_lead(u.phones, {"f", "v"})
        w = speech_controls(u.phones, t, LEAD_MS)
        roll.extend(w[:, INDEX["mouthRollLower"]])
        up.extend(w[:, [INDEX["mouthUpperUpLeft"], INDEX["mouthUpperUpRight"]]].mean(axis=1))
        _, t_vowels = _centres_minus_lead(u.phones, {"aa", "ae", "iy", "ah", "eh", "ih"})
        other_roll.extend(speech_controls(u.phones, t_vowels, LEAD_MS)[:, INDEX["mouthRollLower"]])
    assert len(roll) >= 15
    assert np.min(roll) > 0.3 and np.min(up) > 0.15
    assert np.mean(other_roll) < 0.5 * np.mean(roll)


@needs_festival
def test_mouth_opening_leads_the_audio_envelope(utterances):
    """Pooled over sentences, the envelope best matches the aperture shifted by the lead.

    At lead 0 the best match is within 30 ms of 0: a voice's labelling convention moves it
    (Festival's kal puts a vowel-to-fricative boundary 22 ms before the sound changes,
    espeak-ng's events sit on it: measured -0.5 ms), and each lead moves it by the lead."""
    peaks = {}
    for lead_ms in (0.0, LEAD_MS, 150.0):
        hop_s = 0.005
        lags = np.arange(-60, 61)  # +-300 ms in 5 ms steps
        cc = np.zeros(len(lags))
        for u in utterances:
            x = u.samples.astype(np.float64)
            hop = round(hop_s * u.rate_hz)
            n = len(x) // hop
            env = np.log(np.sqrt(np.mean(x[: n * hop].reshape(n, hop) ** 2, axis=1)) + 100.0)
            ap = lip_aperture(speech_controls(u.phones, (np.arange(n) + 0.5) * hop_s, lead_ms))
            a, e = (ap - ap.mean()) / ap.std(), (env - env.mean()) / env.std()
            # cc[k]: aperture at t against the envelope at t + k*hop (envelope later).
            cc += [
                np.mean(a[max(0, -k) : n - max(0, k)] * e[max(0, k) : n - max(0, -k)]) for k in lags
            ]
        peak_ms = lags[int(np.argmax(cc))] * hop_s * 1000
        print(f"lead {lead_ms:.0f} ms: envelope lags the mouth by {peak_ms:.0f} ms")
        peaks[lead_ms] = peak_ms
    assert abs(peaks[0.0]) <= 30.0
    for lead_ms in (LEAD_MS, 150.0):
        assert abs(peaks[lead_ms] - peaks[0.0] - lead_ms) <= 20.0


def test_silence_relaxes_to_neutral_mid_pause():
    phones = [(0.0, 0.5, "pau"), (0.5, 0.6, "b"), (0.6, 0.8, "aa"), (0.8, 2.0, "pau")]
    w = speech_controls(phones, np.array([0.1, 1.4]), LEAD_MS)
    assert np.max(w) < 0.02
    assert (
        speech_controls(phones, np.array([0.7 - LEAD_MS / 1000]), LEAD_MS)[0, INDEX["jawOpen"]]
        > 0.4
    )


def test_rounded_vowels_pucker_and_open_vowels_open_the_jaw():
    phones = [(0.0, 0.3, "pau"), (0.3, 0.38, "t"), (0.38, 0.6, "uw"), (0.6, 0.68, "k"),
              (0.68, 0.9, "aa"), (0.9, 0.98, "s"), (0.98, 1.2, "iy"), (1.2, 1.8, "pau")]  # fmt: skip
    t = np.array([0.49, 0.79, 1.09]) - LEAD_MS / 1000
    uw, aa, iy = speech_controls(phones, t, LEAD_MS)
    assert uw[INDEX["mouthPucker"]] > 0.4 and uw[INDEX["mouthFunnel"]] > 0.2
    assert aa[INDEX["jawOpen"]] > 0.4 and aa[INDEX["jawOpen"]] > 2 * uw[INDEX["jawOpen"]]
    assert iy[INDEX["mouthStretchLeft"]] > 0.2 and iy[INDEX["mouthPucker"]] < 0.15


def test_output_is_float32_in_unit_range_and_speech_only():
    phones = [(0.0, 0.2, "pau"), (0.2, 0.3, "m"), (0.3, 0.5, "ow"), (0.5, 0.6, "th"),
              (0.6, 0.8, "ay"), (0.8, 0.9, "zz-unknown"), (0.9, 1.2, "pau")]  # fmt: skip
    style = SpeechStyle(gain=2.0, jaw_gain=2.0, smile_bias=0.5, asymmetry=1.0)
    w = speech_controls(phones, np.linspace(-1, 3, 500), LEAD_MS, style)
    assert w.shape == (500, 52) and w.dtype == np.float32
    assert w.min() >= 0.0 and w.max() <= 1.0
    assert np.all(w[:, ~SPEECH_MASK] == 0.0) and w[:, SPEECH_MASK].max() > 0.5


def test_lips_closed_rule_is_the_documented_gap():
    w = np.zeros((3, 52))
    w[:, INDEX["jawOpen"]] = 0.4
    w[:, INDEX["mouthClose"]] = [0.4, 0.4 - LIPS_CLOSED_GAP + 1e-6, 0.3]
    assert lips_closed(w).tolist() == [True, True, False]


def test_every_festival_phone_has_a_viseme():
    festival_us = ("aa ae ah ao aw ax axr ay b ch d dh dx eh el em en er ey f g hh ih iy jh k "
                   "l m n nx ng ow oy p pau r s sh t th uh uw v w y z zh").split()  # fmt: skip
    assert all(p in PHONE_TO_VISEME for p in festival_us)


def test_style_out_of_range_is_a_config_error():
    with pytest.raises(ConfigError, match="asymmetry"):
        SpeechStyle(asymmetry=1.5)
