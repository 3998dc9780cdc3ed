"""Festival speech: format, phone timing against the audio, the disk cache, missing backend."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from capture.errors import MissingBackend
from sim import corpus, speech

pytestmark = pytest.mark.skipif(
    shutil.which("festival") is None,
    reason="needs festival: sudo apt-get install festival festvox-kallpc16k festvox-us-slt-hts",
)

TEXTS = list(corpus.sentences()[:4])


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("speech-cache")


needs_espeak = pytest.mark.skipif(
    shutil.which("espeak-ng") is None, reason="needs espeak-ng: sudo apt-get install espeak-ng"
)
ESPEAK_VOICES = ["espeak:en-us+f3", "espeak:en-gb-x-rp+m3"]


@pytest.fixture(
    scope="module",
    params=["kal", "ked", "slt", *(pytest.param(v, marks=needs_espeak) for v in ESPEAK_VOICES)],
)
def utterances(request: pytest.FixtureRequest, cache: Path) -> list[speech.Utterance]:
    return speech.synthesize_many(TEXTS, request.param, cache_dir=cache)


def test_audio_is_16khz_mono_int16_of_sentence_length(utterances):
    for u in utterances:
        assert u.rate_hz == 16_000 and u.samples.dtype == np.int16 and u.samples.ndim == 1
        # A sentence of 7-10 words lasts 1.5-5 s in either voice.
        assert 1.5 < u.duration_s < 5.0, (u.text, u.duration_s)
    if utterances[0].voice == "slt":
        assert utterances[0].source_rate_hz != 16_000  # it was resampled, not relabelled


def test_phones_increase_and_tile_the_audio(utterances):
    for u in utterances:
        starts = np.array([p.start_s for p in u.phones])
        ends = np.array([p.end_s for p in u.phones])
        assert starts[0] == 0.0 and ends[-1] == pytest.approx(u.duration_s, abs=1e-9)
        assert np.all(ends > starts) and np.array_equal(starts[1:], ends[:-1])
        assert u.phones[0].label == u.phones[-1].label == "pau"
        assert len(u.phones) >= 15


def _energy(x: np.ndarray, p: speech.Phone, rate_hz: int) -> float:
    return float(np.sum(x[int(p.start_s * rate_hz) : int(p.end_s * rate_hz)] ** 2))


def test_speech_energy_lies_inside_the_spoken_phones(utterances):
    for u in utterances:
        x = u.samples.astype(np.float64)
        edges = _energy(x, u.phones[0], u.rate_hz) + _energy(x, u.phones[-1], u.rate_hz)
        assert edges / np.sum(x**2) < 1e-3, u.text
        # and the audio is real speech, not silence: a speaking level above -40 dBFS
        assert np.sqrt(np.mean(x**2)) > 32768 * 10 ** (-40 / 20)


def test_cache_hit_is_identical_and_runs_no_festival(cache, monkeypatch):
    text = "Bob put five brown pebbles in a paper bag."
    t0 = time.perf_counter()
    first = speech.synthesize(text, "kal", cache_dir=cache)
    t_miss = time.perf_counter() - t0
    monkeypatch.setenv("PATH", "")  # festival cannot run now
    t0 = time.perf_counter()
    again = speech.synthesize(text, "kal", cache_dir=cache)
    t_hit = time.perf_counter() - t0
    print(f"festival miss {t_miss * 1e3:.0f} ms, cache hit {t_hit * 1e3:.1f} ms")
    assert again.from_cache and not first.from_cache
    assert np.array_equal(first.samples, again.samples) and first.phones == again.phones
    assert t_hit < 0.05 < t_miss


def test_cache_key_separates_text_voice_and_version():
    keys = {
        speech.cache_key("a b", "kal", "2.5"),
        speech.cache_key("a b", "slt", "2.5"),
        speech.cache_key("a b", "kal", "2.6"),
        speech.cache_key("a  b", "kal", "2.5"),
    }
    assert len(keys) == 4


def test_quotes_in_text_reach_festival_intact(cache):
    u = speech.synthesize('He said "pop" and "bop".', "kal", cache_dir=cache)
    labels = [p.label for p in u.phones]
    assert labels.count("p") >= 2 and "b" in labels


def test_missing_festival_names_the_install_command(tmp_path, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path))
    speech.festival_version.cache_clear()
    try:
        with pytest.raises(MissingBackend, match="apt-get install festival"):
            speech.synthesize("Mop the floor.", "kal", cache_dir=tmp_path)
    finally:
        speech.festival_version.cache_clear()


def test_corpus_is_rich_in_labials_and_splits_deterministically():
    sentences = corpus.sentences()
    assert len(sentences) >= 100 and len(set(sentences)) == len(sentences)
    labial = sum(any(c in s.lower() for c in "pbmfv") for s in sentences)
    assert labial == len(sentences)
    a, b = corpus.split(7), corpus.split(7)
    assert a == b and corpus.split(8) != a
    parts = set(a.train) | set(a.val) | set(a.test)
    assert len(parts) == len(sentences) and not set(a.train) & set(a.test)


def test_phones_sit_on_their_sounds(utterances):
    """Phone timing against the audio itself: fricatives /s sh z/ carry most of their
    energy above 4 kHz, vowels below; a pause inside the sentence is quiet."""
    from scipy.signal import butter, sosfiltfilt

    u_all = utterances
    hf_ratio = {"fric": [], "vowel": []}
    for u in u_all:
        x = u.samples.astype(np.float64)
        hi = sosfiltfilt(butter(4, 4000, "highpass", fs=u.rate_hz, output="sos"), x)
        for p in u.phones:
            kind = "fric" if p.label in ("s", "sh", "z") else "vowel" if p.label in (
                "aa", "ae", "ah", "ao", "eh", "iy", "ih", "ow", "uw") else None  # fmt: skip
            if kind is None or p.end_s - p.start_s < 0.04:
                continue
            a, b = int(p.start_s * u.rate_hz), int(p.end_s * u.rate_hz)
            hf_ratio[kind].append(np.sum(hi[a:b] ** 2) / (np.sum(x[a:b] ** 2) + 1.0))
    fric, vowel = np.median(hf_ratio["fric"]), np.median(hf_ratio["vowel"])
    print(f"{u_all[0].voice}: high-band share fricatives {fric:.2f}, vowels {vowel:.3f}")
    assert len(hf_ratio["fric"]) >= 5 and fric > 10 * vowel


def test_every_espeak_language_and_variant_is_a_voice():
    if shutil.which("espeak-ng") is None:
        pytest.skip("needs espeak-ng")
    voices = speech.espeak_voices()
    assert "espeak:en-us" in voices and "espeak:en-us+f3" in voices and len(voices) > 100
    assert speech.radio_phone("tS") == "ch" and speech.radio_phone("_:") == "pau"
    assert speech.radio_phone("aI@") == "ay"


def test_shifted_voice_keeps_its_timing_and_changes_pitch(utterances, cache):
    import parselmouth
    from parselmouth.praat import call

    u = utterances[0]
    shift = speech.VoiceShift(pitch_st=3.0, formant_ratio=1.08, tempo=1.12)
    v = speech.shift_voice(u, shift, cache)
    assert v.duration_s == pytest.approx(u.duration_s / shift.tempo, abs=0.01)
    ends_u = np.array([p.end_s for p in u.phones]) / shift.tempo
    assert np.allclose([p.end_s for p in v.phones][:-1], ends_u[:-1], atol=1e-6)

    def median_f0(x: np.ndarray) -> float:
        snd = parselmouth.Sound(x.astype(np.float64) / 32768, 16000.0)
        return call(call(snd, "To Pitch", 0.0, 75.0, 600.0), "Get quantile", 0, 0, 0.5, "Hertz")

    f0_v = median_f0(v.samples)
    ratio = f0_v / median_f0(u.samples)
    print(f"{u.voice}: pitch ratio {ratio:.3f} for +3 st (expected {2**0.25:.3f})")
    assert ratio == pytest.approx(2 ** (3 / 12), rel=0.04)
    # the bursts survive the shift, each in its own stop: PSOLA rebuilds the signal from
    # pitch-synchronous windows, so a transient moves by a period or more and the detector may
    # take another rise of the same release (measured 0.1-18 ms, one 65 ms, from run to run);
    # the median within the detector's 25 ms reach past the stop. (The sim pins each release
    # to the burst it finds in the shifted audio it plays, so nothing rests on the displacement.)
    b_u = speech.bilabial_bursts_s(u.samples, u.phones) / shift.tempo
    b_v = speech.bilabial_bursts_s(v.samples, v.phones)
    assert np.sum(~np.isnan(b_v)) >= np.sum(~np.isnan(b_u)) - 1
    both = ~np.isnan(b_u) & ~np.isnan(b_v)
    if both.sum() >= 3:
        moved = np.abs(b_v[both] - b_u[both])
        print(f"{u.voice}: bursts moved {np.round(moved * 1e3, 1)} ms (period {1e3 / f0_v:.1f} ms)")
        assert np.median(moved) < 0.025
