"""The 52 ARKit blendshape coefficients, in Live Link Face's order (a contract).

The paper splits the controls in two: speech-related ones (``x_av``: jaw, mouth, cheek and
tongue), predicted from audio and video together, and the rest (``x_v``: eyes, brows,
nose), predicted from video alone.
"""

from __future__ import annotations

import numpy as np

BLENDSHAPE_NAMES: tuple[str, ...] = (
    "eyeBlinkLeft", "eyeLookDownLeft", "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft",
    "eyeSquintLeft", "eyeWideLeft", "eyeBlinkRight", "eyeLookDownRight", "eyeLookInRight",
    "eyeLookOutRight", "eyeLookUpRight", "eyeSquintRight", "eyeWideRight", "jawForward",
    "jawLeft", "jawRight", "jawOpen", "mouthClose", "mouthFunnel",
    "mouthPucker", "mouthLeft", "mouthRight", "mouthSmileLeft", "mouthSmileRight",
    "mouthFrownLeft", "mouthFrownRight", "mouthDimpleLeft", "mouthDimpleRight", "mouthStretchLeft",
    "mouthStretchRight", "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper",
    "mouthPressLeft", "mouthPressRight", "mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft",
    "mouthUpperUpRight", "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft",
    "browOuterUpRight", "cheekPuff", "cheekSquintLeft", "cheekSquintRight", "noseSneerLeft",
    "noseSneerRight", "tongueOut",
)  # fmt: skip

N_BLENDSHAPES = 52
assert len(BLENDSHAPE_NAMES) == N_BLENDSHAPES and len(set(BLENDSHAPE_NAMES)) == N_BLENDSHAPES

INDEX: dict[str, int] = {name: i for i, name in enumerate(BLENDSHAPE_NAMES)}

# x_av: jaw 14-17, mouth 18-40, cheek 46-48, tongueOut 51 (31 controls).
SPEECH_INDICES: tuple[int, ...] = (*range(14, 41), 46, 47, 48, 51)
# x_v: eyes 0-13, brows 41-45, nose 49-50 (21 controls).
OTHER_INDICES: tuple[int, ...] = (*range(0, 14), *range(41, 46), 49, 50)

assert len(SPEECH_INDICES) == 31 and len(OTHER_INDICES) == 21
assert sorted(SPEECH_INDICES + OTHER_INDICES) == list(range(N_BLENDSHAPES))

SPEECH_MASK = np.zeros(N_BLENDSHAPES, dtype=bool)
SPEECH_MASK[list(SPEECH_INDICES)] = True

# Shapes whose effect is mainly in the texture (the iris) or under the lids: the depth sees
# little of them, the gaze step estimates them from the colour image (fitting.gaze).
GAZE_SHAPES: tuple[int, ...] = tuple(
    INDEX[f"eyeLook{d}{s}"] for s in ("Left", "Right") for d in ("Down", "In", "Out", "Up")
)
# The blinks: the subject's own, which no enrollment prompt speaks for.
BLINK_SHAPES: tuple[int, ...] = (INDEX["eyeBlinkLeft"], INDEX["eyeBlinkRight"])


def index(name: str) -> int:
    """Index of a blendshape by its ARKit name; a clear error for a misspelling."""
    try:
        return INDEX[name]
    except KeyError:
        raise KeyError(
            f"unknown ARKit blendshape {name!r}; see fitting.arkit.BLENDSHAPE_NAMES"
        ) from None
