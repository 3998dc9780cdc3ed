"""The label map: a subject's own linear correction of the labeller's readings.

A linear rig fitted to a face that moves otherwise (a hinged jaw, lips that roll and press,
a neutral the identity warp does not quite reach) reads shapes the face did not make: on the
sim's independent faces the labeller read mouthShrugLower 0.5 and jawForward 0.3-0.4 through
speech where the truth had 0.04 and 0.01, because the linear rig pulls its chin back with
them whenever the jaw opens (docs/labeller.md, "25 Dec, session 10"). Such readings are the
rig's, not the take's, and the enrollment shows them: every hold prompts a known expression
(the shapes it names, and 0 for every other shape but the blinks and gaze), so the
labeller's own reading of each hold frame against its prompt is a set of pairs a map can be
learnt from (the jaw map, :mod:`fitting.jaw_map`, does the same for jawOpen alone).

Each mapped control ``s`` gets ``label_s = clip(sum_k c_sk reading_k + b_s, 0, 1)``, fitted by
ridge regression on the hold frames where the prompt speaks for ``s`` and pulled towards the
identity (``c_s = e_s``, ``b_s = 0``) by ``ridge`` (per frame, weights^2), so that a shape
the holds say little about stays as read. The inputs are the controls the depth fit reads
(not gaze, which the colour image gives, nor the blinks, which no prompt knows); the outputs
are those less jawOpen and mouthClose, which the jaw map and the lips' seal own (a sealed lip
stays sealed). The map is part of a personalised rig (``FaceRig.label_map``, 52 x 53:
coefficients, then the offset); an empty one (the generic rig, a rig saved before the map)
is the identity.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from capture.errors import ConfigError
from fitting.arkit import BLINK_SHAPES, GAZE_SHAPES, INDEX, N_BLENDSHAPES

F64 = npt.NDArray[np.float64]

# the controls a depth fit reads, and those of them the map corrects
INPUTS: tuple[int, ...] = tuple(
    s for s in range(N_BLENDSHAPES) if s not in (*GAZE_SHAPES, *BLINK_SHAPES)
)
OUTPUTS: tuple[int, ...] = tuple(
    s for s in INPUTS if s not in (INDEX["jawOpen"], INDEX["mouthClose"])
)
MIN_FRAMES = 10  # fewer known frames for a control: that control stays as read


class LabelMapError(ConfigError):
    """The readings cannot make a label map (shapes, values)."""


def identity_map() -> F64:
    m = np.zeros((N_BLENDSHAPES, N_BLENDSHAPES + 1))
    m[:, :N_BLENDSHAPES] = np.eye(N_BLENDSHAPES)
    return m


def fit_label_map(
    readings: npt.ArrayLike, prompts: npt.ArrayLike, known: npt.ArrayLike, ridge: float = 1.0
) -> F64:
    """The map (52 x 53) from hold frames: ``readings`` (N x 52, the labeller's fit of each
    frame, jaw map applied), ``prompts`` (N x 52, the prompted weights) and ``known`` (N x 52
    bools, where the prompt speaks for a shape). Each output control is fitted on its known
    frames (at least ``MIN_FRAMES``, else it stays the identity).

    Raises:
        LabelMapError: arrays of other shapes, values not finite, or ``ridge`` <= 0.
    """
    r = np.asarray(readings, dtype=np.float64)
    p = np.asarray(prompts, dtype=np.float64)
    k = np.asarray(known, dtype=bool)
    hint = "Build the map from an enrollment's hold frames (fitting.personalize)."
    if r.ndim != 2 or r.shape[1] != N_BLENDSHAPES or p.shape != r.shape or k.shape != r.shape:
        raise LabelMapError(
            f"readings, prompts and known must all be N x {N_BLENDSHAPES}, got "
            f"{r.shape}, {p.shape}, {k.shape}",
            hint=hint,
        )
    if not (np.isfinite(r).all() and np.isfinite(p).all()):
        raise LabelMapError("a reading or a prompt is not finite", hint=hint)
    if not ridge > 0:
        raise LabelMapError(f"ridge must be > 0, got {ridge}", hint="Use 1.0.")
    cols = list(INPUTS)
    m = identity_map()
    for s in OUTPUTS:
        rows = k[:, s]
        if rows.sum() < MIN_FRAMES:
            continue
        x = np.concatenate([r[rows][:, cols], np.ones((int(rows.sum()), 1))], axis=1)
        pull = np.zeros(len(cols) + 1)
        pull[cols.index(s)] = 1.0
        h = x.T @ x + ridge * np.eye(len(pull))
        c = np.linalg.solve(h, x.T @ p[rows, s] + ridge * pull)
        m[s] = 0.0
        m[s, cols] = c[:-1]
        m[s, N_BLENDSHAPES] = c[-1]
    return m


def check_label_map(m: npt.ArrayLike) -> F64:
    """``m`` as a (52, 53) float array, or (0, 53) (the identity).

    Raises:
        LabelMapError: any other shape, or values not finite.
    """
    a = np.asarray(m, dtype=np.float64)
    if a.size == 0:
        return np.zeros((0, N_BLENDSHAPES + 1))
    if a.shape != (N_BLENDSHAPES, N_BLENDSHAPES + 1) or not np.isfinite(a).all():
        raise LabelMapError(
            f"a label map is {N_BLENDSHAPES} x {N_BLENDSHAPES + 1} finite numbers, got {a.shape}",
            hint="Build it with fitting.label_map.fit_label_map.",
        )
    return a


def apply_label_map(m: npt.ArrayLike, weights: npt.ArrayLike) -> npt.NDArray[np.float32]:
    """Labels (N x 52 or 52) through the map; controls it does not correct are kept as they
    are. No map: a copy of ``weights``."""
    a = check_label_map(m)
    w = np.array(weights, dtype=np.float32, copy=True)
    if a.size == 0:
        return w
    out = list(OUTPUTS)
    x = w.astype(np.float64)
    mapped = x @ a[out, :N_BLENDSHAPES].T + a[out, N_BLENDSHAPES]
    w[..., out] = np.clip(mapped, 0.0, 1.0)
    return w
