"""The dataset builder on hand-made takes: audio windows placed by the clock model, label
validity and clip breaks, crop-normalised landmarks, the causal variant, truth -> labels,
phones -> utterances and bilabial frames, and the errors for unusable takes."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from capture.errors import ConfigError
from capture.messages import AudioBlock, DeviceInfo, Stamp, VideoFrame
from fitting.labels import FrameLabel, LabelsWriter, labels_path, read_labels
from inference.dataset import (
    TRUTH_SOURCE,
    DatasetConfig,
    DatasetError,
    bilabial_frames,
    build_dataset,
    read_dataset_meta,
    truth_to_labels,
    utterance_of,
    utterance_spans,
)
from inference.features import LOG_FLOOR
from inference.shards import ShardSet
from sync.clock import ClockModel
from sync.session import take_path
from sync.session_writer import SessionWriter

FRAME_NS = 33_333_333
T0_NS = 10_000_000_000
N_FRAMES = 60
RATE_HZ = 16_000
BLOCK = 160
# The audio clock: sample 0 is 0.25 s before the first video frame and the sample clock runs
# 300 ppm slow against the host, so ``index / fps`` would put the windows 25 log-mel frames
# (and, by the end, a further ~0.6 ms) off.
AUDIO_T0_NS = T0_NS - 250_000_000
NS_PER_SAMPLE = 62_500 * (1 + 300e-6)
BURST_FRAMES = (15, 30, 45)
UNTRUSTED, UNLABELLED = 20, 40


@pytest.fixture(scope="module")
def face() -> tuple[np.ndarray, np.ndarray]:
    """One rendered face (the sim's default subject, which the Haar detector finds) and its
    68 landmarks in pixels."""
    from sim.config import load_sim_config
    from sim.devices import SimWorld

    world = SimWorld(load_sim_config(None, duration_s=1.0, kind="enrollment"))
    truth = world.truth()
    res = world.make_renderer().render(
        truth["blendshapes"][0], truth["head_pose"][0], 0.0, np.random.default_rng(0)
    )
    return np.ascontiguousarray(res.bgr), truth["landmarks_2d"][0].astype(np.float64)


def _clock() -> ClockModel:
    return ClockModel("test:mic", "sample", 0, AUDIO_T0_NS, NS_PER_SAMPLE, 62_500.0)


def _burst_samples(clock: ClockModel, n_samples: int) -> np.ndarray:
    """Silence (low noise) with a 6 ms noise burst centred on each burst frame's host time."""
    rng = np.random.default_rng(3)
    x = rng.normal(0, 30, n_samples)
    for f in BURST_FRAMES:
        s = round(clock.to_tick(T0_NS + f * FRAME_NS))
        x[s - 48 : s + 48] = rng.normal(0, 12_000, 96)
    return np.clip(x, -32768, 32767).astype(np.int16)


def write_take(
    path: Path,
    image: np.ndarray,
    *,
    audio: bool = True,
    condition: str = "clean",
) -> Path:
    clock = _clock()
    n_samples = int((N_FRAMES * FRAME_NS + 0.5e9) / NS_PER_SAMPLE)
    samples = _burst_samples(clock, n_samples)
    ok, jpg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 92])
    assert ok
    info = {
        "subject": path.parent.name,
        "take": path.stem,
        "backend": "sim",
        "devices": [DeviceInfo("sim", "camera", "S1", details={"condition": condition})],
    }
    events = [(T0_NS + i * FRAME_NS, "v", i) for i in range(N_FRAMES)]
    if audio:
        events += [(clock.to_host(b * BLOCK), "a", b) for b in range(n_samples // BLOCK)]
    events.sort()
    with SessionWriter(path, info) as w:
        for t, kind, i in events:
            if kind == "v":
                stamp = Stamp(i * FRAME_NS, i, "test:camera", t)
                w.write_rgb(
                    VideoFrame(stamp, image.shape[1], image.shape[0], jpeg=jpg.tobytes()), t
                )
            else:
                stamp = Stamp(i, i, "test:mic", t)
                block = samples[i * BLOCK : (i + 1) * BLOCK]
                w.write_audio(AudioBlock(stamp, block, RATE_HZ, i * BLOCK), t)
        clocks = {"rgb": ClockModel("test:camera", "ns", 0, T0_NS, 1.0).as_dict()}
        if audio:
            clocks["audio"] = clock.as_dict()
        w.set_clocks(clocks)
    return path


def write_labels(take: Path, landmarks_px: np.ndarray) -> Path:
    w = LabelsWriter(labels_path(take), {"source": "test"})
    for i in range(N_FRAMES):
        if i == UNLABELLED:
            continue
        bs = np.zeros(52, np.float32)
        bs[17] = i / N_FRAMES  # jawOpen = frame number, to find rows again
        w.write(
            FrameLabel(
                t_host_ns=T0_NS + i * FRAME_NS,
                rgb_seq=i,
                blendshapes=bs,
                head_pose=np.array([0.0, 0.1, 0.0, 5.0, -3.0, 600.0]),
                landmarks_px=landmarks_px,
                trusted=i != UNTRUSTED,
            )
        )
    return w.close()


@pytest.fixture(scope="module")
def take(tmp_path_factory: pytest.TempPathFactory, face) -> Path:
    image, lms = face
    path = write_take(take_path(tmp_path_factory.mktemp("takes"), "ann", "t1"), image)
    write_labels(path, lms)
    return path


@pytest.fixture(scope="module")
def built(take: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("ds") / "ds"
    build_dataset(DatasetConfig(takes=(take,), out_dir=out, progress=False))
    return out


def test_audio_windows_are_placed_by_the_clock_model(built: Path) -> None:
    s = ShardSet(built)
    frame = s.column("frame")
    logmel = s.column("logmel").astype(np.float64)
    energy = logmel.mean(axis=2)  # (rows, 21)
    for f in BURST_FRAMES:
        row = int(np.flatnonzero(frame == f)[0])
        # The burst is at the frame's own time on the audio timeline: the window's current
        # frame (row 10) holds it, 10 rows either side are quiet.
        assert int(np.argmax(energy[row])) == 10
        assert energy[row, 10] > energy[row, [0, 5, 15, 20]].max() + 5.0
    quiet = [int(np.flatnonzero(frame == f)[0]) for f in (8, 23, 38)]
    assert (energy[quiet].max(axis=1) < energy[row, 10] - 5.0).all()
    audio_sample = s.column("audio_sample")
    clock = _clock()
    for f in (10, 30, 50):
        r = int(np.flatnonzero(frame == f)[0])
        assert audio_sample[r] == pytest.approx(clock.to_tick(T0_NS + f * FRAME_NS))


def test_untrusted_frames_are_invalid_and_unlabelled_frames_break_clips(built: Path) -> None:
    s = ShardSet(built)
    frame, valid, clip = s.column("frame"), s.column("valid"), s.column("clip")
    assert valid[frame == UNTRUSTED].tolist() == [0]
    assert (valid[frame != UNTRUSTED] == 7).all()
    assert UNLABELLED not in frame.tolist()
    before, after = clip[frame == UNLABELLED - 1][0], clip[frame == UNLABELLED + 1][0]
    assert before != after
    # The untrusted frame stays inside its clip (the temporal terms mask it, not the clip).
    assert clip[frame == UNTRUSTED - 1][0] == clip[frame == UNTRUSTED + 1][0]
    # jawOpen was set to frame / N: targets belong to their own frame.
    np.testing.assert_allclose(s.column("blendshapes")[:, 17], frame / N_FRAMES, atol=1e-6)


def test_first_and_last_frames_without_a_whole_window_are_left_out(built: Path) -> None:
    meta = read_dataset_meta(built)
    (t,) = meta["takes"]
    # 0.25 s of audio before frame 0: frames from 0 have 10 past log-mel frames; at the end
    # the audio runs 0.5 s past the last frame, so every frame has its 10 future frames.
    assert t["audio_outside"] == 0
    assert t["kept"] == N_FRAMES - 1
    assert t["no_face"] == 0


def test_landmarks_are_normalised_to_the_crop(built: Path, face) -> None:
    lm = ShardSet(built).column("landmarks")
    assert lm.min() > 0.05 and lm.max() < 0.95  # the face is inside its crop with margin
    nose = lm[:, 30]  # iBUG-68 nose tip
    assert abs(float(np.median(nose[:, 0])) - 0.5) < 0.08


def test_causal_context_keeps_frames_up_to_the_end(
    tmp_path: Path, face, tmp_path_factory: pytest.TempPathFactory
) -> None:
    image, lms = face
    path = write_take(take_path(tmp_path, "ann", "short"), image)
    write_labels(path, lms)
    # Cut the audio 20 ms after the last frame: the 100 ms look-ahead is missing there.
    from sync.session_reader import SessionReader

    with SessionReader(path) as r:
        last = max(rec.t_host_ns for rec in r.messages(["/rgb"]))
    cut = take_path(tmp_path, "ann", "cut")
    with SessionReader(path) as r, SessionWriter(cut, dict(r.info.session)) as w:
        for rec in r.messages(["/rgb", "/audio"]):
            if rec.topic == "/rgb":
                w.write_rgb(rec.message, rec.t_host_ns)  # type: ignore[arg-type]
            elif rec.t_host_ns + 10_000_000 < last + 20_000_000:
                w.write_audio(rec.message, rec.t_host_ns)  # type: ignore[arg-type]
        w.set_clocks({"audio": _clock().as_dict()})
    labels_path(cut).write_bytes(labels_path(path).read_bytes())
    both = build_dataset(DatasetConfig(takes=(cut,), out_dir=tmp_path / "both", progress=False))
    causal = build_dataset(
        DatasetConfig(takes=(cut,), out_dir=tmp_path / "causal", context="causal", progress=False)
    )
    assert both.takes[0].audio_outside >= 2
    assert causal.takes[0].audio_outside == 0
    assert causal.n_frames == both.n_frames + both.takes[0].audio_outside
    s = ShardSet(tmp_path / "causal")
    lastrow = s.column("logmel")[-1].astype(np.float64)
    assert np.allclose(lastrow[-1], np.log(LOG_FLOOR), atol=0.01)  # padded future
    assert (lastrow[:11] > np.log(LOG_FLOOR) + 1).all()  # real past


def test_unusable_takes_raise_with_a_hint(tmp_path: Path, face) -> None:
    image, lms = face
    no_audio = write_take(take_path(tmp_path, "ann", "mute"), image, audio=False)
    write_labels(no_audio, lms)
    with pytest.raises(DatasetError, match="no audio") as e:
        build_dataset(DatasetConfig(takes=(no_audio,), out_dir=tmp_path / "a", progress=False))
    assert e.value.hint
    unlabelled = write_take(take_path(tmp_path, "ann", "raw"), image)
    with pytest.raises(DatasetError, match="no labels") as e:
        build_dataset(DatasetConfig(takes=(unlabelled,), out_dir=tmp_path / "b", progress=False))
    assert "avrig label" in (e.value.hint or "")
    with pytest.raises(DatasetError, match="truth"):
        build_dataset(
            DatasetConfig(
                takes=(unlabelled,), out_dir=tmp_path / "c", targets="truth", progress=False
            )
        )
    blank = write_take(take_path(tmp_path, "ann", "blank"), np.full_like(image, 90))
    write_labels(blank, lms)
    with pytest.raises(DatasetError, match="No face found"):
        build_dataset(DatasetConfig(takes=(blank,), out_dir=tmp_path / "d", progress=False))
    assert not (tmp_path / "d").exists()  # a failed build leaves no half dataset behind
    # A good take before the bad one: the missing labels are found before any work.
    with pytest.raises(DatasetError, match="no labels"):
        build_dataset(
            DatasetConfig(takes=(blank, unlabelled), out_dir=tmp_path / "e", progress=False)
        )
    assert not (tmp_path / "e").exists()


def test_split_by_subject(tmp_path: Path, take: Path) -> None:
    s = build_dataset(
        DatasetConfig(takes=(take,), out_dir=tmp_path / "ds", holdout=("ann",), progress=False)
    )
    assert s.held_out_subjects == ("ann",) and s.train_subjects == ()
    assert read_dataset_meta(tmp_path / "ds")["split"]["held_out"] == ["ann"]
    with pytest.raises(ConfigError, match="not among"):
        build_dataset(
            DatasetConfig(takes=(take,), out_dir=tmp_path / "x", holdout=("bob",), progress=False)
        )


def test_truth_to_labels_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    n = 5
    truth = tmp_path / "t.truth.npz"
    np.savez(
        truth,
        rgb_seq=np.arange(n),
        rgb_t_true_ns=np.arange(n) * FRAME_NS + T0_NS,
        rgb_dropped=np.array([False, False, True, False, False]),
        blendshapes=rng.uniform(0, 1, (n, 52)).astype(np.float32),
        head_pose=rng.normal(0, 1, (n, 6)),
        landmarks_2d=rng.uniform(0, 640, (n, 68, 2)).astype(np.float32),
    )
    # recorded log times by (segment, seq); frame 4 is not in the take
    times = {(0, 0): 7, (0, 1): 8, (0, 3): 10}
    out = truth_to_labels(truth, tmp_path / "t.labels.mcap", times)
    lab = read_labels(out)
    assert lab.rgb_seq.tolist() == [0, 1, 3]
    assert lab.t_host_ns.tolist() == [7, 8, 10]
    assert set(lab.source) == {TRUTH_SOURCE} and lab.trusted.all()
    with np.load(truth) as z:
        np.testing.assert_allclose(lab.blendshapes, z["blendshapes"][[0, 1, 3]], atol=1e-6)
        np.testing.assert_allclose(lab.landmarks_px, z["landmarks_2d"][[0, 1, 3]], atol=1e-3)


def test_utterances_split_at_long_pauses() -> None:
    phones = [(0.0, 0.5, "pau"), (0.5, 0.6, "b"), (0.6, 0.7, "ae"), (0.7, 0.8, "pau"),
              (0.8, 0.9, "t"), (0.9, 1.5, "pau"), (1.5, 1.6, "m"), (1.6, 2.5, "pau")]  # fmt: skip
    spans = utterance_spans(phones, pause_s=0.3)
    assert spans == [(0.5, 0.9), (1.5, 1.6)]  # the 0.1 s pause stays inside an utterance
    assert utterance_of([0.2, 0.55, 0.75, 1.0, 1.55], spans).tolist() == [-1, 0, 0, -1, 1]


def test_bilabial_frames_are_shifted_by_the_lead() -> None:
    phones = [(1.00, 1.10, "p"), (1.10, 1.30, "aa")]
    t = np.array([0.90, 0.95, 1.05, 1.12])
    # The lips show a phone its lead before it is heard: with 80 ms, video at 0.95 s shows /p/.
    assert bilabial_frames(t, phones, 0.080).tolist() == [False, True, False, False]
    assert bilabial_frames(t, phones, 0.0).tolist() == [False, False, True, False]
    # each phone its own lead (the truth's phone_lead_s): /p/ led by 150 ms, /aa/ by 0
    assert bilabial_frames(t, phones, [0.150, 0.0]).tolist() == [True, True, False, False]
    with pytest.raises(ValueError):
        bilabial_frames(t, phones, [0.1, 0.1, 0.1])  # one lead per phone, or one for all
