"""The quality gate: ICP returns a result even when it failed (STYLE 11), so every fit
carries its fitness, inlier RMSE and landmark residual, and a flag saying whether to trust
it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from capture.messages import CameraCalibration
from fitting.fit_geometry import FitGeometry

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class FitQuality:
    """How well a frame was fitted, and whether to trust it."""

    fitness: float  # share of the rig's face pixels with a depth inlier (nan: no depth)
    rmse_mm: float  # inlier point-to-plane RMSE, mm
    landmark_px: float  # median landmark reprojection error (nan: no landmarks)
    trusted: bool
    reason: str = ""  # why not trusted


@dataclass(frozen=True)
class GateConfig:
    min_fitness: float = 0.6
    max_rmse_mm: float = 3.0
    max_landmark_px: float = 8.0
    min_pairs: int = 300


@dataclass(frozen=True)
class DepthStats:
    """What the last depth iteration of a fit saw."""

    fitness: float = float("nan")
    rmse_mm: float = float("nan")
    pairs: int = 0


class QualityGate:
    def __init__(self, geo: FitGeometry, calibration: CameraCalibration, cfg: GateConfig) -> None:
        self.geo = geo
        self.calibration = calibration
        self.cfg = cfg

    def __call__(
        self,
        w: F64,
        pose: F64,
        depth: DepthStats,
        landmarks_px: F64 | None,
        had_depth: bool = True,
    ) -> FitQuality:
        """The depth fit's fitness and inlier RMSE, and the median landmark reprojection
        error, each against its bound."""
        cfg = self.cfg
        fitness, rmse, pairs = depth.fitness, depth.rmse_mm, depth.pairs
        reasons = []
        if had_depth:
            if pairs < cfg.min_pairs:
                reasons.append(f"{pairs} depth pairs < {cfg.min_pairs} (no face in depth?)")
            if not fitness >= cfg.min_fitness:
                reasons.append(f"ICP fitness {fitness:.2f} < {cfg.min_fitness}")
            if not rmse <= cfg.max_rmse_mm:
                reasons.append(f"ICP inlier RMSE {rmse:.1f} mm > {cfg.max_rmse_mm}")
        lm_px = float("nan")
        if landmarks_px is not None:
            err = np.linalg.norm(
                self.geo.landmarks_px(w, pose, self.calibration) - landmarks_px, axis=1
            )
            lm_px = float(np.median(err))
            if lm_px > cfg.max_landmark_px:
                reasons.append(f"landmark residual {lm_px:.1f} px > {cfg.max_landmark_px}")
        return FitQuality(fitness, rmse, lm_px, trusted=not reasons, reason="; ".join(reasons))
