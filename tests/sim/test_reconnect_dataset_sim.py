"""Issue #17 downstream of the recorder: a rendered sim take in which the camera resets (its
sequence numbers start again at 0) and the microphone is unplugged, at +-300 ppm drift,
labelled by the labeller and built into a dataset.

The RGB sequence numbers of the two camera sessions collide, so a frame is keyed by its log
time or its (clock segment, sequence number). Asserted against the sim's truth: every RGB
frame of both sessions is labelled once under its own key, appears once in the dataset with
its own label and with the audio window of its own exposure (p99 within 0.25 ms of the
truth on both sides of each break), and the dataset holds exactly the recorded frames less
those it says it left out and why.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from avrig.cli import main
from fitting.labels import labels_path, read_labels
from inference.dataset import load_truth, read_dataset_meta, truth_path
from inference.shards import ShardSet
from sync.session_reader import SessionReader

pytestmark = pytest.mark.sim

RESET_AT_S, UNPLUG_AT_S = 1.2, 2.6
SIM_CONFIG = f"""seed = 21
pacing = "virtual"
[camera]
rgb_fps = 30.0
depth_fps = 15.0
drift_ppm = 300.0
reset_at_s = {RESET_AT_S}
reset_outage_s = 0.5
[mic]
drift_ppm = -300.0
unplug_at_s = {UNPLUG_AT_S}
unplug_s = 0.4
"""
LEFT_OUT = ("no_face", "no_label", "audio_outside", "audio_missing")


@pytest.fixture(scope="module")
def take(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("rec")
    (d / "sim.toml").write_text(SIM_CONFIG)
    rc = main(["record", "--backend", "sim", "--subject", "ann", "--take", "t1", "--seconds",
               "4", "--out", str(d), "--sim-config", str(d / "sim.toml"),
               "--cache", str(d / "cache"), "--status-interval", "30"])  # fmt: skip
    assert rc == 0
    path = d / "ann" / "t1.mcap"
    rc = main(["label", str(path), "--rig", "generic", "--landmarks", "none",
               "--accept-av-offset"])  # fmt: skip
    assert rc == 0
    return path


@pytest.fixture(scope="module")
def frames(take: Path) -> Any:
    with SessionReader(take) as r:
        return r.take_frames("rgb")


def _build(take: Path, out: Path, targets: str) -> Path:
    rc = main(["dataset", "build", str(take), "--out", str(out), "--targets", targets,
               "--no-progress"])  # fmt: skip
    assert rc == 0
    return out


@pytest.fixture(scope="module")
def data(take: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _build(take, tmp_path_factory.mktemp("ds") / "ds", "labels")


def _truth_rows(truth: dict[str, Any], segment: Any, seq: Any) -> np.ndarray:
    """Rows of the truth's exposure grid of frames given by (camera session, device seq)."""
    from inference.dataset import truth_rows

    key = truth_rows(truth)
    return np.array([key[(int(s), int(q))] for s, q in zip(segment, seq, strict=True)])


def test_the_take_has_two_camera_sessions_whose_sequence_numbers_collide(frames: Any) -> None:
    assert sorted(set(frames.segment.tolist())) == [0, 1]
    pairs = set(zip(frames.segment.tolist(), frames.seq.tolist(), strict=True))
    assert len(set(frames.seq.tolist())) < len(frames) == len(pairs)  # seq alone is no key
    assert len(set(frames.frame.tolist())) == len(frames)
    assert np.all(np.diff(frames.frame) > 0)


def test_every_frame_of_both_sessions_is_labelled_once_under_its_own_key(
    take: Path, frames: Any
) -> None:
    lab = read_labels(labels_path(take))
    assert lab.t_host_ns.tolist() == frames.log_ns.tolist()
    assert lab.rgb_segment.tolist() == frames.segment.tolist()
    assert lab.rgb_seq.tolist() == frames.seq.tolist()


def test_the_dataset_holds_every_frame_once_with_its_own_label(
    data: Path, take: Path, frames: Any
) -> None:
    s = ShardSet(data)
    (st,) = read_dataset_meta(data)["takes"]
    # no silent loss: the recorded frames, less those left out for a stated reason
    assert st["rgb_frames"] == len(frames)
    assert st["no_label"] == 0  # the labeller labelled every frame of both sessions
    assert s.n_frames == st["kept"] == len(frames) - sum(st[k] for k in LEFT_OUT)
    t_log = s.column("t_host_ns")
    assert len(set(t_log.tolist())) == s.n_frames  # each frame once
    rows = np.array([frames.by_log_time()[int(t)] for t in t_log])
    np.testing.assert_array_equal(s.column("frame"), frames.frame[rows])
    # the second session too: all but what the stated reasons cost (the unplug falls in it)
    kept_1 = int((frames.segment[rows] == 1).sum())
    assert kept_1 >= int((frames.segment == 1).sum()) - sum(st[k] for k in LEFT_OUT) > 0
    lab = read_labels(labels_path(take))
    li = [lab.row_of()[int(t)] for t in t_log]
    np.testing.assert_allclose(s.column("blendshapes"), lab.blendshapes[li], atol=1e-6)
    np.testing.assert_allclose(s.column("head_pose"), lab.head_pose[li], atol=1e-4)


def test_each_frame_has_the_audio_window_of_its_own_exposure(
    data: Path, take: Path, frames: Any
) -> None:
    """A row's audio time (seconds after the take's audio sample 0, through the models) is
    the true time of its frame's exposure after the first microphone session's sample 0:
    within 0.25 ms at the 99th percentile before the reset, between the breaks and after
    the unplug."""
    s = ShardSet(data)
    truth = load_truth(truth_path(take))
    rows = np.array([frames.by_log_time()[int(t)] for t in s.column("t_host_ns")])
    grid = _truth_rows(truth, frames.segment[rows], frames.seq[rows])
    want_s = (truth["rgb_t_true_ns"][grid] - int(truth["audio_session_t0_true_ns"][0])) / 1e9
    err_ms = np.abs(s.column("audio_s") - want_s) * 1e3
    t_s = (truth["rgb_t_true_ns"][grid] - int(truth["perf_t0_true_ns"])) / 1e9
    for lo, hi in ((0, RESET_AT_S), (RESET_AT_S, UNPLUG_AT_S), (UNPLUG_AT_S, 99)):
        side = err_ms[(t_s >= lo) & (t_s < hi)]
        assert len(side) >= 10, (lo, len(side))
        assert np.percentile(side, 99) < 0.25, (lo, np.percentile(side, [50, 99]))


def test_truth_targets_are_each_frames_own(take: Path, frames: Any, tmp_path: Path) -> None:
    out = _build(take, tmp_path / "ds", "truth")
    s = ShardSet(out)
    truth = load_truth(truth_path(take))
    rows = np.array([frames.by_log_time()[int(t)] for t in s.column("t_host_ns")])
    assert len(set(rows.tolist())) == s.n_frames
    assert set(frames.segment[rows].tolist()) == {0, 1}
    grid = _truth_rows(truth, frames.segment[rows], frames.seq[rows])
    np.testing.assert_allclose(s.column("blendshapes"), truth["blendshapes"][grid], atol=1e-6)
    (st,) = read_dataset_meta(out)["takes"]
    assert st["no_label"] == 0 and s.n_frames == len(frames) - sum(st[k] for k in LEFT_OUT)
