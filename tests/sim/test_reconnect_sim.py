"""Issue #17 on the simulator: one 60 s take in which the camera resets (its link breaks,
it is gone 1.5 s, its clock and sequence numbers restart) and the microphone is unplugged
for a second, recorded through the router and the session writer as a user's take is.

Asserted against the sim's truth: the take is one file with a clock segment per device
session and a gap with its reason for each outage; every stream keeps being written through
the other device's outage; nothing is written that a device did not deliver; and the host
times through each segment's model are within 0.25 ms of the truth at the 99th percentile
for RGB, depth and audio on both sides of each break (drift 300 ppm).

Images are not rendered (a fixed tiny frame stands in: the sync does not look at pixels), so
60 s of take cost seconds; the sound is the performance's, so speech is synthesised (cached).
"""

from __future__ import annotations

import numpy as np
import pytest

from sim.config import CameraSection, MicSection, SimConfig
from sim.devices import RenderedFrame, SimWorld
from sync.recorder import RecordConfig, Recorder, RecordStatus
from sync.session_reader import SessionReader

pytestmark = pytest.mark.sim

RESET_AT_S, OUTAGE_S = 20.0, 1.5
UNPLUG_AT_S, UNPLUG_S = 40.0, 1.0
CFG = SimConfig(
    seed=11,
    pacing="virtual",
    duration_s=60.0,
    camera=CameraSection(
        width=160,
        height=120,
        drift_ppm=300.0,
        jitter_ms=1.0,
        drop_rate=0.01,
        reset_at_s=RESET_AT_S,
        reset_outage_s=OUTAGE_S,
    ),
    mic=MicSection(
        drift_ppm=-300.0,
        jitter_ms=1.0,
        overflow_rate=0.01,
        unplug_at_s=UNPLUG_AT_S,
        unplug_s=UNPLUG_S,
    ),
)


@pytest.fixture(scope="module")
def take(tmp_path_factory: pytest.TempPathFactory) -> dict:
    tmp = tmp_path_factory.mktemp("reconnect")
    world = SimWorld(CFG, cache_dir=tmp_path_factory.getbasetemp() / "speech-cache")
    world._frame_maker = object()  # type: ignore[assignment]  # no renderer: frames below
    depth = np.full((120, 160), 900, np.uint16)
    still = RenderedFrame(b"\xff\xd8\xff\xd9", depth)
    world.camera._render = lambda k: still  # type: ignore[method-assign]
    statuses: list[RecordStatus] = []
    cfg = RecordConfig(tmp, "S01", "t1", backend="sim", virtual_time=True, status_interval_s=0.05)
    result = Recorder(world.camera, world.microphone, cfg, status=statuses.append).run()
    with SessionReader(result.path) as r:
        info = r.info
        msgs = {
            s: [(rec.t_host_ns, rec.message) for rec in r.messages([f"/{s}"])]
            for s in ("rgb", "depth", "audio")
        }
        frames = {s: r.take_frames(s) for s in ("rgb", "depth")}
    return {
        "result": result,
        "info": info,
        "msgs": msgs,
        "frames": frames,
        "truth": world.truth(),
        "counts": world.counts(),
        "statuses": statuses,
    }


def test_the_take_goes_on_through_both_outages_with_a_segment_per_session(take: dict) -> None:
    result, info = take["result"], take["info"]
    assert result.ok and result.stopped == "end", result.error
    segs = {s: info.clock_segments(s) for s in ("rgb", "depth", "audio")}
    assert [g.began for g in segs["rgb"]] == ["start", "device reset"]
    assert [g.began for g in segs["depth"]] == ["start", "device reset"]
    assert [g.began for g in segs["audio"]] == ["start", "unplugged"]
    # the gaps, with their reasons and about the outages' true length
    by = {(g["stream"], g["reason"]): g for g in info.gaps}
    assert set(by) == {("rgb", "device reset"), ("depth", "device reset"), ("audio", "unplugged")}
    assert OUTAGE_S <= by[("rgb", "device reset")]["duration_ns"] / 1e9 < OUTAGE_S + 0.1
    assert UNPLUG_S <= by[("audio", "unplugged")]["duration_ns"] / 1e9 < UNPLUG_S + 0.1
    # each segment has its own fit: the second camera session's clock started from zero
    assert segs["rgb"][0].tick_first > 1e12 > segs["rgb"][1].tick_first
    assert segs["audio"][1].tick_first == 0
    # the other device kept being written through each outage
    reset_t = by[("rgb", "device reset")]
    unplug_t = by[("audio", "unplugged")]
    audio_t = np.array([t for t, _ in take["msgs"]["audio"]])
    rgb_t = np.array([t for t, _ in take["msgs"]["rgb"]])
    inside = (audio_t > reset_t["t_from_ns"]) & (audio_t < reset_t["t_to_ns"])
    assert inside.sum() >= 0.9 * OUTAGE_S * 100  # 100 blocks/s, 1 % lost to overflows
    inside = (rgb_t > unplug_t["t_from_ns"]) & (rgb_t < unplug_t["t_to_ns"])
    assert inside.sum() >= 0.95 * UNPLUG_S * 60
    # the operator was told, and told that recording goes on
    lines = [s.line() for s in take["statuses"]]
    assert any("camera (RGB + depth) back after" in x and "device reset" in x for x in lines)
    assert any("microphone (audio) back after" in x and "recording continues" in x for x in lines)


def test_nothing_is_written_that_a_device_did_not_send(take: dict) -> None:
    info, truth, counts = take["info"], take["truth"], take["counts"]
    for stream in ("rgb", "depth", "audio"):
        loss = info.loss[stream]
        assert loss["written"] == len(take["msgs"][stream])
        assert loss["received"] == counts[stream].delivered
        assert loss["written"] + sum(loss["dropped"].values()) == loss["received"], loss
    # every video frame written is one the camera exposed, in a session, and not lost
    for stream in ("rgb", "depth"):
        sess, seq = truth[f"{stream}_session"], truth[f"{stream}_device_seq"]
        sent = {
            (int(s), int(q))
            for s, q, d in zip(sess, seq, truth[f"{stream}_dropped"], strict=True)
            if s >= 0 and not d
        }
        segs = info.clock_segments(stream)
        got = set()
        for t, m in take["msgs"][stream]:
            got.add((segs.index(_segment(segs, t)), m.stamp.seq))
        assert got == sent, (stream, len(got), len(sent))
    # audio: the samples written are the ones the microphone delivered, nothing in the gap
    lost = {tuple(x) for x in truth["audio_session_blocks_lost"].tolist()}
    n_blocks = truth["audio_session_blocks"]
    segs = info.clock_segments("audio")
    got = {(segs.index(_segment(segs, t)), m.first_sample // 160) for t, m in take["msgs"]["audio"]}
    sent = {(s, b) for s in range(len(n_blocks)) for b in range(n_blocks[s]) if (s, b) not in lost}
    assert got == sent


def _segment(segs, t):  # type: ignore[no-untyped-def]
    from sync.clock import segment_at

    return segment_at(segs, t)


@pytest.mark.parametrize("stream", ["rgb", "depth", "audio"])
def test_host_times_within_a_quarter_millisecond_on_both_sides_of_each_break(
    take: dict, stream: str
) -> None:
    info, truth = take["info"], take["truth"]
    segs = info.clock_segments(stream)
    assert len(segs) == 2
    errors: dict[int, list[float]] = {0: [], 1: []}
    if stream == "audio":
        t0 = truth["audio_session_t0_true_ns"]
        rate = float(truth["audio_rate_true_hz"])
        for t_log, m in take["msgs"]["audio"]:
            seg = _segment(segs, t_log)
            true = t0[seg.index] + m.first_sample * 1e9 / rate
            errors[seg.index].append(abs(seg.model.to_host(m.first_sample) - true) / 1e6)
    else:
        key = {(int(s), int(q)): i for i, (s, q) in enumerate(
            zip(truth[f"{stream}_session"], truth[f"{stream}_device_seq"], strict=True))}  # fmt: skip
        t_true = truth[f"{stream}_t_true_ns"]
        for t_log, m in take["msgs"][stream]:
            seg = _segment(segs, t_log)
            true = t_true[key[(seg.index, m.stamp.seq)]]
            got = info.clock_segments(stream)[seg.index].model.to_host(m.stamp.t_device_ns)
            errors[seg.index].append(abs(got - true) / 1e6)
    for side in (0, 1):
        err = np.array(errors[side])
        assert len(err) > 1000 if stream == "audio" else len(err) > 400
        assert np.percentile(err, 99) < 0.25, (stream, side, np.percentile(err, [50, 99]))


@pytest.mark.parametrize("stream", ["rgb", "depth"])
def test_the_frame_times_consumers_read_are_within_a_quarter_millisecond(
    take: dict, stream: str
) -> None:
    """``take_frames``, what the labeller, the dataset build and the export time frames by:
    each frame keyed by (segment, seq), every recorded frame once, its host time within
    0.25 ms of the truth at the 99th percentile on both sides of the reset (the online log
    time misses that in a session's first seconds: docs/sync.md)."""
    f, truth = take["frames"][stream], take["truth"]
    assert [int(m.stamp.seq) for _, m in take["msgs"][stream]] == f.seq.tolist()
    key = {(int(s), int(q)): i for i, (s, q) in enumerate(
        zip(truth[f"{stream}_session"], truth[f"{stream}_device_seq"], strict=True))}  # fmt: skip
    rows = [key[(int(s), int(q))] for s, q in zip(f.segment, f.seq, strict=True)]
    assert len(set(rows)) == len(f)
    err_ms = np.abs(f.t_host_ns - truth[f"{stream}_t_true_ns"][rows]) / 1e6
    for side in (0, 1):
        e = err_ms[f.segment == side]
        assert len(e) > 400 and np.percentile(e, 99) < 0.25, (side, np.percentile(e, [50, 99]))


def test_inspect_shows_each_segment_and_gap(take: dict) -> None:
    from avrig.commands.inspect import format_report
    from sync.export import inspect_take

    report = inspect_take(take["result"].path)
    assert [s["began"] for s in report["segments"]["audio"]] == ["start", "unplugged"]
    # rates over the sessions, not across the gaps; coverage shows the outage
    audio, rgb = report["streams"]["/audio"], report["streams"]["/rgb"]
    assert abs(audio["sample_rate_hz"] - 16_000 * (1 - 300e-6)) < 1.0
    # (and the 1 % of blocks lost to overflows)
    assert abs(audio["coverage"] - (1 - UNPLUG_S / report["span"]["seconds"]) + 0.01) < 0.005
    assert 0.98 * 60 < rgb["rate_hz"] < 1.001 * 60 * (1 + 300e-6)  # 1 % of frames dropped
    text = format_report(report)
    assert "clock segments" in text
    gap_lines = [x for x in text.splitlines() if "s from +" in x and "#" not in x]
    assert sorted(x.split()[0] for x in gap_lines) == ["audio", "depth", "rgb"]
    assert any("unplugged" in x for x in gap_lines)
    assert any("device reset" in x for x in gap_lines)


def test_the_mp4_audio_stays_aligned_on_both_sides_of_the_unplug(take: dict) -> None:
    from sync.export import _audio_segments, audio_track

    info, truth = take["info"], take["truth"]
    blocks = [(t, m) for t, m in take["msgs"]["audio"]]
    t0 = take["msgs"]["rgb"][0][0]
    rate = 16_000
    n_out = int(55 * rate)
    out, source, _, missing_s = audio_track(blocks, _audio_segments(info), t0, n_out)
    assert source == "clock_model"
    assert UNPLUG_S - 0.05 < missing_s  # the outage is silence, not stretched audio
    # what the MP4 should hold at each output sample's host time: the recorded samples at
    # their true times (each session on its own clock)
    t_true, vals = [], []
    t0s, rate_true = truth["audio_session_t0_true_ns"], float(truth["audio_rate_true_hz"])
    segs = info.clock_segments("audio")
    for t_log, m in blocks:
        s = _segment(segs, t_log).index
        t_true.append(t0s[s] + (m.first_sample + np.arange(m.n_samples)) * 1e9 / rate_true)
        vals.append(m.samples)
    t_true_a, vals_a = np.concatenate(t_true), np.concatenate(vals).astype(np.float64)
    unplug = next(g for g in info.gaps if g["stream"] == "audio")
    for lo_ns, hi_ns in (
        (unplug["t_from_ns"] - 3e9, unplug["t_from_ns"] - 1e9),
        (unplug["t_to_ns"] + 1e9, unplug["t_to_ns"] + 3e9),
    ):
        m = np.arange(int((lo_ns - t0) * rate / 1e9), int((hi_ns - t0) * rate / 1e9))
        got = out[m].astype(np.float64)
        # the shift (us) that best lines the MP4's audio up with the truth: within 0.25 ms
        shifts_us = np.arange(-1000.0, 1001.0, 15.625)
        corr = [
            np.corrcoef(got, np.interp(t0 + m * 1e9 / rate + d * 1e3, t_true_a, vals_a))[0, 1]
            for d in shifts_us
        ]
        best = int(np.argmax(corr))
        assert abs(shifts_us[best]) <= 250, (shifts_us[best], corr[best])
        assert corr[best] > 0.95


def test_take_audio_lays_both_microphone_sessions_on_one_timeline(take: dict) -> None:
    """What the dataset build and the labeller's A/V check read: one sample timeline and one
    model, each sample within 0.25 ms of when it was really digitised."""
    truth = take["truth"]
    with SessionReader(take["result"].path) as r:
        audio = r.take_audio()
        segs = r.info.clock_segments("audio")
    assert audio.model is not None and len(audio.offsets) == 2
    firsts = np.array([b.first_sample for _, b in audio.blocks])
    assert np.all(np.diff(firsts) > 0)  # in order, no overlap
    t0s, rate_true = truth["audio_session_t0_true_ns"], float(truth["audio_rate_true_hz"])
    err: dict[int, list[float]] = {0: [], 1: []}
    for (t_log, b), (_, orig) in zip(audio.blocks, take["msgs"]["audio"], strict=True):
        s = _segment(segs, t_log).index
        true = t0s[s] + orig.first_sample * 1e9 / rate_true
        err[s].append(abs(audio.model.to_host(b.first_sample) - true) / 1e6)
    for side, e in err.items():  # on both sides of the unplug
        assert len(e) > 1000 and np.percentile(e, 99) < 0.25, (side, np.percentile(e, [50, 99]))
    # the outage is a hole of about its length in the timeline
    hole = (audio.offsets[1] - firsts[firsts < audio.offsets[1]].max()) / 16_000
    assert UNPLUG_S <= hole < UNPLUG_S + 0.1


def test_the_segmented_take_replays_through_the_router(take: dict) -> None:
    from sync.replay import SessionReplay
    from sync.router import Router

    replay = SessionReplay(take["result"].path, speed=None)
    with replay, replay.camera, replay.microphone:
        sink_rows: list[str] = []

        class Count:
            def write_rgb(self, f, t):  # type: ignore[no-untyped-def]
                sink_rows.append("rgb")

            def write_depth(self, f, t):  # type: ignore[no-untyped-def]
                sink_rows.append("depth")

            def write_audio(self, b, t):  # type: ignore[no-untyped-def]
                sink_rows.append("audio")

            def set_clocks(self, c):  # type: ignore[no-untyped-def]
                pass

            def set_loss(self, loss):  # type: ignore[no-untyped-def]
                pass

        router = Router(camera=replay.camera, microphone=replay.microphone, sink=Count())
        with router:
            result = router.wait(timeout_s=300)
    assert result.error is None
    for stream in ("rgb", "depth", "audio"):
        assert sink_rows.count(stream) == len(take["msgs"][stream])
        # the break is replayed as it happened, with its recorded reason
        began = [seg["began"] for seg in result.segments[stream]]
        assert began == ["start", "unplugged" if stream == "audio" else "device reset"]
    assert {o.reason for o in result.outages} == {"device reset", "unplugged"}
