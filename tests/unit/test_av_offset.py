"""The A/V offset from bilabial releases, on signals built here (independent of the sim):
speech-like audio with stop bursts after closure silences, nasals without, vowels after
pauses; a lip gap with closures whose releases fall at random sub-frame instants, sampled at
30 and 60 fps. The true offset is known; no lip-lead constant exists to subtract."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from fitting.av_offset import (
    AvOffset,
    AvOffsetConfig,
    burst_onsets,
    estimate_av_offset,
    lip_releases,
    pair_offset,
)

RATE = 16_000
CLOSED = AvOffsetConfig().closed_gap


def _rc(x: np.ndarray) -> np.ndarray:
    return 0.5 - 0.5 * np.cos(np.pi * np.clip(x, 0.0, 1.0))


@dataclass
class Take:
    frame_t_ns: np.ndarray
    gap: np.ndarray
    samples: np.ndarray
    sample_t_ns: np.ndarray
    releases_s: list[float]  # true instants the lips cross open at a /p b/ (host s)
    bursts_s: list[float]  # true burst onsets in the audio (host s): p, b, t, k
    nasal_releases_s: list[float]
    vowel_onsets_s: list[float]  # onsets after a pause (not sharp)


def _take(
    late_ms: float, fps: float, seconds: float = 10.0, seed: int = 0, lead_ms: float = 90.0,
    release_jitter_ms: float = 0.7,
) -> Take:  # fmt: skip
    """A take: syllables /pa ta ma ka ba/ in random order with pauses; audio recorded
    ``late_ms`` late. The lips lead the vowels by ``lead_ms`` (which the check must not need),
    but a bilabial's burst is heard at its release."""
    rng = np.random.default_rng(seed)
    fine_t = np.arange(0.0, seconds, 1e-4)  # the lips' true gap on a 0.1 ms grid
    gap = np.zeros_like(fine_t)
    n = int(seconds * RATE)
    audio = rng.normal(0.0, 30.0, n)  # room noise, about 40 dB under the vowels
    audio_t = np.arange(n) / RATE + 0.0123  # host s of each sample's sound (before latency)
    rel, bursts, nasal, vowels = [], [], [], []
    t = 0.4
    while t < seconds - 1.0:
        kind = rng.choice(["p", "b", "t", "k", "m", "pause"], p=[0.25, 0.2, 0.15, 0.1, 0.15, 0.15])
        jaw = rng.uniform(0.12, 0.5)
        vowel_s = rng.uniform(0.12, 0.22)
        ramp = rng.uniform(0.02, 0.05)
        if kind in ("p", "b", "m"):
            close_s = rng.uniform(0.06, 0.11)
            c0 = t + close_s  # the lips start to part
            gap[(fine_t >= t) & (fine_t < c0)] = 0.0
            k = fine_t >= c0
            gap[k] = jaw * _rc((fine_t[k] - c0) / ramp)
            cross = c0 + ramp * np.arccos(1.0 - 2.0 * CLOSED / jaw) / np.pi  # gap crosses 0.02
            if kind == "m":
                nasal.append(cross)
                voiced_from = cross  # the murmur goes on through the closure, low only
            else:
                rel.append(cross)
                bursts.append(cross + rng.normal(0.0, release_jitter_ms / 1000.0))
                voiced_from = bursts[-1]
        elif kind in ("t", "k"):
            close_s = rng.uniform(0.05, 0.09)
            c0 = t + close_s
            k = fine_t >= t
            gap[k] = np.maximum(0.1, jaw * 0.6)  # the tongue closes, the lips stay apart
            bursts.append(c0)
            voiced_from = c0
        else:  # a pause, lips at rest closed, then a vowel; the lips open before the sound
            close_s = rng.uniform(0.3, 0.5)
            v0 = t + close_s
            gap[(fine_t >= t) & (fine_t < v0 - lead_ms / 1000.0)] = 0.0
            k = fine_t >= v0 - lead_ms / 1000.0
            gap[k] = jaw * _rc((fine_t[k] - v0 + lead_ms / 1000.0) / 0.06)
            vowels.append(v0)
            voiced_from = v0
        # audio of this syllable
        if kind in ("p", "b", "t", "k"):
            b0 = voiced_from
            i0 = round((b0 - audio_t[0]) * RATE)
            m = int(0.012 * RATE)
            burst = rng.normal(0.0, 3000.0, m) * np.exp(-np.arange(m) / (0.004 * RATE))
            audio[i0 : i0 + m] += burst
            v_start = b0 + 0.01
        elif kind == "m":
            i0, i1 = int((t - audio_t[0]) * RATE), int((cross - audio_t[0]) * RATE)
            tt = np.arange(i1 - i0) / RATE
            audio[i0:i1] += 2500.0 * np.sin(2 * np.pi * 120.0 * tt)  # the murmur, 4 dB under
            v_start = cross  # the mouth's sound, high frequencies and all, when the lips part
        else:
            v_start = voiced_from
        i0 = round((v_start - audio_t[0]) * RATE)
        i1 = i0 + int(vowel_s * RATE)
        tt = np.arange(i1 - i0) / RATE
        env = np.minimum(1.0, tt / 0.025) * np.minimum(1.0, (tt[-1] - tt) / 0.03)  # soft onset
        f0 = rng.uniform(100.0, 220.0)
        # a glottal source falls 12 dB per octave
        vowel = sum(np.sin(2 * np.pi * f0 * h * tt) / h**2 for h in range(1, 40) if f0 * h < 7000)
        audio[i0:i1] += 4000.0 * env * vowel
        # lips close towards the next syllable at its start
        t = v_start + vowel_s + rng.uniform(0.0, 0.05)
        k = (fine_t >= t - 0.04) & (fine_t < t)
        gap[k] = gap[k] * (1.0 - _rc((fine_t[k] - t + 0.04) / 0.04))
    phase = rng.uniform(0.0, 1.0 / fps)
    frame_t = np.arange(phase, seconds, 1.0 / fps)
    g = np.interp(frame_t, fine_t, gap) + rng.normal(0.0, 0.003, frame_t.size)
    samples = np.clip(audio, -32768, 32767).astype(np.int16)
    # the sound is recorded late: sample k carries what happened at audio_t[k] - late
    sample_t_ns = (audio_t + late_ms / 1000.0) * 1e9
    shift = lambda xs: [x + late_ms / 1000.0 for x in xs]  # noqa: E731
    return Take(frame_t * 1e9, g, samples, sample_t_ns, rel, shift(bursts), nasal, shift(vowels))


def test_every_burst_is_found_within_a_millisecond() -> None:
    cfg = AvOffsetConfig()
    for seed in range(3):
        tk = _take(0.0, 60.0, seed=seed)
        on = tk.sample_t_ns[burst_onsets(tk.samples, RATE, cfg)] / 1e9
        for b in tk.bursts_s:  # every stop burst (p b t k), within 1 ms
            assert np.min(np.abs(on - b)) < 1e-3, (seed, b)
        # a vowel rising out of a pause is not a burst at its onset
        for v in tk.vowel_onsets_s:
            assert np.min(np.abs(on - v)) > 5e-3, (seed, v)
        # anything else found is a nasal's release (the mouth's high frequencies start as the
        # lips part; its murmur is low only) or one loud glottal pulse early in a vowel out of
        # a pause (its lips opened long before: the pairing leaves it out)
        soft = np.array(tk.nasal_releases_s + tk.vowel_onsets_s)
        for o in on:
            d = o - soft
            assert np.min(np.abs(o - np.array(tk.bursts_s))) < 1e-3 or np.any(
                (d > -3e-3) & (d < 0.025)
            )


@pytest.mark.parametrize("fps", [30.0, 60.0])
def test_every_release_lies_between_its_two_frames(fps: float) -> None:
    cfg = AvOffsetConfig()
    # (the labels' noise, 0.003 here, can move a crossing by a frame: all within one frame,
    # nearly all exactly)
    exact, total = 0, 0
    for seed in range(3):
        tk = _take(0.0, fps, seed=seed)
        rel = lip_releases(tk.frame_t_ns, tk.gap, cfg)
        f = 1e9 / fps
        for r in np.array(tk.releases_s + tk.nasal_releases_s) * 1e9:
            opened = tk.frame_t_ns[(tk.frame_t_ns < r - f) & (tk.gap > CLOSED)]
            if not len(opened) or r - opened.max() > cfg.max_closed_ms * 1e6 + 2 * f:
                continue  # closed longer than any stop's closure: lips at rest (not wanted)
            assert np.any((rel.after_ns - f <= r) & (r <= rel.by_ns + f)), r
            exact += int(np.any((rel.after_ns <= r) & (r <= rel.by_ns)))
            total += 1
        assert np.all(rel.by_ns - rel.after_ns < 1.6 * f)  # one frame apart
    assert exact >= 0.9 * total, (exact, total)


@pytest.mark.parametrize("fps", [30.0, 60.0])
def test_injected_latency_read_within_3_ms_at_any_lip_lead(fps: float) -> None:
    # the sim's bound is 5 ms; here, with no labeller between, 3 ms (about 1.5 std of the
    # estimate for 15 pairs at 30 fps). The lips' lead over the vowels changes from 30 to
    # 150 ms: the reading must not move with it. A take whose pooled frames cannot place
    # the release within 5 ms says so instead (at 30 fps, one take of three here).
    reliable = 0
    for late in (0.0, 20.0, 40.0, 80.0, -8.0):
        for seed, lead in ((1, 30.0), (2, 90.0), (4, 150.0)):
            tk = _take(late, fps, seed=seed, lead_ms=lead)
            res = estimate_av_offset(tk.frame_t_ns, tk.gap, tk.samples, tk.sample_t_ns, RATE)
            assert res.n_pairs >= 0.8 * len(tk.releases_s), res.summary()
            if not res.reliable:
                assert "frame phases" in res.note and res.bracket_ms > 5.0, res.note
                continue
            reliable += 1
            assert abs(res.audio_late_ms - late) < 3.0, (fps, late, lead, res.summary())
            assert res.uncertainty_ms < (3.5 if fps == 30.0 else 2.0)  # about 7-12 pairs
    assert reliable >= (10 if fps == 30.0 else 15), reliable


def test_per_release_interpolation_would_be_biased_and_the_pooled_crossing_is_not() -> None:
    # why the pooled crossing and not each release's interpolated one: at 30 fps the
    # per-release linear interpolation of the 0.02 crossing reads the lips early
    cfg = AvOffsetConfig()
    naive, ours = [], []
    for seed in range(4):
        tk = _take(40.0, 30.0, seed=10 + seed)
        res = estimate_av_offset(tk.frame_t_ns, tk.gap, tk.samples, tk.sample_t_ns, RATE, cfg)
        ours.append(res.audio_late_ms - 40.0)
        for after, by, burst in res.pairs:
            i = int(np.searchsorted(tk.frame_t_ns, after))
            ga, gb = tk.gap[i], tk.gap[i + 1]
            cross = after + (CLOSED - ga) / (gb - ga) * (by - after)
            naive.append((burst - cross) / 1e6 - 40.0)
    assert np.median(naive) > 3.0  # the crossing interpolated early: audio reads late
    assert abs(np.mean(ours)) < 2.5 and max(abs(e) for e in ours) < 5.0


def test_mic_distance_is_taken_off() -> None:
    tk = _take(20.0, 60.0, seed=5)
    near = estimate_av_offset(tk.frame_t_ns, tk.gap, tk.samples, tk.sample_t_ns, RATE)
    far = estimate_av_offset(tk.frame_t_ns, tk.gap, tk.samples, tk.sample_t_ns, RATE,
                             AvOffsetConfig(mic_distance_m=3.43))  # fmt: skip
    assert abs((near.audio_late_ms - far.audio_late_ms) - 10.0) < 0.5


def test_budget_is_5_ms_early_and_15_ms_late() -> None:
    def read(late: float) -> AvOffset:
        tk = _take(late, 60.0, seed=6)
        return estimate_av_offset(tk.frame_t_ns, tk.gap, tk.samples, tk.sample_t_ns, RATE)

    assert read(10.0).within_budget and read(10.0).warning() is None
    late = read(30.0)
    assert not late.within_budget and "late" in (late.warning() or "")
    early = read(-12.0)
    assert not early.within_budget and "early" in (early.warning() or "")


def test_spurious_pairs_do_not_move_the_reading() -> None:
    # releases from rest before a vowel (lips lead the sound) and /t k/ bursts near releases
    # are paired by the candidate search but disagree with the bilabials
    rng = np.random.default_rng(0)
    rel_s = np.sort(rng.uniform(0.5, 9.5, 12))
    after = (rel_s - rng.uniform(0, 1 / 30, 12)) * 1e9
    from fitting.av_offset import Releases

    releases = Releases(after, after + 1e9 / 30)
    true = rel_s + 0.025
    noise = rng.uniform(0.3, 9.8, 25)  # bursts of /t k/ and unrelated onsets
    res = pair_offset(releases, np.concatenate([true, noise]) * 1e9, AvOffsetConfig())
    assert res.reliable and abs(res.audio_late_ms - 25.0) < 2.5, res.summary()
    assert res.n_pairs >= 10


def test_without_bilabials_or_speech_it_is_not_measurable() -> None:
    tk = _take(0.0, 60.0, seed=7)
    silent = np.zeros_like(tk.samples)
    res = estimate_av_offset(tk.frame_t_ns, tk.gap, silent, tk.sample_t_ns, RATE)
    assert not res.reliable and np.isnan(res.audio_late_ms)
    assert "not measurable" in (res.warning() or "")
    open_lips = np.full_like(tk.gap, 0.3)
    res = estimate_av_offset(tk.frame_t_ns, open_lips, tk.samples, tk.sample_t_ns, RATE)
    assert not res.reliable and res.n_releases == 0


def _closures(voiced: bool, seed: int = 0) -> tuple[np.ndarray, list[float]]:
    """Audio of six vowel - closure - release syllables: (samples, bursts s). A /p/ closure
    is silent; a voiced /b/ keeps the vocal folds going behind the sealed lips: a hum under
    400 Hz (the voice bar) from 60 ms before its release, 20 dB under the vowel, and nothing
    above 1 kHz (sealed lips let none out), then the burst."""
    rng = np.random.default_rng(seed)
    audio = rng.normal(0.0, 30.0, 5 * RATE)
    bursts = []
    for k in range(6):
        v0 = 0.3 + 0.75 * k  # vowel, then the closure, then the release
        tt = np.arange(int(0.2 * RATE)) / RATE
        env = np.minimum(1.0, tt / 0.025) * np.minimum(1.0, (tt[-1] - tt) / 0.03)
        vowel = sum(np.sin(2 * np.pi * 150.0 * h * tt) / h**2 for h in range(1, 40))
        i0 = int(v0 * RATE)
        audio[i0 : i0 + len(tt)] += 4000.0 * env * vowel
        rel = v0 + 0.2 + rng.uniform(0.08, 0.11)
        if voiced:  # the hum from 60 ms before the release, on into the vowel
            j = int((rel - 0.06) * RATE)
            tb = np.arange(int(0.08 * RATE)) / RATE
            audio[j : j + len(tb)] += 600.0 * np.sin(2 * np.pi * 120.0 * tb)
        m = int(0.012 * RATE)
        j = int(rel * RATE)
        audio[j : j + m] += rng.normal(0.0, 3000.0, m) * np.exp(-np.arange(m) / (0.004 * RATE))
        bursts.append(rel)
    return np.clip(audio, -32768, 32767).astype(np.int16), bursts


def test_a_voiced_b_is_read_at_its_burst_not_before() -> None:
    # a voiced /b/ hums behind the sealed lips (its voice bar); nothing above 1 kHz gets
    # out until they part, so the onset that leaves the hum is the release. (Until session
    # 8 a rule dropped every onset after a voice bar: the sim's diphone /b/ sounded
    # their vowels' harmonics 10-40 ms before the lips parted, which sealed lips cannot.)
    samples, bursts = _closures(voiced=True, seed=2)
    found = burst_onsets(samples, RATE, AvOffsetConfig()) / RATE
    for b in bursts:
        assert np.min(np.abs(found - b)) < 1e-3, (b, found)
    assert len(found) == len(bursts), found


def test_a_p_burst_after_a_silent_closure_is_found() -> None:
    samples, bursts = _closures(voiced=False, seed=1)
    found = burst_onsets(samples, RATE, AvOffsetConfig()) / RATE
    for b in bursts:
        assert np.min(np.abs(found - b)) < 1e-3, (b, found)


def _releases_at(rel_s: np.ndarray, fps: float = 60.0, seed: int = 0):
    from fitting.av_offset import Releases

    after = (rel_s - np.random.default_rng(seed).uniform(0, 1 / fps, len(rel_s))) * 1e9
    return Releases(after, after + 1e9 / fps)


def test_a_rival_offset_almost_as_agreed_makes_it_not_measurable() -> None:
    # five releases agree on +20 ms, four others on +150 ms (a /t k/ burst after each, by
    # chance): five against four is no reading
    rel_s = np.arange(1.0, 10.0)
    bursts = np.concatenate([rel_s[:5] + 0.020, rel_s[5:] + 0.150]) * 1e9
    res = pair_offset(_releases_at(rel_s), bursts, AvOffsetConfig())
    assert not res.measured and not res.reliable and "ambiguous" in res.note, res.summary()
    assert "not measurable" in (res.warning() or "")
    # the same five with one stray pair: +20 ms stands out
    bursts = np.concatenate([rel_s[:5] + 0.020, rel_s[5:6] + 0.150]) * 1e9
    res = pair_offset(_releases_at(rel_s), bursts, AvOffsetConfig())
    assert res.reliable and abs(res.audio_late_ms - 20.0) < 4.0, res.summary()


def test_too_few_frame_phases_are_no_reading() -> None:
    # three releases whose frames all fall at nearly the same phase against their bursts:
    # the pooled frames only place the release within a frame, +-8 ms at 60 fps
    rel_s = np.array([1.0, 2.0, 3.0])
    from fitting.av_offset import Releases

    after = (rel_s - 0.008) * 1e9
    releases = Releases(after, after + 1e9 / 60)
    res = pair_offset(releases, (rel_s + 0.020) * 1e9, AvOffsetConfig())
    assert res.measured and not res.reliable and "frame phases" in res.note, res.summary()
    assert res.bracket_ms > 5.0
    # spread phases: the same three pairs place it within a few ms
    after = (rel_s - np.array([0.002, 0.008, 0.014])) * 1e9
    res = pair_offset(Releases(after, after + 1e9 / 60), (rel_s + 0.020) * 1e9, AvOffsetConfig())
    assert res.reliable and abs(res.audio_late_ms - 20.0) < 4.0, res.summary()


def test_a_release_from_rest_is_not_a_stop() -> None:
    # lips closed 0.6 s (a pause) then parting: no stop's closure lasts that long
    cfg = AvOffsetConfig()
    t = np.arange(0.0, 2.0, 1 / 60) * 1e9
    gap = np.where((t > 0.2e9) & (t < 0.8e9), 0.0, 0.3)  # a rest
    gap = np.where((t > 1.3e9) & (t < 1.4e9), 0.0, gap)  # a stop's closure
    rel = lip_releases(t, gap, cfg)
    assert len(rel) == 1 and 1.39e9 < rel.by_ns[0] < 1.42e9, rel.by_ns
    assert len(lip_releases(t, gap, AvOffsetConfig(max_closed_ms=1000.0))) == 2


def test_fast_opening_lips_are_read_without_bias_at_30_fps() -> None:
    # lips that leave closed at once (0 to 0.05 in 2 ms, as the sim's do): interpolating the
    # pooled gap from the last closed frame reads them early, the audio late by up to half a
    # frame; the split between the pooled closed and open frames does not
    from scipy.optimize import isotonic_regression

    from fitting.av_offset import _pooled_crossing_ms

    def interpolated(u: np.ndarray, g: np.ndarray) -> float:  # the crossing read before
        o = np.argsort(u)
        fit = isotonic_regression(g[o]).x
        j = int(np.nonzero(fit > CLOSED)[0][0])
        f = (CLOSED - fit[j - 1]) / (fit[j] - fit[j - 1])
        return float(u[o][j - 1] + f * (u[o][j] - u[o][j - 1]))

    rng = np.random.default_rng(3)
    errors, before = [], []
    for _rep in range(20):
        u, g = [], []
        for _pair in range(4):  # four pairs: frames at a random phase against each burst
            ph = rng.uniform(0.0, 1 / 30)
            fu = (np.arange(-2, 3) / 30 + ph) * 1e3  # ms since the release (= the burst)
            u.append(fu)
            g.append(np.where(fu < 0, 0.0, np.minimum(0.05 + 0.03 * fu, 0.6)))
        uu, gg = np.concatenate(u), np.concatenate(g)
        errors.append(_pooled_crossing_ms(uu, gg, CLOSED))
        before.append(interpolated(uu, gg))
    assert abs(np.mean(errors)) < 1.5 and np.mean(np.abs(errors)) < 4.0, errors
    assert np.mean(before) < -4.0, before  # the lips read early: the audio late


def test_the_record_round_trips_through_the_labels_metadata() -> None:
    import json

    tk = _take(40.0, 60.0, seed=8)
    res = estimate_av_offset(tk.frame_t_ns, tk.gap, tk.samples, tk.sample_t_ns, RATE)
    back = AvOffset.from_dict(json.loads(json.dumps(res.as_dict())))
    assert back == res
    assert np.isfinite(back.envelope_lag_ms)  # the second estimate: lead + latency, labelled
    with pytest.raises(ValueError, match="relabel"):
        AvOffset.from_dict({"audio_late_ms": 3.0, "raw_lag_ms": 95.0})  # an older record


def test_avrig_label_fails_a_take_outside_the_budget_unless_accepted() -> None:
    import argparse

    from avrig.commands import label

    good = _take(5.0, 60.0, seed=9)
    late = _take(40.0, 60.0, seed=9)
    recs = [
        (name, estimate_av_offset(t.frame_t_ns, t.gap, t.samples, t.sample_t_ns, RATE).as_dict())
        for name, t in (("good.mcap", good), ("late.mcap", late))
    ]
    code, msg = label.av_exit_status(recs, accept=False)
    assert code == label.EXIT_AV_OUTSIDE_BUDGET and code != 0
    assert msg is not None and "late.mcap +" in msg and "good.mcap" not in msg
    assert "--accept-av-offset" in msg
    code, msg = label.av_exit_status(recs, accept=True)
    assert code == 0 and msg is not None and "accepted" in msg
    assert label.av_exit_status(recs[:1], accept=False) == (0, None)
    # measured from enough pairs but uncertain (30 fps, few pairs): far outside still fails
    vague = AvOffset(60.0, 5.5, 9.0, 6, 10, 12, False, False, True, note="pairs disagree")
    assert vague.outside_budget and "uncertain" in (vague.warning() or "")
    assert label.av_exit_status([("v.mcap", vague.as_dict())], False)[0] != 0
    # an unmeasurable take is warned about by the report, not failed
    silent = estimate_av_offset(good.frame_t_ns, good.gap, np.zeros_like(good.samples),
                                good.sample_t_ns, RATE)  # fmt: skip
    assert label.av_exit_status([("s.mcap", silent.as_dict())], accept=False) == (0, None)
    # no lip-lead option is left to set
    parser = argparse.ArgumentParser()
    label.add_arguments(parser)
    assert not any("lead" in a.dest for a in parser._actions)


def _relabel_with_offset(take: Any, offset: AvOffset) -> None:
    """Rewrite the take's labels as they are, with ``offset`` as their A/V record."""
    import json

    from fitting.labels import FrameLabel, LabelsWriter, labels_path, read_labels

    lab = read_labels(labels_path(take))
    w = LabelsWriter(
        labels_path(take), {"source": "test", "av_offset": json.dumps(offset.as_dict())}
    )
    for i in range(len(lab)):
        w.write(FrameLabel(t_host_ns=int(lab.t_host_ns[i]), rgb_seq=int(lab.rgb_seq[i]),
                           blendshapes=lab.blendshapes[i], head_pose=lab.head_pose[i],
                           landmarks_px=lab.landmarks_px[i], trusted=bool(lab.trusted[i])))  # fmt: skip
    w.close()


def test_dataset_build_applies_the_stored_offset_when_asked(tmp_path, face_image) -> None:
    # a studio whose microphone is 30 ms late: the offset measured by `avrig label` is in the
    # take's labels; `avrig dataset build --apply-av-offset` moves each frame's audio window
    # 30 ms later on the audio timeline, to the sound its lips made
    import json

    from inference.dataset import DatasetConfig, DatasetError, build_dataset
    from sync.session import take_path
    from tests.unit import test_dataset as td

    image, lms = face_image
    take = td.write_take(take_path(tmp_path / "takes", "ann", "t1"), image)
    td.write_labels(take, lms)
    with pytest.raises(DatasetError, match="no reliable A/V offset"):
        build_dataset(DatasetConfig(takes=(take,), out_dir=tmp_path / "no", progress=False,
                                    apply_av_offset=True))  # fmt: skip
    # the labels again, now with the measured offset in their metadata
    measured = AvOffset(30.0, 0.6, 5.1, 12, 14, 20, False, True, True)
    _relabel_with_offset(take, measured)
    # `avrig inspect TAKE --json` reports it at the top level, with its pairs and method
    import argparse
    import contextlib
    import io

    from avrig.commands import inspect

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert inspect.run(argparse.Namespace(take=take, json=True)) == 0
    report = json.loads(buf.getvalue())
    av = report["av_offset"]
    assert av["audio_late_ms"] == 30.0 and av["uncertainty_ms"] == 0.6 and av["n_pairs"] == 12
    assert "bilabial" in av["method"] and av["pairs"] == []
    text = inspect.format_labels(inspect.labels_summary(take))
    assert "audio +30.0 +- 0.6 ms late" in text and "outside the production budget" in text
    plain = build_dataset(DatasetConfig(takes=(take,), out_dir=tmp_path / "a", progress=False))
    moved = build_dataset(DatasetConfig(takes=(take,), out_dir=tmp_path / "b", progress=False,
                                        apply_av_offset=True))  # fmt: skip
    assert plain.takes[0].audio_shift_ms == 0.0 and moved.takes[0].audio_shift_ms == 30.0
    # a reading that was measured but marked uncertain is no offset to move audio by
    import dataclasses

    unsure = dataclasses.replace(measured, reliable=False, note="std 4.1 ms over 4 ms")
    _relabel_with_offset(take, unsure)
    with pytest.raises(DatasetError, match=r"no reliable A/V offset.*std 4\.1 ms"):
        build_dataset(DatasetConfig(takes=(take,), out_dir=tmp_path / "c", progress=False,
                                    apply_av_offset=True))  # fmt: skip
    from inference.shards import ShardSet

    sa, sb = ShardSet(tmp_path / "a"), ShardSet(tmp_path / "b")
    fa = {k: sa.column(k) for k in ("t_host_ns", "audio_sample")}
    fb = {k: sb.column(k) for k in ("t_host_ns", "audio_sample")}
    clock = td._clock()
    for f in (10, 30):
        ra = int(np.flatnonzero(fa["t_host_ns"] == td.T0_NS + f * td.FRAME_NS)[0])
        rb = int(np.flatnonzero(fb["t_host_ns"] == td.T0_NS + f * td.FRAME_NS)[0])
        t = td.T0_NS + f * td.FRAME_NS
        assert fa["audio_sample"][ra] == pytest.approx(clock.to_tick(t))
        assert fb["audio_sample"][rb] == pytest.approx(clock.to_tick(t + 30_000_000))
        assert fb["audio_sample"][rb] - fa["audio_sample"][ra] == pytest.approx(480, abs=0.5)


@pytest.fixture(scope="module")
def face_image():
    from tests.unit.test_dataset import face

    return face.__wrapped__()


def _sealed_take(late_ms: float = 20.0):
    """A take's releases and sealed lips, and the true bursts heard after the releases."""
    from fitting.av_offset import sealed_lips

    cfg = AvOffsetConfig()
    tk = _take(late_ms, 60.0, seed=3)
    rel = lip_releases(tk.frame_t_ns, tk.gap, cfg)
    sealed = sealed_lips(tk.frame_t_ns, tk.gap, tk.samples, tk.sample_t_ns, RATE, cfg)
    true_ns = (np.array(tk.releases_s) + late_ms / 1000.0) * 1e9
    return cfg, rel, sealed, true_ns


def test_the_sealed_lips_read_the_truth_and_rule_out_a_far_offset() -> None:
    cfg, _rel, sealed, _true = _sealed_take(20.0)
    assert sealed is not None
    assert sealed.at(20.0) < 0.1, sealed.at(20.0)  # closures heard as quiet
    assert sealed.at(180.0) > cfg.sealed_max and sealed.at(-80.0) > cfg.sealed_max


def test_a_rival_the_sealed_lips_rule_out_is_no_rival() -> None:
    # five releases agree on +20 ms, four others on +180 ms (a /t k/ burst after each, by
    # chance): ambiguous from the pairs alone; at +180 ms the lips would be sealed over the
    # vowels, so that is no rival
    cfg, rel, sealed, true_ns = _sealed_take(20.0)
    inside = [
        (int(k[0]), b)
        for b in true_ns  # (release, its burst)
        if len(k := np.nonzero((rel.after_ns <= b - 20e6) & (b - 20e6 <= rel.by_ns))[0])
    ]
    assert len(inside) >= 9, inside
    bursts = np.array(
        [b for _k, b in inside[:5]] + [rel.after_ns[k] + 180e6 for k, _b in inside[5:9]]
    )
    alone = pair_offset(rel, bursts, cfg)
    assert not alone.measured and "ambiguous" in alone.note, alone.summary()
    res = pair_offset(rel, bursts, cfg, sealed=sealed)
    assert res.measured and abs(res.audio_late_ms - 20.0) < 5.0, (res.summary(), res.note)


def test_a_reading_the_sealed_lips_rule_out_is_none() -> None:
    # five releases each followed 180 ms later by a burst, and no other pair: the pairs agree,
    # the sealed lips say the sound is not that late
    cfg, rel, sealed, _true = _sealed_take(20.0)
    bursts = rel.after_ns[:5] + 180e6
    alone = pair_offset(rel, bursts, cfg)
    assert alone.measured and abs(alone.audio_late_ms - 180.0) < 10.0, alone.summary()
    res = pair_offset(rel, bursts, cfg, sealed=sealed)
    assert not res.measured and not res.reliable and "sealed lips" in res.note, res.note
