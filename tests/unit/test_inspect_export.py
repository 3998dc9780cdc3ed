"""`avrig inspect` and `avrig export`: coverage, truncation, and an MP4 whose audio is aligned.

The alignment test records a take from stand-in devices on their own drifting clocks with
different latencies, where a white flash (video) and a click (audio) happen at the same host
instant; it exports the take, decodes the MP4 back with ffmpeg and measures the offset
between the two events.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from avrig.cli import main
from capture.errors import MissingBackend
from capture.messages import NS_PER_S, AudioBlock, CameraCalibration, DepthFrame, Stamp, VideoFrame
from sync.clock import ClockModel
from sync.export import ExportConfig, ExportError, audio_track, export_mp4, place_frames
from sync.recorder import RecordConfig, Recorder
from sync.session_reader import SessionReader, SessionTruncatedWarning
from sync.session_writer import SessionWriter
from tests.unit.test_recorder import H, Script, StandInCamera, StandInMicrophone, W

needs_ffmpeg = pytest.mark.skipif(shutil.which("ffmpeg") is None, reason="needs ffmpeg")
FRAME_S = 1 / 60


def decode(mp4: Path) -> tuple[np.ndarray, np.ndarray]:
    """(grey frames N x H x W, mono int16 audio at 16 kHz) of an MP4, by ffmpeg."""
    v = subprocess.run(
        ["ffmpeg", "-v", "error", "-i", str(mp4), "-f", "rawvideo", "-pix_fmt", "gray", "-"],
        capture_output=True, check=True,
    ).stdout  # fmt: skip
    a = subprocess.run(
        ["ffmpeg", "-v", "error", "-i", str(mp4), "-f", "s16le", "-ac", "1", "-ar", "16000", "-"],
        capture_output=True, check=True,
    ).stdout  # fmt: skip
    starts = subprocess.run(
        ["ffprobe", "-v", "error", "-show_entries", "stream=start_time", "-of", "csv=p=0",
         str(mp4)],
        capture_output=True, check=True, text=True,
    ).stdout.split()  # fmt: skip
    assert [float(s) for s in starts] == [0.0, 0.0], "streams must both start at MP4 time 0"
    return np.frombuffer(v, np.uint8).reshape(-1, H, W), np.frombuffer(a, np.int16)


@needs_ffmpeg
@pytest.mark.parametrize("mic_start_ms", [37, -90])  # audio starts after / before the video
def test_exported_mp4_has_the_flash_and_the_click_together(
    tmp_path: Path, mic_start_ms: int
) -> None:
    t0 = time.monotonic_ns() + 150_000_000
    event = t0 + 1_204_000_000  # between two frame instants: the flash frame is the nearest
    s = Script(t0_ns=t0, seconds=2.2, event_host_ns=event, mic_start_ns=mic_start_ms * 1_000_000)
    cfg = RecordConfig(out_dir=tmp_path, subject="S", take="sync", backend="standin")
    result = Recorder(StandInCamera(s), StandInMicrophone(s), cfg).run()
    assert result.ok
    r = export_mp4(result.path, tmp_path / "sync.mp4")
    assert r.audio_source == "clock_model" and r.fps == 60.0 and r.collisions == 0
    # MP4 time 0 is the first frame; the microphone started mic_start_ms from there
    assert r.audio_start_s == pytest.approx(mic_start_ms / 1e3, abs=0.002)
    frames, audio = decode(r.path)
    assert len(frames) == r.frames_out
    brightness = frames.reshape(len(frames), -1).mean(axis=1)
    k = int(np.argmax(brightness))
    assert brightness[k] > 200 and np.sort(brightness)[-2] < 60  # one white frame
    t_video = k * FRAME_S
    loud = np.flatnonzero(np.abs(audio.astype(np.int32)) > 8000)
    assert loud.size > 0, "the click is missing from the MP4"
    t_audio = loud[0] / 16_000
    # both at the event's time after the first frame, and together within one frame
    assert t_audio == pytest.approx((event - t0) / 1e9, abs=0.003)
    assert abs(t_audio - t_video) < FRAME_S
    # as long as the video, up to the AAC encoder's last frame (1024 samples)
    assert 0 <= len(audio) / 16_000 - r.duration_s <= 0.065


def test_audio_is_placed_by_the_clock_model_not_the_nominal_rate() -> None:
    """Ten minutes at +300 ppm: the nominal rate would put the end 180 ms off."""
    rate, n_block = 16_000, 160
    model = ClockModel("mic", "sample", 0, 10 * NS_PER_S, 62_500 * (1 + 300e-6), 62_500.0)
    t0 = 10 * NS_PER_S - 50_000_000  # the first video frame: 50 ms before the first sample
    n_blocks = 600 * rate // n_block
    clicks = {1_000: 5, n_blocks - 200: 7}  # block -> sample inside it
    lost = set(range(30_000, 30_100))  # one second lost (an overflow)
    blocks = []
    for b in range(n_blocks):
        if b in lost:
            continue
        x = np.full(n_block, 100, np.int16)
        if b in clicks:
            x[clicks[b]] = 30_000
        blk = AudioBlock(Stamp(0, b, "mic", 0), x, rate, b * n_block, overflow=b == 30_100)
        blocks.append((int(model.to_host(b * n_block)), blk))
    n_out = 601 * rate
    out, source, start_s, missing_s = audio_track(blocks, model, t0, n_out)
    assert source == "clock_model" and start_s == pytest.approx(0.05, abs=1e-6)
    assert missing_s == pytest.approx(1.0, abs=0.001)
    for b, j in clicks.items():
        expect = (model.to_host(b * n_block + j) - t0) * rate / NS_PER_S
        got = int(np.argmax(out[int(expect) - 4000 : int(expect) + 4000])) + int(expect) - 4000
        assert abs(got - expect) <= 1.0
    late = (model.to_host((n_blocks - 200) * n_block + 7) - t0) * rate / NS_PER_S
    nominal = (n_blocks - 200) * n_block + 7 + 0.05 * rate
    assert late - nominal > 0.17 * rate  # what the nominal rate would have got wrong
    # the lost second is silence, not a line drawn across it; before the first sample too
    lo, hi = ((model.to_host(b * n_block) - t0) * rate // NS_PER_S for b in (30_000, 30_100))
    hole = slice(lo + 2, hi - 2)
    assert np.all(out[hole] == 0) and np.all(out[: int(0.05 * rate) - 2] == 0)
    assert np.median(out[int(0.05 * rate) + 10 : 20_000]) == 100


def test_frames_fill_the_constant_rate_grid_by_host_time() -> None:
    period = NS_PER_S / 60
    rng = np.random.default_rng(1)
    k = np.array([0, 1, 2, 4, 5, 6, 9, 10])  # 3, 7 and 8 dropped
    t = (5 * NS_PER_S + k * period + rng.normal(0, 300_000, k.size)).astype(np.int64)
    repeat, collisions, max_err, n_slots = place_frames(t, 60.0)
    assert n_slots == 11 and collisions == 0
    assert repeat.tolist() == [1, 1, 2, 1, 1, 3, 1, 1]  # a drop repeats the frame before it
    assert max_err < 1_500_000
    # two frames in one slot: the second is not shown and counted
    repeat, collisions, _, _ = place_frames(np.array([0, 16_666_667, 18_000_000]), 60.0)
    assert repeat.tolist() == [1, 1, 0] and collisions == 1


def _write_take(path: Path, *, rgb_start_s: float, depth_gap: tuple[float, float]) -> None:
    """4 s of audio; RGB from ``rgb_start_s``; depth with a hole; host time from 100 s."""
    t0 = 100 * NS_PER_S
    info = {"subject": "S", "take": "cov", "backend": "test"}
    img = np.zeros((H, W, 3), np.uint8)
    events: list[tuple[int, str, int]] = []
    events += [(t0 + b * 10_000_000, "a", b) for b in range(400)]
    events += [(t0 + round(i * NS_PER_S / 60), "v", i) for i in range(240)
               if i / 60 >= rgb_start_s]  # fmt: skip
    events += [(t0 + round(j * NS_PER_S / 30), "d", j) for j in range(120)
               if not depth_gap[0] <= j / 30 < depth_gap[1]]  # fmt: skip
    with SessionWriter(path, info) as w:
        w.write_calibration(CameraCalibration(W, H, 80, 80, 48, 32), t0)
        for t, kind, i in sorted(events):
            st = Stamp(t, i, "c", t, t)
            if kind == "v":
                w.write_rgb(VideoFrame(st, W, H, image=img), t)
            elif kind == "d":
                w.write_depth(DepthFrame(st, np.ones((H, W), np.uint16)), t)
            else:
                w.write_audio(AudioBlock(st, np.zeros(160, np.int16), 16_000, i * 160), t)
        w.set_loss({"rgb": {"received": 1, "dropped": {}}})
        w.set_clocks({"audio": ClockModel("m", "sample", 0, t0, 62_500.0, 62_500.0).as_dict()})


def test_inspect_reports_the_share_of_the_take_each_stream_covers(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    take = tmp_path / "cov.mcap"
    _write_take(take, rgb_start_s=1.0, depth_gap=(2.0, 3.0))
    assert main(["inspect", str(take), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["complete"] is True
    assert r["span"]["seconds"] == pytest.approx(3.99, abs=0.01)
    s = r["streams"]
    assert s["/rgb"]["coverage"] == pytest.approx(0.75, abs=0.01)  # started a second late
    assert s["/rgb"]["start_offset_s"] == pytest.approx(1.0, abs=0.01)
    assert s["/depth"]["coverage"] == pytest.approx(0.75, abs=0.02)  # a one-second hole
    assert s["/audio"]["coverage"] == pytest.approx(1.0, abs=0.01)
    assert s["/rgb"]["rate_hz"] == pytest.approx(60.0, abs=0.1)
    assert s["/depth"]["max_step_ms"] == pytest.approx(1033.3, abs=1.0)
    assert r["clocks"]["audio"]["unit"] == "sample" and r["loss"]["rgb"]["written"] == 180
    assert main(["inspect", str(take)]) == 0
    text = capsys.readouterr().out
    assert "complete" in text and "TRUNCATED" not in text
    assert re.search(r"/rgb .* 75\.\d%", text) and re.search(r"/depth .* 75\.\d%", text)
    assert "clocks (avrig.clocks)" in text and "loss (avrig.loss)" in text


def test_inspect_says_a_truncated_take_is_truncated_and_recover_fixes_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    whole = tmp_path / "whole.mcap"
    _write_take(whole, rgb_start_s=0.0, depth_gap=(9.0, 9.0))
    cut = tmp_path / "cut.mcap"
    data = whole.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    assert main(["inspect", str(cut)]) == 0
    text = capsys.readouterr().out
    assert "TRUNCATED" in text and f"avrig recover {cut}" in text
    assert main(["recover", str(cut)]) == 0
    assert "recovered" in capsys.readouterr().out
    with SessionReader(cut) as r:
        assert r.complete
    assert (tmp_path / "cut.mcap.orig").stat().st_size == len(data) * 2 // 3


@needs_ffmpeg
def test_export_cli_writes_an_mp4_and_never_overwrites_one(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    take = tmp_path / "cov.mcap"
    _write_take(take, rgb_start_s=1.0, depth_gap=(2.0, 3.0))
    out = tmp_path / "cov.mp4"
    assert main(["export", str(take), "--mp4", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out and out.stat().st_size > 0
    frames, audio = decode(out)
    assert len(frames) == 180 and 0 <= len(audio) / 16_000 - 3.0 <= 0.065
    size = out.stat().st_size
    assert main(["export", str(take), "--mp4", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err and out.stat().st_size == size
    with pytest.raises(ExportError, match="already exists"):
        export_mp4(take, out)


def test_export_without_ffmpeg_says_how_to_install_it(tmp_path: Path) -> None:
    take = tmp_path / "cov.mcap"
    _write_take(take, rgb_start_s=0.0, depth_gap=(9.0, 9.0))
    with pytest.raises(MissingBackend, match="ffmpeg") as e:
        export_mp4(take, tmp_path / "x.mp4", ExportConfig(ffmpeg="avrig-no-such-ffmpeg"))
    assert "sudo apt-get install ffmpeg" in (e.value.hint or "")
    assert not (tmp_path / "x.mp4").exists()


def test_a_truncated_take_still_exports(tmp_path: Path) -> None:
    if shutil.which("ffmpeg") is None:
        pytest.skip("needs ffmpeg")
    whole = tmp_path / "whole.mcap"
    _write_take(whole, rgb_start_s=0.0, depth_gap=(9.0, 9.0))
    data = whole.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SessionTruncatedWarning)
        r = export_mp4(cut, tmp_path / "cut.mp4")
    # the clock record is written at the end, so the cut take places audio by its log times
    assert 0 < r.frames_in < 240 and r.audio_source == "log_times"


def test_recover_leaves_a_complete_take_alone_unless_forced(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    take = tmp_path / "whole.mcap"
    _write_take(take, rgb_start_s=0.0, depth_gap=(9.0, 9.0))
    before = take.read_bytes()
    with SessionReader(take) as r:
        n_chunks = r.chunk_count
        n_msgs = sum(1 for _ in r.raw_messages())
    assert main(["recover", str(take)]) == 0
    out = capsys.readouterr().out
    assert "is complete" in out and "Nothing to recover" in out and "--force" in out
    assert f"{n_msgs} messages in {n_chunks} chunks" in out
    assert take.read_bytes() == before and not (tmp_path / "whole.mcap.orig").exists()
    assert main(["recover", str(take), "--force"]) == 0
    assert "recovered" in capsys.readouterr().out
    assert (tmp_path / "whole.mcap.orig").read_bytes() == before


def test_recover_rewrites_a_complete_take_with_a_damaged_chunk(tmp_path: Path) -> None:
    from sync.session_reader import recover

    take = tmp_path / "whole.mcap"
    _write_take(take, rgb_start_s=0.0, depth_gap=(9.0, 9.0))
    with SessionReader(take) as r:
        ref = r._scan.chunks[1]
        n_chunks = r.chunk_count
    data = bytearray(take.read_bytes())
    data[ref.data_offset + ref.data_len // 2] ^= 0xFF  # inside its compressed records
    take.write_bytes(bytes(data))
    report = recover(take, tmp_path / "fixed.mcap")
    assert report.rewritten and report.chunks_damaged == 1
    assert report.chunks_read == n_chunks - 1


def test_export_refuses_a_truncated_take_and_points_at_recover(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    whole = tmp_path / "whole.mcap"
    _write_take(whole, rgb_start_s=0.0, depth_gap=(9.0, 9.0))
    data = whole.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    assert main(["export", str(cut), "--mp4", str(tmp_path / "cut.mp4")]) == 2
    err = capsys.readouterr().err
    assert "truncated" in err and f"avrig recover {cut}" in err and "--allow-truncated" in err
    assert not (tmp_path / "cut.mp4").exists()
    if shutil.which("ffmpeg") is None:
        return
    args = ["export", str(cut), "--mp4", str(tmp_path / "cut.mp4"), "--allow-truncated"]
    assert main(args) == 0
    assert "WARNING" in capsys.readouterr().out and (tmp_path / "cut.mp4").stat().st_size > 0


def test_inspect_counts_labels_per_camera_session(tmp_path: Path) -> None:
    from avrig.commands import inspect
    from fitting.labels import FrameLabel, LabelsWriter, labels_path

    take = tmp_path / "take0.mcap"
    w = LabelsWriter(labels_path(take), {"source": "test", "rig": "r", "landmark_source": "x"})
    for i in range(12):  # 8 frames before a camera reset (all trusted), 4 after (1 trusted)
        w.write(FrameLabel(t_host_ns=1_000 * (i + 1), rgb_seq=i % 8, rgb_segment=i // 8,
                           blendshapes=np.zeros(52, np.float32), head_pose=np.zeros(6),
                           landmarks_px=np.zeros((68, 2)), trusted=i < 9, source="test"))  # fmt: skip
    w.close()
    s = inspect.labels_summary(take)
    assert s is not None and (s["frames"], s["trusted"]) == (12, 9)
    assert s["segments"] == {"0": {"frames": 8, "trusted": 8}, "1": {"frames": 4, "trusted": 1}}
    assert "per camera session: 0: 8 of 8 trusted, 1: 1 of 4 trusted" in inspect.format_labels(s)
