"""Landmark sources for the labeller's 2-D term: pluggable, and recorded with each label.

A source turns a colour frame into the rig's 68 landmarks (iBUG order) in pixels, with a
confidence per point, or ``None`` when it sees no face. The labeller also works with no
source at all (depth alone) and writes which one it used.

MediaPipe's Face Landmarker (478 points and 52 ARKit-style scores) runs offline from its
``.task`` bundle; avrig never downloads it. Its 478 points map to the 68 by the table below
(one or two mesh points per iBUG point; pairs are averaged), after the public
correspondence tables between the MediaPipe face mesh and dlib's 68 points. The jaw-line
points of a 2-D detector lie on the silhouette, which moves over the 3-D surface as the head
turns, so they get a low confidence.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import numpy.typing as npt

from capture.errors import AvrigError, MissingBackend

FACE_LANDMARKER_SHA256 = "64184e229b263107bc2b804c6625db1341ff2bb731874b0bcc2fe6544e0bc9ff"

# iBUG 68 <- MediaPipe face mesh indices (pairs are averaged).
MEDIAPIPE_TO_IBUG68: tuple[tuple[int, ...], ...] = (
    # jaw line 0-16, from the subject's right (image left) to the left
    (127,), (234,), (93,), (132, 58), (58, 172), (136,), (150,), (176,), (152,),
    (400,), (379,), (365,), (397, 288), (361,), (323,), (454,), (356,),
    # brows 17-21 (subject's right), 22-26 (left)
    (70,), (63,), (105,), (66,), (107,), (336,), (296,), (334,), (293,), (300,),
    # nose bridge 27-30, nostrils 31-35
    (168, 6), (197, 195), (5,), (4,), (75,), (97,), (2,), (326,), (305,),
    # right eye 36-41, left eye 42-47
    (33,), (160,), (158,), (133,), (153,), (144,),
    (362,), (385,), (387,), (263,), (373,), (380,),
    # outer lips 48-59, inner lips 60-67
    (61,), (40,), (37,), (0,), (267,), (270,), (291,), (321,), (314,), (17,), (84,), (91,),
    (78,), (81,), (13,), (311,), (308,), (402,), (14,), (178,),
)  # fmt: skip
assert len(MEDIAPIPE_TO_IBUG68) == 68

# Silhouette points (the jaw line) are not fixed on the surface: trust them less.
IBUG68_CONFIDENCE = np.ones(68)
IBUG68_CONFIDENCE[0:17] = 0.2


class LandmarkError(AvrigError):
    """A landmark source cannot run (model missing, wrong checksum)."""


@dataclass(frozen=True)
class Landmarks:
    """68 landmarks of one frame in pixels, with per-point confidence in [0, 1]."""

    points_px: npt.NDArray[np.float64]  # (68, 2)
    confidence: npt.NDArray[np.float64]  # (68,)
    source: str
    blendshapes: npt.NDArray[np.float32] | None = None  # (52,) where the source gives them


class LandmarkSource(Protocol):
    """Something that finds the 68 landmarks in a BGR frame."""

    name: str

    def detect(self, bgr: npt.NDArray[np.uint8], t_ms: int) -> Landmarks | None: ...

    def close(self) -> None: ...


def find_face_landmarker(path: str | Path | None = None) -> Path:
    """The Face Landmarker bundle: ``path``, ``$AVRIG_FACE_LANDMARKER``, or
    ``../shared/models/face_landmarker.task`` beside the source tree; checksum verified.

    Raises:
        LandmarkError: not found, or not the expected file.
    """
    candidates = [Path(p) for p in (path, os.environ.get("AVRIG_FACE_LANDMARKER")) if p]
    candidates.append(
        Path(__file__).resolve().parents[2] / "shared" / "models" / "face_landmarker.task"
    )
    for c in candidates:
        if c.is_file():
            digest = hashlib.sha256(c.read_bytes()).hexdigest()
            if digest != FACE_LANDMARKER_SHA256:
                raise LandmarkError(
                    f"{c} is not MediaPipe's face_landmarker.task (sha256 {digest[:12]}...).",
                    hint=f"Use the file with sha256 {FACE_LANDMARKER_SHA256}.",
                )
            return c
    raise LandmarkError(
        "MediaPipe's face_landmarker.task was not found.",
        hint="Get it from MediaPipe's model page and pass --landmarker PATH or set AVRIG_FACE_LANDMARKER.",
    )


class MediaPipeLandmarks:
    """MediaPipe's Face Landmarker (VIDEO mode: it tracks between frames), mapped to iBUG 68.

    Raises:
        MissingBackend: mediapipe is not installed.
        LandmarkError: the model bundle is missing or wrong.
    """

    name = "mediapipe"

    def __init__(self, model_path: str | Path | None = None, *, video: bool = True) -> None:
        path = find_face_landmarker(model_path)
        try:
            import mediapipe as mp
            from mediapipe.tasks import python as mp_tasks
            from mediapipe.tasks.python import vision
        except ImportError:
            raise MissingBackend(
                "mediapipe",
                hint="pip install --no-deps 'mediapipe>=1.2,<2' && pip install 'avrig[mediapipe]'",
            ) from None
        self._mp = mp
        mode = vision.RunningMode.VIDEO if video else vision.RunningMode.IMAGE
        options = vision.FaceLandmarkerOptions(
            base_options=mp_tasks.BaseOptions(model_asset_path=str(path)),
            running_mode=mode,
            num_faces=1,
            output_face_blendshapes=True,
        )
        self._video = video
        self._landmarker = vision.FaceLandmarker.create_from_options(options)
        self._index = [np.array(ix) for ix in MEDIAPIPE_TO_IBUG68]
        self._last_t_ms = -1

    def detect(self, bgr: npt.NDArray[np.uint8], t_ms: int) -> Landmarks | None:
        """Landmarks of the one face in ``bgr`` at ``t_ms`` (must increase in video mode)."""
        rgb = np.ascontiguousarray(bgr[..., ::-1])
        image = self._mp.Image(image_format=self._mp.ImageFormat.SRGB, data=rgb)
        if self._video:
            t_ms = max(int(t_ms), self._last_t_ms + 1)
            self._last_t_ms = t_ms
            result = self._landmarker.detect_for_video(image, t_ms)
        else:
            result = self._landmarker.detect(image)
        if not result.face_landmarks:
            return None
        h, w = bgr.shape[:2]
        mesh = np.array([(p.x * w, p.y * h) for p in result.face_landmarks[0]], dtype=np.float64)
        points = np.stack([mesh[ix].mean(axis=0) for ix in self._index])
        scores = None
        if result.face_blendshapes:
            from fitting.arkit import INDEX

            scores = np.zeros(52, dtype=np.float32)
            for c in result.face_blendshapes[0]:
                if c.category_name in INDEX:
                    scores[INDEX[c.category_name]] = c.score
        return Landmarks(points, IBUG68_CONFIDENCE.copy(), self.name, scores)

    def close(self) -> None:
        self._landmarker.close()

    def __enter__(self) -> MediaPipeLandmarks:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
