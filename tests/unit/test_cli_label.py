"""`avrig label` says which landmark source it uses and why, and how to get the other one;
the option its hints name (`--landmarker PATH`) exists."""

from __future__ import annotations

from pathlib import Path

import pytest

import fitting.landmarks
from avrig.cli import main
from avrig.commands.checks import landmark_choice
from fitting.landmarks import LandmarkError
from tests.unit.test_inspect_export import _write_take


@pytest.fixture
def no_landmarker_model(monkeypatch: pytest.MonkeyPatch) -> None:
    """A user's clone: no ../shared/models/face_landmarker.task, no $AVRIG_FACE_LANDMARKER."""
    real = fitting.landmarks.find_face_landmarker

    def find(path: str | Path | None = None) -> Path:
        if path is not None and Path(path).is_file():
            return real(path)
        raise LandmarkError(
            "MediaPipe's face_landmarker.task was not found.",
            hint="Get it from MediaPipe's model page and pass --landmarker PATH or set "
            "AVRIG_FACE_LANDMARKER.",
        )

    monkeypatch.setattr(fitting.landmarks, "find_face_landmarker", find)


def test_auto_without_the_model_says_depth_alone_and_how_to_get_landmarks(
    no_landmarker_model: None,
) -> None:
    source, why = landmark_choice("auto", None)
    assert source == "none"
    assert "depth alone" in why and "face_landmarker.task was not found" in why
    assert "--landmarker PATH" in why and "AVRIG_FACE_LANDMARKER" in why


def test_mediapipe_without_the_model_is_an_error_naming_an_option_label_has(
    no_landmarker_model: None, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    take = tmp_path / "t.mcap"
    _write_take(take, rgb_start_s=0.0, depth_gap=(9.0, 9.0))
    assert main(["label", str(take), "--rig", "generic", "--landmarks", "mediapipe"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("avrig label: ") and len(err.splitlines()) == 1
    assert "--landmarker PATH" in err
    assert main(["label", "--help"]) == 0
    assert "--landmarker PATH" in capsys.readouterr().out


def test_none_says_it_was_asked_for() -> None:
    assert landmark_choice("none", None) == (
        "none", "landmarks: none (--landmarks none): labelling from depth alone."
    )  # fmt: skip


def test_auto_with_the_model_uses_mediapipe_and_names_the_file(
    face_landmarker_model: Path,
) -> None:
    pytest.importorskip("mediapipe")
    source, why = landmark_choice("auto", face_landmarker_model)
    assert source == "mediapipe" and str(face_landmarker_model) in why
