"""The A/V offset on a sim take: 16 s (9 s of speech) at 60 fps colour, the microphone 40 ms
late, a lip lead the check does not know (``speech.lead_ms = 150``; seed 11, subject 3:
bench/bench_av_offset.py's take of that setting read +43.0 +- 1.5 ms from 4 pairs). The
lips are the sim's true blendshapes at each recorded frame (the labeller's accuracy is
bench/bench_label.py's), the audio and the frame times are the take's own, as ``avrig
label`` reads them. The full grid (0/20/40/80 ms, leads 30-150 ms, 60 and 30 fps) is
bench/bench_av_offset.py."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.sim


def test_a_take_with_8_s_of_speech_reads_the_injected_latency_within_5_ms(tmp_path) -> None:
    from avrig.pipelines import open_backend
    from capture.messages import AudioBlock
    from fitting.av_offset import estimate_av_offset, lip_gap
    from sync.clock import ClockModel, audio_sample_time
    from sync.recorder import RecordConfig, Recorder
    from sync.session_reader import SessionReader

    cfg = tmp_path / "sim.toml"
    cfg.write_text("seed = 11\n[subject]\nseed = 3\n[speech]\nlead_ms = 150.0\n"
                   "[camera]\nrgb_fps = 60.0\n[mic]\nlatency_ms = 40.0\n")  # fmt: skip
    b = open_backend("sim", cfg, seconds=16.0)
    rc = RecordConfig(out_dir=tmp_path, subject="s3", take="t", seconds=16.0, backend="sim",
                      virtual_time=b.virtual_time)  # fmt: skip
    Recorder(b.camera, b.microphone, rc).run()
    truth = b.world.truth()
    ph = truth["phones"]
    speech = ~np.isin(ph["label"], ("pau", "sil", "#", "h#"))
    assert (ph["end_s"] - ph["start_s"])[speech].sum() >= 8.0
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
    assert res.reliable, res.summary()
    assert abs(res.audio_late_ms - 40.0) <= 5.0, res.summary()
    assert not res.within_budget and "late" in (res.warning() or "")
    # the pairs are the sim's /p b/: each burst found within 4 ms of a true release (the
    # sim pins a release to the start of its burst's steepest 2 ms rise: 0.3-3.6 ms before
    # the first loud sample, which is what is found)
    rel = np.asarray(truth["bilabial_release_s"]) * 1e9 + st[0]
    for _after, _by, burst in res.pairs:
        assert np.min(np.abs(rel - burst)) < 4e6, res.summary()
    # the cross-correlation reads the lead and the latency together: not the offset
    assert res.envelope_lag_ms > 40.0 + 30.0
