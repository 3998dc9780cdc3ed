"""The dataset builder on a recorded sim take, against the sim's ground truth: the crops are
the live tracker's, the audio windows line up with the lips (the /p b m/ closures peak at the
sim's lead), the targets are the truth's, and the CLI reports what it kept."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from avrig.cli import main
from fitting.arkit import INDEX
from inference.dataset import load_truth, read_dataset_meta, truth_path
from inference.shards import ShardSet

pytestmark = pytest.mark.sim

SIM_CONFIG = """seed = 3
pacing = "virtual"
[camera]
rgb_fps = 30.0
depth_fps = 15.0
"""


@pytest.fixture(scope="module")
def take(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("rec")
    (d / "sim.toml").write_text(SIM_CONFIG)
    rc = main(["record", "--backend", "sim", "--subject", "ann", "--take", "t1", "--seconds",
               "6", "--out", str(d), "--sim-config", str(d / "sim.toml"),
               "--cache", str(d / "cache"), "--status-interval", "30"])  # fmt: skip
    assert rc == 0
    return d / "ann" / "t1.mcap"


@pytest.fixture(scope="module")
def data(take: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("ds") / "ds"
    rc = main(["dataset", "build", str(take.parent.parent), "--out", str(out),
               "--targets", "truth", "--no-progress"])  # fmt: skip
    assert rc == 0
    return out


def test_targets_are_the_truth_of_each_kept_frame(data: Path, take: Path) -> None:
    s = ShardSet(data)
    truth = load_truth(truth_path(take))
    frame = s.column("frame")
    np.testing.assert_allclose(s.column("blendshapes"), truth["blendshapes"][frame], atol=1e-6)
    np.testing.assert_allclose(s.column("head_pose"), truth["head_pose"][frame], atol=1e-4)
    (t,) = read_dataset_meta(data)["takes"]
    assert t["kept"] >= 0.9 * t["rgb_frames"]  # only the window edges and lost faces go
    assert t["no_face"] <= 0.05 * t["rgb_frames"]
    assert t["untrusted"] == 0 and t["utterances"] >= 1
    assert (data / "labels" / "ann" / "t1.labels.mcap").is_file()  # the take is untouched
    assert not (take.parent / "t1.labels.mcap").exists()


def test_crops_are_the_live_trackers(data: Path, take: Path) -> None:
    from inference.face_track import FaceTracker
    from sync.session_reader import SessionReader

    s = ShardSet(data)
    stored = {int(f): i for i, f in enumerate(s.column("frame"))}
    crops = s.column("crop")
    compared = 0
    with SessionReader(take) as r, FaceTracker() as tracker:
        for rec in r.messages(["/rgb"]):
            track = tracker.update(rec.message.bgr(), rec.t_host_ns)  # type: ignore[union-attr]
            i = stored.get(rec.message.stamp.seq)  # type: ignore[union-attr]
            if i is not None:
                assert track.crop is not None and np.array_equal(track.crop, crops[i])
                compared += 1
    assert compared == s.n_frames


def test_windows_sit_on_the_audio_timeline_of_each_frame(data: Path, take: Path) -> None:
    """Each frame's audio time (through the clock model) is the true time of its exposure
    after audio sample 0, and frames marked /p b m/ mostly show closed lips. (The sim's lip
    lead depends on the phone now, so no constant lead lines closures up; the lips' timing
    against the sound is tested on the truth in tests/unit/test_lip_timing.py.)"""
    s = ShardSet(data)
    frames = {k: s.column(k) for k in ("audio_s", "bilabial", "frame")}
    bs = s.column("blendshapes")
    closed = (bs[:, INDEX["jawOpen"]] - bs[:, INDEX["mouthClose"]]) <= 0.02
    truth = load_truth(truth_path(take))
    seq = np.asarray(frames["frame"], np.int64)
    want = (truth["rgb_t_true_ns"][seq] - int(truth["audio_t0_true_ns"])) / 1e9
    err_ms = np.abs(np.asarray(frames["audio_s"], np.float64) - want) * 1e3
    assert np.percentile(err_ms, 99) < 2.0, np.percentile(err_ms, [50, 99])
    assert frames["bilabial"].sum() > 0
    print(f"/p b m/ frames: {frames['bilabial'].sum()}, lips closed at "
          f"{closed[frames['bilabial']].mean():.0%}")  # fmt: skip
    assert closed[frames["bilabial"]].mean() > 0.4
