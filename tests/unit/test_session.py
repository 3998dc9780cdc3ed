"""The session file: round trip, chunking, truncation and recovery, disk full, kill -9, and a
take read by the mcap library and Foxglove's schemas alone."""

from __future__ import annotations

import errno
import io
import json
import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from capture.messages import (
    NS_PER_S,
    AudioBlock,
    CameraCalibration,
    DepthFrame,
    DeviceInfo,
    Stamp,
    VideoFrame,
)
from sync.session import (
    SessionFormatError,
    SessionReader,
    SessionTruncatedWarning,
    SessionWriteError,
    SessionWriter,
    WriterConfig,
    recover,
    take_path,
)
from tests.fakes import FullDisk

REPO = Path(__file__).resolve().parents[2]
T0_NS = 5_000 * NS_PER_S  # host time of the first frame
DEV0_NS = 123_456_789  # device time of the first frame
FRAME_NS = 33_333_333
RATE_HZ = 16_000
BLOCK = 160
CAL = CameraCalibration(64, 48, 55.5, 56.0, 31.7, 23.9, (0.1, -0.02, 0.0, 0.0, 0.001))


def _image(i: int) -> np.ndarray:
    """A smooth test picture that JPEG keeps well, different per frame."""
    y, x = np.mgrid[0:48, 0:64]
    img = np.stack([x * 3 + i // 2, y * 5, (x + y) * 2 + i // 3], axis=-1)
    return img.astype(np.uint8)


def write_take(
    path: Path,
    seconds: float,
    *,
    skip_rgb_seqs: frozenset[int] = frozenset(),
    skip_audio_blocks: frozenset[int] = frozenset(),
    config: WriterConfig | None = None,
) -> dict[str, list]:
    """A synthetic take: 30 fps RGB (half given as JPEG, half as images) and depth, 16 kHz
    audio in 10 ms blocks; returns what was written, for comparison."""
    n_frames = int(seconds * 30)
    n_blocks = int(seconds * RATE_HZ / BLOCK)
    rng = np.random.default_rng(7)
    out: dict[str, list] = {"rgb": [], "depth": [], "audio": []}
    events = []
    for i in range(n_frames):
        events.append((T0_NS + i * FRAME_NS, "v", i))
    for b in range(n_blocks):
        events.append((T0_NS + b * BLOCK * NS_PER_S // RATE_HZ, "a", b))
    events.sort()
    info = {
        "subject": "alice",
        "take": "t01",
        "backend": "sim",
        "devices": [DeviceInfo("sim", "camera", "S1"), DeviceInfo("sim", "mic")],
    }
    with SessionWriter(path, info, config) as w:
        w.write_calibration(CAL, T0_NS)
        for t, kind, i in events:
            if kind == "v":
                if i in skip_rgb_seqs:
                    continue
                stamp = Stamp(DEV0_NS + i * FRAME_NS, i, "sim:camera", t + 2_000_000)
                img = _image(i)
                if i % 2:
                    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
                    assert ok
                    frame = VideoFrame(stamp, 64, 48, jpeg=buf.tobytes())
                else:
                    frame = VideoFrame(stamp, 64, 48, image=img)
                w.write_rgb(frame, t)
                depth = rng.integers(0, 5000, (24, 32), dtype=np.uint16)
                w.write_depth(DepthFrame(stamp, depth), t)
                out["rgb"].append((t, stamp, img, frame.jpeg))
                out["depth"].append((t, stamp, depth))
            else:
                if i in skip_audio_blocks:
                    continue
                samples = rng.integers(-20000, 20000, BLOCK, dtype=np.int16)
                stamp = Stamp(i * BLOCK * NS_PER_S // RATE_HZ, i, "sim:mic", t + 5_000_000)
                w.write_audio(AudioBlock(stamp, samples, RATE_HZ, i * BLOCK), t)
                out["audio"].append((t, stamp, samples))
        w.set_clocks({"audio": {"offset_ns": 42, "drift_ppm": -3.5}})
        w.set_loss({"rgb": {"received": n_frames, "dropped": {"queue_full": 0}}})
    return out


@pytest.fixture(scope="module")
def take(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, list]]:
    path = take_path(tmp_path_factory.mktemp("takes"), "alice", "t01")
    return path, write_take(path, 3.0)


def test_round_trip_keeps_every_sample_time_and_stamp(take: tuple[Path, dict]) -> None:
    path, written = take
    with SessionReader(path) as r:
        assert r.complete
        got: dict[str, list] = {"/rgb": [], "/depth": [], "/audio": []}
        for rec in r.messages(["/rgb", "/depth", "/audio"]):
            got[rec.topic].append(rec)
        assert len(got["/rgb"]) == len(written["rgb"]) == 90
        assert len(got["/audio"]) == len(written["audio"]) == 300
        for rec, (t, stamp, img, jpeg) in zip(got["/rgb"], written["rgb"], strict=True):
            f = rec.message
            assert isinstance(f, VideoFrame)
            assert rec.t_host_ns == t and f.stamp.t_host_ns == t
            assert (f.stamp.t_device_ns, f.stamp.seq, f.stamp.clock_id) == (
                stamp.t_device_ns,
                stamp.seq,
                stamp.clock_id,
            )
            if jpeg is not None:
                assert f.jpeg == jpeg  # a device's JPEG is stored as it came
            err = np.abs(f.bgr().astype(int) - img.astype(int)).mean()
            assert err < 4.0, f"JPEG of frame {stamp.seq} off by {err:.1f} grey levels on average"
        for rec, (t, stamp, depth) in zip(got["/depth"], written["depth"], strict=True):
            assert isinstance(rec.message, DepthFrame)
            assert rec.t_host_ns == t and rec.message.stamp.seq == stamp.seq
            np.testing.assert_array_equal(rec.message.depth_mm, depth)
        for rec, (t, stamp, samples) in zip(got["/audio"], written["audio"], strict=True):
            b = rec.message
            assert isinstance(b, AudioBlock)
            assert rec.t_host_ns == t and b.first_sample == stamp.seq * BLOCK
            assert b.rate_hz == RATE_HZ and b.stamp.clock_id == "sim:mic"
            np.testing.assert_array_equal(b.samples, samples)


def test_metadata_round_trip(take: tuple[Path, dict]) -> None:
    path, _ = take
    with SessionReader(path) as r:
        info = r.info
    assert (info.subject, info.take, info.backend) == ("alice", "t01", "sim")
    assert [d["name"] for d in info.devices] == ["camera", "mic"]
    assert info.session["software_version"] and info.session["started_utc"].endswith("+00:00")
    assert info.clocks == {"audio": {"offset_ns": 42, "drift_ppm": -3.5}}
    assert info.loss["rgb"] == {"received": 90, "dropped": {"queue_full": 0}, "written": 90}
    assert info.loss["audio"]["written"] == 300
    assert info.calibration == CAL


def test_chunks_span_under_one_second_and_messages_come_in_time_order(
    take: tuple[Path, dict],
) -> None:
    path, _ = take
    with SessionReader(path) as r:
        s = r.summary()
        times = [rec.t_host_ns for rec in r.messages()]
    assert s.chunks >= 3  # 3 s of take
    assert s.max_chunk_span_ns < NS_PER_S
    assert times == sorted(times)


def test_time_range_returns_exactly_the_messages_inside(take: tuple[Path, dict]) -> None:
    path, _ = take
    lo, hi = T0_NS + 1_234_000_000, T0_NS + 2_100_000_000
    with SessionReader(path) as r:
        everything = [(m.topic, m.t_host_ns) for m in r.messages()]
        ranged = [(m.topic, m.t_host_ns) for m in r.messages(start_ns=lo, end_ns=hi)]
        rgb_only = [m.topic for m in r.messages(["/rgb"], lo, hi)]
    assert ranged == [(tp, t) for tp, t in everything if lo <= t < hi]
    assert set(rgb_only) == {"/rgb"} and len(rgb_only) == sum(1 for tp, _ in ranged if tp == "/rgb")


def test_summary_counts_rates_and_gaps(tmp_path: Path) -> None:
    path = tmp_path / "gaps.mcap"
    write_take(path, 2.0, skip_rgb_seqs=frozenset({10, 11, 12}), skip_audio_blocks=frozenset({50}))
    with SessionReader(path) as r:
        s = r.summary()
    rgb, audio = s.streams["/rgb"], s.streams["/audio"]
    assert rgb.count == 57 and rgb.seq_gaps == 3
    assert rgb.max_gap_ns == 4 * FRAME_NS
    assert rgb.rate_hz == pytest.approx(56 / (59 * FRAME_NS / NS_PER_S))
    assert audio.count == 199 and audio.seq_gaps == 1 and audio.sample_gaps == BLOCK
    assert audio.sample_rate_hz == pytest.approx(RATE_HZ, rel=0.01)
    assert "/rgb" in s.format() and "seq gaps 3" in s.format()


def _truncated_copy(src: Path, dst: Path, keep_bytes: int) -> None:
    dst.write_bytes(src.read_bytes()[:keep_bytes])


def test_truncated_file_reads_up_to_its_last_complete_chunk_and_recovers(
    take: tuple[Path, dict], tmp_path: Path
) -> None:
    path, _ = take
    size = path.stat().st_size
    cut = tmp_path / "cut.mcap"
    _truncated_copy(path, cut, int(size * 0.7))  # inside the data section, mid-chunk
    with pytest.warns(SessionTruncatedWarning, match="no footer"):
        r = SessionReader(cut)
    with r:
        assert not r.complete
        partial = [(m.topic, m.t_host_ns) for m in r.messages()]
        assert r.info.subject == "alice"  # the session record is written first
    with SessionReader(path) as full:
        everything = [(m.topic, m.t_host_ns) for m in full.messages()]
    assert 0 < len(partial) < len(everything)
    assert set(partial) <= set(everything)
    # whole chunks survive: everything up to the last recovered time is there
    last = max(t for _, t in partial)
    assert len([m for m in everything if m[1] <= last - NS_PER_S]) <= len(partial)

    report = recover(cut)
    assert report.backup_path is not None and report.backup_path.exists()
    assert report.messages == len(partial) and report.bytes_dropped > 0
    with warnings.catch_warnings():
        warnings.simplefilter("error", SessionTruncatedWarning)
        with SessionReader(cut) as rec:
            assert rec.complete
            assert [(m.topic, m.t_host_ns) for m in rec.messages()] == partial
            assert rec.info.calibration == CAL


def test_not_a_take_gives_our_error_with_a_hint(tmp_path: Path) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"hello, this is not an MCAP file at all" * 10)
    with pytest.raises(SessionFormatError, match="not an MCAP file") as e:
        SessionReader(bad)
    assert e.value.hint
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(SessionFormatError, match="empty"):
        SessionReader(empty)


def test_an_mcap_without_avrig_metadata_is_refused(tmp_path: Path) -> None:
    from mcap.writer import Writer

    p = tmp_path / "other.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start()
        w.finish()
    with SessionReader(p) as r, pytest.raises(SessionFormatError, match=r"avrig\.session"):
        _ = r.info


def test_writer_refuses_to_overwrite_a_take(take: tuple[Path, dict]) -> None:
    path, _ = take
    with pytest.raises(SessionWriteError, match="already exists"):
        SessionWriter(path, {"subject": "alice", "take": "t01", "backend": "sim"})


def test_take_path_and_config_validation(tmp_path: Path) -> None:
    assert take_path(tmp_path, "bob", "take_3") == tmp_path / "bob" / "take_3.mcap"
    with pytest.raises(ValueError, match="subject"):
        take_path(tmp_path, "../etc", "t")
    with pytest.raises(ValueError, match="chunk_span_ns"):
        WriterConfig(chunk_span_ns=2 * NS_PER_S)
    with pytest.raises(ValueError, match="jpeg_quality"):
        WriterConfig(jpeg_quality=0)


def test_disk_full_raises_our_error_and_keeps_the_written_chunks(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "full.mcap"
    monkeypatch.setattr(
        SessionWriter, "_open_file", lambda self, p: io.BufferedWriter(FullDisk(p, 120_000))
    )
    with pytest.raises(SessionWriteError, match="disk full") as e:
        write_take(path, 10.0)
    assert e.value.errno == errno.ENOSPC and "recover" in (e.value.hint or "")
    assert 0 < path.stat().st_size <= 120_000
    with pytest.warns(SessionTruncatedWarning):
        r = SessionReader(path)
    with r:
        kept = list(r.messages(["/rgb"]))
    assert len(kept) > 0  # the chunks before the disk filled
    report = recover(path, tmp_path / "fixed.mcap")
    assert report.messages > 0 and report.chunks_damaged == 0


def test_take_opens_with_mcap_and_foxglove_schemas_alone(take: tuple[Path, dict]) -> None:
    """No avrig import: a user with only `pip install mcap mcap-protobuf-support` reads it."""
    path, written = take
    script = r"""
import json, sys
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
import google.protobuf

out = {"counts": {}, "first": {}}
with open(sys.argv[1], "rb") as f:
    reader = make_reader(f, decoder_factories=[DecoderFactory()])
    meta = {m.name: m.metadata for m in reader.iter_metadata()}
    for schema, channel, message, pb in reader.iter_decoded_messages():
        t = channel.topic
        out["counts"][t] = out["counts"].get(t, 0) + 1
        if t in out["first"]:
            continue
        ts = pb.timestamp.seconds * 10**9 + pb.timestamp.nanos
        d = {"schema": schema.name, "log_time": message.log_time, "timestamp": ts,
             "publish_time": message.publish_time, "sequence": message.sequence}
        if t == "/rgb":
            d.update(format=pb.format, jpeg_soi=pb.data[:2].hex())
        elif t == "/depth":
            d.update(encoding=pb.encoding, width=pb.width, height=pb.height, step=pb.step,
                     first_mm=int.from_bytes(pb.data[:2], "little"))
        elif t == "/audio":
            d.update(rate_hz=pb.rate_hz, first_sample=pb.first_sample, n=len(pb.samples) // 2,
                     first_value=int.from_bytes(pb.samples[:2], "little", signed=True),
                     encoding=pb.encoding)
        elif t == "/calibration":
            d.update(K=list(pb.K), width=pb.width)
        out["first"][t] = d
out["session_subject"] = meta["avrig.session"]["subject"]
out["clocks"] = json.loads(meta["avrig.clocks"]["audio"])
out["avrig_loaded"] = sorted(m for m in sys.modules if m.split(".")[0] in ("avrig", "capture", "sync"))
print(json.dumps(out))
"""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    res = subprocess.run(
        [sys.executable, "-I", "-c", script, str(path)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd="/",
        env=env,
    )
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["avrig_loaded"] == []
    assert out["counts"] == {"/calibration": 1, "/rgb": 90, "/depth": 90, "/audio": 300}
    rgb, depth, audio = out["first"]["/rgb"], out["first"]["/depth"], out["first"]["/audio"]
    assert rgb["schema"] == "foxglove.CompressedImage" and rgb["format"] == "jpeg"
    assert rgb["jpeg_soi"] == "ffd8"
    assert rgb["log_time"] == rgb["timestamp"] == T0_NS
    assert rgb["publish_time"] == DEV0_NS and rgb["sequence"] == 0
    assert depth["schema"] == "foxglove.RawImage"
    assert (depth["encoding"], depth["width"], depth["height"], depth["step"]) == (
        "16UC1",
        32,
        24,
        64,
    )
    assert depth["first_mm"] == int(written["depth"][0][2][0, 0])
    assert audio["schema"] == "avrig.AudioBlock" and audio["encoding"] == "pcm-s16le"
    assert (audio["rate_hz"], audio["first_sample"], audio["n"]) == (RATE_HZ, 0, BLOCK)
    assert audio["first_value"] == int(written["audio"][0][2][0])
    assert audio["log_time"] == audio["timestamp"] == T0_NS
    assert out["first"]["/calibration"]["K"][0] == CAL.fx
    assert out["session_subject"] == "alice"
    assert out["clocks"] == {"offset_ns": 42, "drift_ppm": -3.5}


_KILL_WRITER = r"""
import sys, time
import numpy as np
from capture.messages import AudioBlock, DepthFrame, Stamp, VideoFrame
from sync.session import SessionWriter

rng = np.random.default_rng(1)
img = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
w = SessionWriter(sys.argv[1], {"subject": "k", "take": "k", "backend": "sim"})
t_start = time.monotonic_ns()
i = 0
while True:  # until SIGKILL: 30 fps video + depth, 100 blocks/s audio, real time
    t = time.monotonic_ns()
    s = Stamp(t - t_start, i, "sim:camera", t)
    w.write_rgb(VideoFrame(s, 160, 120, image=img), t)
    w.write_depth(DepthFrame(s, np.full((60, 80), i % 4000, np.uint16)), t)
    for k in range(3):
        a = Stamp(t - t_start, 3 * i + k, "sim:mic", t)
        w.write_audio(AudioBlock(a, np.zeros(160, np.int16), 16000, (3 * i + k) * 160), t)
    print(t, flush=True)
    i += 1
    time.sleep(max(0.0, (t_start + i * 33_333_333 - time.monotonic_ns()) / 1e9))
"""


def test_kill_9_loses_at_most_one_second(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", _KILL_WRITER, str(path)],
        stdout=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )
    assert proc.stdout is not None
    first = last = None
    try:
        for line in proc.stdout:
            last = int(line)
            first = first or last
            if last - first >= 3 * NS_PER_S:
                break
        proc.send_signal(signal.SIGKILL)
        rest = proc.stdout.read()  # anything written before the kill landed
        for line in rest.split():
            last = int(line)
    finally:
        proc.kill()
        proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL
    assert first is not None and last is not None
    report = recover(path, tmp_path / "recovered.mcap")
    lost_ns = last - report.last_log_ns
    assert report.messages > 0 and report.chunks_damaged == 0
    assert 0 <= lost_ns <= NS_PER_S, f"lost {lost_ns / 1e6:.0f} ms of log time"
    with SessionReader(report.out_path) as r:
        s = r.summary()
    assert s.streams["/rgb"].seq_gaps == 0 and s.streams["/rgb"].count >= 60
    assert time.monotonic_ns() > last


def test_a_lone_message_reaches_the_file_within_the_chunk_span(tmp_path: Path) -> None:
    """A stream that trickles (or stalls) still gets its chunk written within the span in
    wall time, so a crash then loses nothing of it."""
    path = tmp_path / "trickle.mcap"
    cfg = WriterConfig(chunk_span_ns=200_000_000)
    with SessionWriter(path, {"subject": "s", "take": "t", "backend": "sim"}, cfg) as w:
        block = AudioBlock(Stamp(0, 0, "sim:mic", 0), np.arange(160, dtype=np.int16), RATE_HZ, 0)
        w.write_audio(block, T0_NS)
        time.sleep(0.6)
        with pytest.warns(SessionTruncatedWarning), SessionReader(path) as r:
            got = [m.message for m in r.messages(["/audio"])]
        assert len(got) == 1 and isinstance(got[0], AudioBlock)
        np.testing.assert_array_equal(got[0].samples, block.samples)


def test_concurrent_writers_and_flush(tmp_path: Path) -> None:
    import threading

    path = tmp_path / "threads.mcap"
    with SessionWriter(path, {"subject": "s", "take": "t", "backend": "sim"}) as w:

        def audio() -> None:
            for b in range(200):
                s = Stamp(b, b, "sim:mic", 0)
                w.write_audio(
                    AudioBlock(s, np.zeros(160, np.int16), RATE_HZ, 160 * b), T0_NS + b * 10**7
                )

        def video() -> None:
            for i in range(60):
                s = Stamp(i, i, "sim:camera", 0)
                w.write_depth(DepthFrame(s, np.zeros((4, 4), np.uint16)), T0_NS + i * FRAME_NS)

        threads = [threading.Thread(target=audio), threading.Thread(target=video)]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        w.flush()
        assert w.written["/audio"] == 200 and w.written["/depth"] == 60
        with pytest.warns(SessionTruncatedWarning), SessionReader(path) as r:
            assert r.summary().streams["/audio"].count == 200  # all on disk after flush()
    with SessionReader(path) as r:
        s = r.summary()
    assert s.streams["/audio"].seq_gaps == 0 and s.streams["/depth"].count == 60
