"""Real detectors that nobody here wrote find the simulated face (issue: the sim must be a
faithful stand-in for a subject in front of a camera): the default take, and short takes of
diverse subjects (Monk tones from 1.4 to 9.7, facial hair, glasses) in studio and dark light."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from capture.errors import EndOfStream
from capture.messages import VideoFrame
from sim.config import SimConfig
from sim.devices import SimWorld

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def default_take_frames(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[VideoFrame], dict]:
    """Every third colour frame of the first 6 s of a take with the default sim config."""
    cfg = SimConfig(duration_s=6.0)
    world = SimWorld(cfg, cache_dir=tmp_path_factory.mktemp("cache"))
    frames = []
    with world.camera as cam:
        while True:
            try:
                m = cam.read(10.0)
            except EndOfStream:
                break
            if isinstance(m, VideoFrame) and m.stamp.seq % 3 == 0:
                frames.append(m)
    return frames, world.truth()


def test_haar_cascade_finds_the_face(default_take_frames: tuple[list[VideoFrame], dict]) -> None:
    import cv2

    frames, _ = default_take_frames
    cascade = cv2.CascadeClassifier(cv2.data.haarcascades + "haarcascade_frontalface_default.xml")
    found = 0
    for f in frames:
        grey = cv2.cvtColor(f.bgr(), cv2.COLOR_BGR2GRAY)
        found += len(cascade.detectMultiScale(grey, 1.1, 4, minSize=(60, 60))) > 0
    rate = found / len(frames)
    print(f"Haar frontal face: {found}/{len(frames)} = {rate:.1%}")
    assert len(frames) >= 100
    assert rate >= 0.95


@pytest.mark.shared
def test_mediapipe_finds_the_face_where_it_was_painted(
    default_take_frames: tuple[list[VideoFrame], dict], face_landmarker_model: Path
) -> None:
    if importlib.util.find_spec("mediapipe") is None:
        pytest.skip("mediapipe is not installed (pip install --no-deps mediapipe; see docs)")
    from fitting.landmarks import MediaPipeLandmarks

    frames, truth = default_take_frames
    found, errors = 0, []
    with MediaPipeLandmarks(face_landmarker_model) as mp:
        for f in frames:
            lm = mp.detect(f.bgr(), round(f.stamp.seq * 1000 / 60))
            if lm is None:
                continue
            found += 1
            # brows, nose, eyes and lips (the jaw line of a 2-D detector is a silhouette)
            err = np.linalg.norm(
                lm.points_px[17:] - truth["landmarks_2d"][f.stamp.seq][17:], axis=1
            )
            errors.append(float(np.median(err)))
    rate = found / len(frames)
    print(
        f"MediaPipe: {found}/{len(frames)} = {rate:.1%}, median landmark error {np.median(errors):.2f} px"
    )
    assert rate >= 0.95
    assert np.median(errors) < 5.0


# (subject seed, what makes it diverse): light skin with beard and glasses, medium with a
# beard, darkest with a beard, dark with stubble and glasses (sim.face.identity draws).
DIVERSE = {16: "Monk 1.4, beard, glasses", 3: "Monk 4.7, beard", 19: "Monk 9.7, beard",
           13: "Monk 9.0, stubble, glasses"}  # fmt: skip
CONDITIONS = ("clean", "dark")
EVERY = 6  # frames: a few per take keeps the detectors' cost modest


@pytest.fixture(scope="module")
def diverse_frames(
    tmp_path_factory: pytest.TempPathFactory,
) -> dict[tuple[int, str], tuple[list[VideoFrame], dict]]:
    """Every sixth colour frame of a 1.5 s take per subject and light."""
    cache = tmp_path_factory.mktemp("cache")
    out = {}
    for seed in DIVERSE:
        for condition in CONDITIONS:
            cfg = SimConfig(duration_s=1.5).replace(
                **{"subject.seed": seed, "video.condition": condition}
            )
            world = SimWorld(cfg, cache_dir=cache)
            frames = []
            with world.camera as cam:
                while True:
                    try:
                        m = cam.read(10.0)
                    except EndOfStream:
                        break
                    if isinstance(m, VideoFrame) and m.stamp.seq % EVERY == 0:
                        frames.append(m)
            out[(seed, condition)] = (frames, world.truth())
    return out


def test_haar_finds_diverse_subjects_in_studio_and_dark_light(diverse_frames) -> None:
    import cv2

    cascade = cv2.CascadeClassifier(cv2.data.haarcascades + "haarcascade_frontalface_default.xml")
    rates = {}
    for key, (frames, _) in diverse_frames.items():
        found = sum(
            len(
                cascade.detectMultiScale(
                    cv2.cvtColor(f.bgr(), cv2.COLOR_BGR2GRAY), 1.1, 4, minSize=(60, 60)
                )
            )
            > 0
            for f in frames
        )
        assert len(frames) >= 14
        rates[key] = found / len(frames)
    print("Haar per (seed, light):", {k: f"{v:.0%}" for k, v in rates.items()})
    assert min(rates.values()) >= 0.8, rates


@pytest.mark.shared
def test_mediapipe_finds_diverse_subjects_where_they_are(
    diverse_frames, face_landmarker_model: Path
) -> None:
    if importlib.util.find_spec("mediapipe") is None:
        pytest.skip("mediapipe is not installed (pip install --no-deps mediapipe; see docs)")
    from fitting.landmarks import MediaPipeLandmarks

    rates, errors = {}, {}
    t_ms = 0
    for key, (frames, truth) in diverse_frames.items():
        found, err = 0, []
        # a landmarker per take: its video-mode tracking must not carry one face to the next
        with MediaPipeLandmarks(face_landmarker_model) as mp:
            for f in frames:
                t_ms += 100
                lm = mp.detect(f.bgr(), t_ms)
                if lm is None:
                    continue
                found += 1
                d = np.linalg.norm(
                    lm.points_px[17:] - truth["landmarks_2d"][f.stamp.seq][17:], axis=1
                )
                err.append(float(np.median(d)))
        rates[key] = found / len(frames)
        errors[key] = float(np.median(err)) if err else float("inf")
    print("MediaPipe per (seed, light):", {k: f"{v:.0%}" for k, v in rates.items()},
          "median landmark error px:", {k: round(v, 2) for k, v in errors.items()})  # fmt: skip
    assert min(rates.values()) >= 0.95, rates
    # where MediaPipe puts brows, eyes, nose and lips agrees with the truth within a few px
    assert max(errors.values()) < 7.0, errors
