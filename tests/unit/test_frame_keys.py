"""Frames of a take whose camera reset (issue #17): sequence numbers start again at 0 in the
second device session, so a frame is named by its log time or (segment, seq), timed through
its segment's final clock model (``SessionReader.take_frames``), and its labels carry the
segment (old labels files read as segment 0)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from capture.messages import NS_PER_S, Stamp, VideoFrame
from fitting.labels import FrameLabel, LabelsWriter, labels_path, read_labels
from sync.clock import ClockModel, ClockSegment
from sync.session_reader import SessionReader
from sync.session_schema import SessionFormatError
from sync.session_writer import SessionWriter
from tests.unit.test_dataset import face  # noqa: F401  (the fixture)

T0_NS = 7_000 * NS_PER_S
FRAME_NS = 16_666_667
N0, N1 = 40, 50  # frames of the two sessions
OUTAGE_FRAMES = 90  # 1.5 s at 60 fps
DEV0 = [5_000_000_000, 400_000_000]  # each session's device clock at its first frame
DRIFT = 300e-6


def _true_host(session: int, seq: int) -> int:
    first = 0 if session == 0 else N0 + OUTAGE_FRAMES
    return T0_NS + (first + seq) * FRAME_NS


def _device(session: int, seq: int) -> int:
    return DEV0[session] + round(seq * FRAME_NS / (1 + DRIFT))


def _model(session: int) -> ClockModel:
    return ClockModel("cam", "ns", DEV0[session], _true_host(session, 0), 1 + DRIFT, epoch=session)


def write_take(path: Path, *, online_error_ns: int = 300_000, segments: bool = True) -> None:
    """Two camera sessions, each frame logged ``online_error_ns`` late in its session's first
    10 frames (an online fit warming up); each session's model is exact."""
    img = np.zeros((8, 8, 3), np.uint8)
    segs: list[ClockSegment] = []
    with SessionWriter(path, {"subject": "S", "take": "t", "backend": "test"}) as w:
        for session, n in ((0, N0), (1, N1)):
            logs = []
            for seq in range(n):
                t = _true_host(session, seq) + (online_error_ns if seq < 10 else 0)
                stamp = Stamp(_device(session, seq), seq, "cam", t)
                w.write_rgb(VideoFrame(stamp, 8, 8, image=img), t)
                logs.append(t)
            segs.append(ClockSegment("rgb", session, _model(session), logs[0], logs[-1],
                                     _device(session, 0), _device(session, n - 1), n,
                                     "start" if session == 0 else "device reset"))  # fmt: skip
        w.set_clocks({"rgb": segs[-1].model.as_dict()})
        if segments:
            w.set_segments({"rgb": [s.as_dict() for s in segs]}, [])


def test_take_frames_names_each_frame_by_segment_and_seq_and_times_it_by_its_model(
    tmp_path: Path,
) -> None:
    write_take(tmp_path / "t.mcap")
    with SessionReader(tmp_path / "t.mcap") as r:
        f = r.take_frames("rgb")
    assert len(f) == N0 + N1 and f.by_model.all()
    assert f.segment.tolist() == [0] * N0 + [1] * N1
    assert f.seq.tolist() == list(range(N0)) + list(range(N1))  # they collide
    # the take's frame grid: the second session where its frames fall, the outage a hole
    assert f.frame.tolist() == list(range(N0)) + list(
        range(N0 + OUTAGE_FRAMES, N0 + OUTAGE_FRAMES + N1)
    )
    true = [_true_host(s, q) for s, q in zip(f.segment, f.seq, strict=True)]
    assert np.abs(f.t_host_ns - true).max() <= 1  # the models, not the online log time
    assert np.abs(f.log_ns - true).max() == 300_000
    assert f.by_log_time()[int(f.log_ns[N0])] == N0


def test_a_take_written_before_segments_reads_as_one_with_frames_still_apart(
    tmp_path: Path,
) -> None:
    write_take(tmp_path / "t.mcap", segments=False)
    with SessionReader(tmp_path / "t.mcap") as r:
        f = r.take_frames("rgb")
        with pytest.raises(SessionFormatError, match="rgb or depth"):
            r.take_frames("audio")
    assert f.segment.tolist() == [0] * (N0 + N1)
    # its one stored model is the last session's: it would put the first session's frames
    # seconds away, so they keep their log times; the last session's are mapped
    assert f.by_model.tolist() == [False] * N0 + [True] * N1
    np.testing.assert_array_equal(f.t_host_ns[:N0], f.log_ns[:N0])
    # the frame numbers still tell the two sessions' frames apart (the sequence restarted)
    assert len(set(f.frame.tolist())) == N0 + N1 and np.all(np.diff(f.frame) > 0)
    assert f.frame[N0] == N0 + OUTAGE_FRAMES


def test_labels_carry_the_segment_and_a_label_without_one_reads_as_segment_0(
    tmp_path: Path,
) -> None:
    rng = np.random.default_rng(1)
    out = tmp_path / "t.labels.mcap"
    w = LabelsWriter(out, {"source": "test"})
    keys = [(0, 3, 10), (0, 4, 20), (1, 3, 30), (1, 4, 40)]  # (segment, seq, log time)
    weights = rng.uniform(0, 1, (len(keys), 52)).astype(np.float32)
    for (seg, seq, t), bs in zip(keys, weights, strict=True):
        w.write(FrameLabel(t_host_ns=t, rgb_seq=seq, rgb_segment=seg, blendshapes=bs,
                           head_pose=np.zeros(6), landmarks_px=np.zeros((68, 2)), trusted=True))  # fmt: skip
    w.write(FrameLabel(t_host_ns=50, rgb_seq=9, blendshapes=weights[0], head_pose=np.zeros(6),
                       landmarks_px=np.zeros((68, 2)), trusted=True))  # fmt: skip
    w.close()
    lab = read_labels(out)
    assert lab.rgb_segment.tolist() == [0, 0, 1, 1, 0]
    assert lab.rgb_seq.tolist() == [3, 4, 3, 4, 9]
    row = lab.row_of()
    np.testing.assert_array_equal(lab.blendshapes[row[30]], weights[2])  # its own, not seq 3's


def test_labels_whose_frames_do_not_match_the_take_are_refused(tmp_path: Path, face) -> None:  # type: ignore[no-untyped-def]  # noqa: F811
    """The dataset matches a label by its frame's log time; one naming another sequence
    number there is of another take (or of the take before it was re-recorded)."""
    from inference.dataset import DatasetConfig, DatasetError, build_dataset
    from sync.session import take_path
    from tests.unit.test_dataset import write_labels
    from tests.unit.test_dataset import write_take as write_dataset_take

    image, lms = face
    path = write_dataset_take(take_path(tmp_path, "ann", "t1"), image)
    write_labels(path, lms)
    lab = read_labels(labels_path(path))
    w = LabelsWriter(labels_path(path), {"source": "test"})
    for i in range(len(lab)):  # the same times, the sequence numbers one off
        w.write(FrameLabel(t_host_ns=int(lab.t_host_ns[i]), rgb_seq=int(lab.rgb_seq[i]) + 1,
                           blendshapes=lab.blendshapes[i], head_pose=lab.head_pose[i],
                           landmarks_px=lab.landmarks_px[i], trusted=True))  # fmt: skip
    w.close()
    with pytest.raises(DatasetError, match="labels are of another take") as e:
        build_dataset(DatasetConfig(takes=(path,), out_dir=tmp_path / "ds", progress=False))
    assert "avrig label --force" in (e.value.hint or "")


def test_a_replay_window_opening_after_the_reset_starts_without_an_outage(
    tmp_path: Path,
) -> None:
    """Replayed whole, the take's camera goes away at the reset and comes back with its
    recorded reason; replayed from inside the second session, it is simply there."""
    from capture.errors import DeviceDisconnected
    from sync.replay import SessionReplay

    path = tmp_path / "t.mcap"
    write_take(path)
    with SessionReplay(path, speed=None) as replay, replay.camera as cam:
        seqs = [cam.read(1.0).stamp.seq for _ in range(N0)]
        with pytest.raises(DeviceDisconnected, match="device reset"):
            cam.read(1.0)
        assert cam.reconnect(1.0) == "device reset"
        assert cam.read(1.0).stamp.seq == 0
    assert seqs == list(range(N0))
    start = _true_host(1, 5)
    with SessionReplay(path, speed=None, start_ns=start) as replay, replay.camera as cam:
        assert [cam.read(1.0).stamp.seq for _ in range(3)] == [5, 6, 7]
