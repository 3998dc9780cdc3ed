"""The A/V offset on sim takes: 16 s (9 s of speech) at 60 fps colour, 160x120 (the images
are never looked at: a take reads the same as at 640x400 and records in a minute), a lip
lead the check does not know (``speech.lead_ms``). The lips are the sim's true blendshapes
at each recorded frame (the labeller's accuracy is bench/bench_label.py's), the audio and
the frame times are the take's own, as ``avrig label`` reads them. The full grid (0/20/40/80
ms, leads 30-150 ms, 60 and 30 fps, seeds tuned on and held out) is bench/bench_av_offset.py;
docs/benchmarks.md "A/V offset (#12)" has its figures."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.sim


def _read(tmp_path, seed: int, lead_ms: float, latency_ms: float):
    """Record the take and read its offset: (result, truth, host ns of audio sample 0)."""
    from avrig.pipelines import open_backend
    from capture.messages import AudioBlock
    from fitting.av_offset import estimate_av_offset, lip_gap
    from sync.clock import ClockModel, audio_sample_time
    from sync.recorder import RecordConfig, Recorder
    from sync.session_reader import SessionReader

    cfg = tmp_path / "sim.toml"
    cfg.write_text(f"seed = {seed}\n[subject]\nseed = 3\n[speech]\nlead_ms = {lead_ms}\n"
                   "[camera]\nrgb_fps = 60.0\nwidth = 160\nheight = 120\n"
                   f"[mic]\nlatency_ms = {latency_ms}\n")  # fmt: skip
    b = open_backend("sim", cfg, seconds=16.0)
    rc = RecordConfig(out_dir=tmp_path, subject="s3", take="t", seconds=16.0, backend="sim",
                      virtual_time=b.virtual_time)  # fmt: skip
    Recorder(b.camera, b.microphone, rc).run()
    truth = b.world.truth()
    with SessionReader(rc.path) as r:
        frames = [(m.log_time, m.sequence) for _s, _c, m in r.raw_messages(["/rgb"])]
        blocks = [x.message for x in r.messages(["/audio"]) if isinstance(x.message, AudioBlock)]
        clock = ClockModel.from_dict(r.info.clocks["audio"])
    t = np.array([f[0] for f in frames], np.float64)
    rows = np.searchsorted(truth["rgb_seq"], [f[1] for f in frames])
    samples = np.concatenate([x.samples for x in blocks])
    first = np.concatenate([x.first_sample + np.arange(len(x.samples)) for x in blocks])
    st = np.asarray(audio_sample_time(clock, first), np.float64)
    res = estimate_av_offset(t, lip_gap(truth["blendshapes"][rows]), samples, st, 16_000)
    return res, truth, st[0]


def _assert_pairs_at_true_releases(res, truth, first_ns: float) -> None:
    """Each pair's burst lies within 4 ms of a true /p b/ release, but for at most one (a
    burst of another stop inside a release's one-frame interval by chance); at least 3."""
    rel = np.asarray(truth["bilabial_release_s"]) * 1e9 + first_ns
    true = [np.min(np.abs(rel - burst)) < 4e6 for _after, _by, burst in res.pairs]
    assert sum(true) >= max(3, len(true) - 1), res.summary()


def test_a_take_with_8_s_of_speech_reads_the_injected_latency_within_5_ms(tmp_path) -> None:
    # seed 21 (tuned on), microphone 20 ms late, lead 30 ms: bench/bench_av_offset.py reads
    # its 60 fps take (40 ms late) +2.6 ms off the injected latency from 8 pairs, reliable.
    res, truth, first_ns = _read(tmp_path, 21, 30.0, 20.0)
    ph = truth["phones"]
    speech = ~np.isin(ph["label"], ("pau", "sil", "#", "h#"))
    assert (ph["end_s"] - ph["start_s"])[speech].sum() >= 8.0
    assert res.reliable, res.summary()
    assert abs(res.audio_late_ms - 20.0) <= 5.0, res.summary()
    assert not res.within_budget and "late" in (res.warning() or "")
    # the pairs are the sim's /p b/: each burst found within 4 ms of a true release (the
    # sim pins a release to the start of its burst's steepest 2 ms rise: 0.3-3.6 ms before
    # the first loud sample, which is what is found), but for one: a burst of another stop
    # that falls inside a release's one-frame interval by chance
    _assert_pairs_at_true_releases(res, truth, first_ns)
    # the cross-correlation reads the lead and the latency together: not the offset
    assert res.envelope_lag_ms > 20.0 + 30.0


def test_a_take_whose_b_are_voiced_is_read_at_their_bursts(tmp_path) -> None:
    # seed 12 (tuned on): its /b/ are voiced. Before the sim sealed its closures, their
    # vowels sounded 12-29 ms before the lips parted and it read -21.5 ms as reliable; then a
    # rule dropped every voiced /b/ and it was not measurable. Sealed lips let nothing above
    # 1 kHz out, so the onset after the voice bar is the release: it reads right.
    res, truth, first_ns = _read(tmp_path, 12, 30.0, 0.0)
    assert res.reliable, res.summary()
    assert abs(res.audio_late_ms) <= 5.0, res.summary()
    _assert_pairs_at_true_releases(res, truth, first_ns)
