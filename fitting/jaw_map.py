"""The jaw map: a subject's own monotone map from the rig's jawOpen to the label's.

A linear rig opens its jaw along one delta; a face's jaw is a hinge, so the rig's jawOpen
that fits a face's opening is not proportional to the opening: one scale fitted at a wide
hold (personalization step 4) leaves speech's small openings read too high (the sim's
hinged jaw: labelled 1.22 x truth + 0.09 on a held-out subject, docs/labeller.md, session
5). The enrollment holds the jaw at several openings (the neutral's 0, a small one and the
wide one); the labeller's own reading of each hold's plateau against its prompt gives the
map's knots, and labels go through it: piecewise linear between the knots, the end segments
extended, clipped to [0, 1]. Monotone by construction (knots strictly increasing in both).

The map is part of a personalised rig (``FaceRig.jaw_map``, K x 2: rig jawOpen, label
jawOpen); an empty one (the generic rig, a rig saved before the map) is the identity.
mouthClose moves with jawOpen: the lips meet where mouthClose = jawOpen (ARKit's rule and
the rig's), so mouthClose is scaled by the same factor as jawOpen and sealed lips stay sealed.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from capture.errors import ConfigError
from fitting.arkit import INDEX

F64 = npt.NDArray[np.float64]
MIN_GAP = 0.02  # knots this close (in either column) make a slope the holds cannot support


class JawMapError(ConfigError):
    """The jaw holds' readings cannot make a monotone map (out of order, too close, bad)."""


def fit_jaw_map(rig_jaw: Sequence[float], prompted: Sequence[float]) -> F64:
    """The map's knots (K x 2, rig jawOpen -> label jawOpen) from per-hold plateaus.

    ``rig_jaw[i]`` is the labeller's reading of hold i (its plateau: the median over the
    hold's frames) and ``prompted[i]`` its prompt (0 for the neutral). Holds prompted at the
    same opening are pooled (their readings' mean).

    Raises:
        JawMapError: fewer than 2 distinct openings, a reading or prompt outside [0, 1] or
            not finite, or readings that do not grow with the prompt by at least
            ``MIN_GAP`` (a hold not performed, or performed at another opening).
    """
    x = np.asarray(rig_jaw, dtype=np.float64).reshape(-1)
    y = np.asarray(prompted, dtype=np.float64).reshape(-1)
    hint = "Re-record the enrollment's jaw holds (avrig enroll), the jaw still in each."
    if x.shape != y.shape:
        raise JawMapError(f"{x.size} jaw readings for {y.size} prompts", hint="One per hold.")
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        raise JawMapError("a jaw hold's reading or prompt is not finite", hint=hint)
    if not ((0 <= x) & (x <= 1)).all() or not ((0 <= y) & (y <= 1)).all():
        raise JawMapError("jaw readings and prompts must lie in [0, 1]", hint=hint)
    levels = np.unique(y)
    if levels.size < 2:
        raise JawMapError(
            f"jaw holds at {levels.size} opening(s): a map needs at least 2", hint=hint
        )
    knots = np.array([[x[y == v].mean(), v] for v in levels])
    dx, dy = np.diff(knots[:, 0]), np.diff(knots[:, 1])
    if (dx < MIN_GAP).any() or (dy < MIN_GAP).any():
        bad = int(np.argmax((dx < MIN_GAP) | (dy < MIN_GAP)))
        raise JawMapError(
            f"the jaw hold prompted {knots[bad + 1, 1]:.2f} reads {knots[bad + 1, 0]:.3f}, "
            f"not above the one prompted {knots[bad, 1]:.2f} ({knots[bad, 0]:.3f}) by "
            f"{MIN_GAP}: the map would not be monotone",
            hint=hint,
        )
    return knots


def check_knots(knots: npt.ArrayLike) -> F64:
    """``knots`` as a (K, 2) float array, K = 0 (identity) or >= 2 strictly increasing.

    Raises:
        JawMapError: any other shape, or knots not increasing in both columns.
    """
    k = np.asarray(knots, dtype=np.float64)
    if k.size == 0:
        return np.zeros((0, 2))
    if k.ndim != 2 or k.shape[1] != 2 or len(k) < 2:
        raise JawMapError(f"a jaw map is K x 2 knots with K >= 2, got {k.shape}",
                          hint="Build it with fitting.jaw_map.fit_jaw_map.")  # fmt: skip
    if not (np.isfinite(k).all() and (np.diff(k, axis=0) > 0).all()):
        raise JawMapError("a jaw map's knots must be finite and increasing in both columns",
                          hint="Build it with fitting.jaw_map.fit_jaw_map.")  # fmt: skip
    return k


def map_jaw(knots: npt.ArrayLike, jaw: npt.ArrayLike) -> F64:
    """Label jawOpen for rig jawOpen ``jaw``: piecewise linear through ``knots``, the first
    and last segments extended, clipped to [0, 1]. No knots: ``jaw`` unchanged."""
    k = check_knots(knots)
    j = np.asarray(jaw, dtype=np.float64)
    if len(k) == 0:
        return j.copy()
    x, y = k[:, 0], k[:, 1]
    out = np.interp(j, x, y)
    lo_slope = (y[1] - y[0]) / (x[1] - x[0])
    hi_slope = (y[-1] - y[-2]) / (x[-1] - x[-2])
    out = np.where(j < x[0], y[0] + (j - x[0]) * lo_slope, out)
    out = np.where(j > x[-1], y[-1] + (j - x[-1]) * hi_slope, out)
    return np.clip(out, 0.0, 1.0)


def apply_jaw_map(knots: npt.ArrayLike, weights: npt.ArrayLike) -> npt.NDArray[np.float32]:
    """Labels (N x 52 or 52) with jawOpen through the map and mouthClose scaled with it (the
    lips' seal, mouthClose = jawOpen, is kept). No knots: a copy of ``weights``."""
    w = np.array(weights, dtype=np.float32, copy=True)
    if check_knots(knots).size == 0:
        return w
    jaw, close = INDEX["jawOpen"], INDEX["mouthClose"]
    j = w[..., jaw].astype(np.float64)
    new = map_jaw(knots, j)
    ratio = np.divide(new, j, out=np.zeros_like(j), where=j > 1e-6)
    w[..., jaw] = new
    w[..., close] = np.clip(w[..., close] * ratio, 0.0, new)
    return w
