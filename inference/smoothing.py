"""Temporal smoothing of the live predictions: a One-Euro filter per control, easing to neutral.

The network predicts every frame on its own, so its outputs jitter by a few hundredths from
frame to frame; an avatar shows that as shimmer. A One-Euro filter (Casiez et al., CHI 2012)
per control removes it with little lag: its cut-off rises with the control's speed, so a
still face is smoothed hard and a fast jaw opening passes almost unfiltered.

Time is the frame's host time in nanoseconds (mid-exposure), never ``index / fps``, so a
dropped or late frame gives the filter its true step.

When the face is lost the network's video-only controls (eyes, brows, nose: the paper's
``x_v``) and the head pose are guesses from a zero crop: :class:`OutputSmoother` then eases
them to neutral (blendshapes to 0, head rotation to facing the camera, translation held at the
last tracked value) with time constant ``neutral_ease_s``, while the speech controls keep
following the network (driven by the audio alone).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from capture.errors import ConfigError
from fitting.arkit import N_BLENDSHAPES, OTHER_INDICES

_NS_PER_S = 1e9


@dataclass(frozen=True)
class OneEuroConfig:
    """One-Euro parameters of one group of controls.

    Attributes:
        min_cutoff_hz: cut-off at rest (lower: smoother when still, more lag).
        beta: how fast the cut-off rises with speed, per (unit / s) of the control.
        d_cutoff_hz: cut-off of the speed estimate.

    Raises:
        ConfigError: a cut-off that is not positive, or a negative beta.
    """

    min_cutoff_hz: float = 2.0
    beta: float = 1.0
    d_cutoff_hz: float = 1.0

    def __post_init__(self) -> None:
        if not (self.min_cutoff_hz > 0 and self.d_cutoff_hz > 0 and self.beta >= 0):
            raise ConfigError(
                f"One-Euro cut-offs must be > 0 and beta >= 0, got {self}",
                hint="Use e.g. min_cutoff_hz=2.0, beta=1.0, d_cutoff_hz=1.0.",
            )


def _alpha(cutoff_hz: npt.NDArray[np.float64] | float, dt_s: float) -> npt.NDArray[np.float64]:
    tau = 1.0 / (2.0 * math.pi * np.asarray(cutoff_hz, dtype=np.float64))
    return 1.0 / (1.0 + tau / dt_s)


class OneEuroFilter:
    """A One-Euro filter on a vector: every element filtered on its own, one clock for all."""

    def __init__(self, config: OneEuroConfig | None = None) -> None:
        self.config = config if config is not None else OneEuroConfig()
        self.x: npt.NDArray[np.float64] | None = None
        self.dx: npt.NDArray[np.float64] | None = None
        self.t_ns = 0

    def reset(self) -> None:
        self.x = None
        self.dx = None

    def __call__(self, x: npt.ArrayLike, t_ns: int) -> npt.NDArray[np.float64]:
        """Filter one sample taken at host time ``t_ns``; returns the filtered vector.

        A sample not later than the previous one (a clock reset) restarts the filter.
        """
        v = np.asarray(x, dtype=np.float64)
        if self.x is None or self.dx is None or t_ns <= self.t_ns:
            self.x, self.dx, self.t_ns = v.copy(), np.zeros_like(v), t_ns
            return v.copy()
        dt_s = (t_ns - self.t_ns) / _NS_PER_S
        self.t_ns = t_ns
        cfg = self.config
        a_d = _alpha(cfg.d_cutoff_hz, dt_s)
        self.dx = a_d * ((v - self.x) / dt_s) + (1.0 - a_d) * self.dx
        a = _alpha(cfg.min_cutoff_hz + cfg.beta * np.abs(self.dx), dt_s)
        self.x = a * v + (1.0 - a) * self.x
        return self.x.copy()


@dataclass(frozen=True)
class SmoothingConfig:
    """How the live predictions are smoothed.

    Attributes:
        enabled: False passes the network's outputs through (still clipped and eased).
        blendshapes: One-Euro for the 52 coefficients (unit: coefficient, 0..1).
        rotation: One-Euro for rx ry rz (rad).
        translation: One-Euro for tx ty tz (mm).
        neutral_ease_s: time constant with which video-only controls and the head rotation
            ease to neutral while the face is lost (and back to the network when it returns).

    Raises:
        ConfigError: a non-positive ease time.
    """

    enabled: bool = True
    blendshapes: OneEuroConfig = OneEuroConfig(min_cutoff_hz=2.0, beta=4.0)
    rotation: OneEuroConfig = OneEuroConfig(min_cutoff_hz=1.5, beta=2.0)
    translation: OneEuroConfig = OneEuroConfig(min_cutoff_hz=1.0, beta=0.02)
    neutral_ease_s: float = 0.25

    def __post_init__(self) -> None:
        if not self.neutral_ease_s > 0:
            raise ConfigError(
                f"neutral_ease_s must be > 0, got {self.neutral_ease_s}", hint="Use 0.25."
            )


_VIDEO_ONLY = np.zeros(N_BLENDSHAPES, dtype=bool)
_VIDEO_ONLY[list(OTHER_INDICES)] = True


class OutputSmoother:
    """Per-frame post-processing of the network's outputs: smooth, and ease to neutral.

    ``update(blendshapes, head_pose, t_ns, video_ok)`` returns the 52 coefficients (clipped
    to [0, 1]) and the 6 pose numbers to send. While ``video_ok`` is False, the video-only
    controls head to 0 and the rotation to 0 (facing the camera) with time constant
    ``neutral_ease_s``, the translation holds its last tracked value; the speech controls
    follow the network (its audio-only prediction). When the face comes back, the weight of
    the network's video-only outputs rises again with the same time constant, so nothing
    jumps.
    """

    def __init__(self, config: SmoothingConfig | None = None) -> None:
        self.config = config if config is not None else SmoothingConfig()
        self._bs = OneEuroFilter(self.config.blendshapes)
        self._rot = OneEuroFilter(self.config.rotation)
        self._tr = OneEuroFilter(self.config.translation)
        self._trust = 0.0  # weight of the network's video-only outputs, eased 0..1
        self._last_t_ns: int | None = None
        self._held_translation: npt.NDArray[np.float64] | None = None

    def update(
        self,
        blendshapes: npt.ArrayLike,
        head_pose: npt.ArrayLike,
        t_ns: int,
        video_ok: bool,
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float64]]:
        """The smoothed (52,) blendshapes and (6,) head pose of the frame at ``t_ns``."""
        cfg = self.config
        w = np.clip(np.asarray(blendshapes, dtype=np.float64).reshape(N_BLENDSHAPES), 0.0, 1.0)
        pose = np.asarray(head_pose, dtype=np.float64).reshape(6)
        if self._last_t_ns is None or t_ns <= self._last_t_ns:
            self._trust = 1.0 if video_ok else 0.0
        else:
            k = 1.0 - math.exp(-(t_ns - self._last_t_ns) / _NS_PER_S / cfg.neutral_ease_s)
            self._trust += ((1.0 if video_ok else 0.0) - self._trust) * k
        self._last_t_ns = t_ns
        if self._held_translation is None:
            self._held_translation = pose[3:].copy()
        elif video_ok and self._trust > 0.999:
            self._held_translation = pose[3:].copy()
        trust = self._trust
        assert self._held_translation is not None
        w = np.where(_VIDEO_ONLY, w * trust, w)
        rot = pose[:3] * trust
        # A zero crop's translation is noise: while lost, hold the last tracked one; when the
        # face returns, blend from it to the network's as the trust rises.
        if video_ok:
            tr = pose[3:] * trust + self._held_translation * (1.0 - trust)
        else:
            tr = self._held_translation
        if cfg.enabled:
            w = self._bs(w, t_ns)
            rot = self._rot(rot, t_ns)
            tr = self._tr(tr, t_ns)
        out_w = np.clip(w, 0.0, 1.0).astype(np.float32)
        return out_w, np.concatenate([rot, tr])
