"""The A/V offset estimate: cross-correlation with sub-frame interpolation, the lead taken
off, the EBU R37 budget."""

from __future__ import annotations

import numpy as np

from fitting.av_offset import estimate_av_offset, speech_envelope


def _syllables(t_s: np.ndarray, seed: int = 0) -> np.ndarray:
    """A mouth-opening-like signal: random syllables of 120-250 ms."""
    rng = np.random.default_rng(seed)
    y = np.zeros_like(t_s)
    t = 0.2
    while t < t_s[-1]:
        d = rng.uniform(0.12, 0.25)
        y += rng.uniform(0.3, 1.0) * np.exp(-0.5 * ((t_s - t - d / 2) / (d / 4)) ** 2)
        t += d + rng.uniform(0.0, 0.15)
    return y


def _case(
    late_ms: float, lead_ms: float = 80.0, fps: float = 60.0, seed: int = 0, seconds: float = 8.0
) -> tuple:
    t_video = np.arange(0, seconds, 1 / fps) + 0.0041  # not on the audio grid
    mouth = _syllables(t_video, seed)
    rate = 16_000
    t_audio = np.arange(int(seconds * rate)) / rate
    # the sound follows the mouth by the lead plus the latency (the mouth itself, not its
    # samples: a 30 fps camera sees the same mouth less often)
    t_fine = np.arange(0, seconds, 1e-3) + 0.0041
    env = np.interp(t_audio - (lead_ms + late_ms) / 1000.0, t_fine, _syllables(t_fine, seed),
                    left=0, right=0)  # fmt: skip
    rng = np.random.default_rng(1)
    samples = (3000 * env * rng.normal(size=t_audio.size)).astype(np.int16)
    et, ev = speech_envelope(samples, t_audio * 1e9, rate)
    return t_video * 1e9, mouth, et, ev


def test_a_known_latency_is_found_within_2_ms() -> None:
    for late in (0.0, 12.5, 40.0, -7.0):
        res = estimate_av_offset(*_case(late), expected_lead_ms=80.0)
        assert res.reliable
        assert abs(res.audio_late_ms - late) < 2.0, (late, res)


def test_30_fps_lips_read_as_60_fps_lips() -> None:
    # the demo's takes are 30 fps colour: the lag must not depend on how often the lips
    # were sampled (linear interpolation to the 100 Hz grid, the parabola through the peak)
    for seed in range(4):
        for late in (0.0, 40.0):
            r60 = estimate_av_offset(*_case(late, fps=60.0, seed=seed, seconds=12.0),
                                     expected_lead_ms=80.0)  # fmt: skip
            r30 = estimate_av_offset(*_case(late, fps=30.0, seed=seed, seconds=12.0),
                                     expected_lead_ms=80.0)  # fmt: skip
            assert r30.reliable and r60.reliable
            assert abs(r30.audio_late_ms - late) < 3.0, (seed, late, r30)
            assert abs(r30.raw_lag_ms - r60.raw_lag_ms) < 1.0, (seed, late, r30, r60)


def test_budget_is_5_ms_early_and_15_ms_late() -> None:
    assert estimate_av_offset(*_case(10.0)).within_budget
    assert not estimate_av_offset(*_case(40.0)).within_budget
    assert "late" in (estimate_av_offset(*_case(40.0)).warning() or "")
    early = estimate_av_offset(*_case(-12.0))
    assert not early.within_budget and "early" in (early.warning() or "")


def test_no_speech_is_not_reliable() -> None:
    t_video, mouth, et, _ = _case(0.0)
    res = estimate_av_offset(t_video, mouth, et, np.zeros_like(et))
    assert not res.reliable and res.warning() is not None


def test_avrig_label_subtracts_the_calibrated_lead_by_default():
    import argparse

    from avrig.commands import label
    from fitting.av_offset import SIM_LIP_LEAD_MS

    parser = argparse.ArgumentParser()
    label.add_arguments(parser)
    assert parser.parse_args(["take.mcap"]).av_lead_ms == SIM_LIP_LEAD_MS
