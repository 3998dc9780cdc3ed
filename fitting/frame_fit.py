"""Per-frame fitting (paper §3): rigid ICP with point-to-plane constraints, then the
blendshape solve, alternating, warm-started from the previous frame.

The observation of a frame is its registered depth (millimetres, the RGB camera's geometry)
and, where a landmark source ran, 2-D landmarks in RGB pixels. A frame without its own depth
(60 fps colour, 30 fps depth) is fitted from the landmarks alone, with the pose and weights
started from the neighbouring depth fits (see :mod:`fitting.labeller`).

ICP returns a result even when it failed, so every fit carries its quality (ICP fitness,
inlier RMSE, landmark residual) and a flag saying whether to trust it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from capture.messages import CameraCalibration
from fitting.geometry import axis_angle_to_matrix, matrix_to_axis_angle, project
from fitting.solve import SolveConfig, depth_equations, landmark_equations, solve_blendshapes

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class FitConfig:
    """How a frame is fitted.

    Distances in mm; ``max_depth_mm`` bounds the face region; ICP stops after
    ``icp_iterations`` or when it converges. The quality gate flags a frame whose ICP
    fitness (share of rig points with a depth match) or inlier RMSE, or whose landmark
    residual (pixels, median), is worse than its bound.
    """

    solve: SolveConfig = field(default_factory=SolveConfig)
    alternations: int = 3
    icp_iterations: int = 8
    icp_max_distance_mm: float = 12.0
    match_max_distance_mm: float = 8.0
    depth_stride: int = 2
    min_depth_mm: float = 200.0
    max_depth_mm: float = 1500.0
    gate_min_fitness: float = 0.5
    gate_max_rmse_mm: float = 4.0
    gate_max_landmark_px: float = 6.0

    def __post_init__(self) -> None:
        if self.alternations < 1 or self.icp_iterations < 1:
            raise ValueError("alternations and icp_iterations must be >= 1")
        if not 0 < self.min_depth_mm < self.max_depth_mm:
            raise ValueError("need 0 < min_depth_mm < max_depth_mm")


@dataclass(frozen=True)
class FitQuality:
    """How well a frame was fitted, and whether to trust it."""

    fitness: float  # ICP fitness: share of rig face points with a match (nan: no depth)
    rmse_mm: float  # ICP inlier RMSE, mm
    landmark_px: float  # median landmark reprojection error (nan: no landmarks)
    trusted: bool
    reason: str = ""  # why not trusted


@dataclass(frozen=True)
class FitResult:
    weights: F64  # (52,)
    pose: F64  # (6,) rx ry rz (rad) tx ty tz (mm)
    quality: FitQuality
    source: str  # "depth+landmarks", "depth", "landmarks"


class FrameFitter:
    """Fits one rig to frames of one camera.

    Args:
        neutral_mm, deltas_mm: the rig (``(V, 3)`` and ``(52, V, 3)``), usually a subject's
            personalized rig.
        face_vertices: indices of the vertices that take part (the face, not the back of
            the head or the neck).
        landmark_vertices: the rig's landmark vertex indices, in the landmark source's order.
        calibration: the RGB camera (depth is registered to it).
    """

    def __init__(
        self,
        neutral_mm: F64,
        deltas_mm: npt.NDArray[np.floating],
        face_vertices: npt.NDArray[np.integer],
        landmark_vertices: npt.NDArray[np.integer],
        calibration: CameraCalibration,
        cfg: FitConfig | None = None,
    ) -> None:
        self.cfg = cfg or FitConfig()
        self.calibration = calibration
        self.face = np.asarray(face_vertices, dtype=np.int64)
        self.neutral = np.asarray(neutral_mm, dtype=np.float64)[self.face]
        self.deltas = np.asarray(deltas_mm, dtype=np.float64)[:, self.face]
        self.lm_neutral = np.asarray(neutral_mm, dtype=np.float64)[landmark_vertices]
        self.lm_deltas = np.asarray(deltas_mm, dtype=np.float64)[:, landmark_vertices]
        self._deltas_flat = self.deltas.reshape(self.deltas.shape[0], -1)
        self._cache_depth_id: int | None = None

    # -- observation -------------------------------------------------------------------

    def depth_points(
        self, depth_mm: npt.NDArray[np.uint16]
    ) -> tuple[F64, F64, npt.NDArray[np.bool_]]:
        """Back-project a depth image: camera-frame points (H, W, 3), normals (H, W, 3) from
        the image's neighbours, and where both are valid."""
        cal = self.calibration.scaled(depth_mm.shape[1], depth_mm.shape[0])
        z = depth_mm.astype(np.float64)
        h, w = z.shape
        u = np.arange(w, dtype=np.float64)[None, :]
        v = np.arange(h, dtype=np.float64)[:, None]
        pts = np.empty((h, w, 3))
        pts[..., 0] = (u - cal.cx) / cal.fx * z
        pts[..., 1] = (v - cal.cy) / cal.fy * z
        pts[..., 2] = z
        valid = (z > self.cfg.min_depth_mm) & (z < self.cfg.max_depth_mm)
        # normals from central differences; a step of more than 20 mm is a depth edge
        du = np.zeros_like(pts)
        dv = np.zeros_like(pts)
        du[:, 1:-1] = pts[:, 2:] - pts[:, :-2]
        dv[1:-1] = pts[2:] - pts[:-2]
        n = np.cross(du, dv)
        norm = np.linalg.norm(n, axis=-1)
        ok = valid.copy()
        ok[:, 1:-1] &= valid[:, 2:] & valid[:, :-2]
        ok[1:-1] &= valid[2:] & valid[:-2]
        ok[:, 0] = ok[:, -1] = ok[0] = ok[-1] = False
        ok &= (np.abs(du[..., 2]) < 20) & (np.abs(dv[..., 2]) < 20) & (norm > 1e-9)
        n = n / np.where(norm > 1e-9, norm, 1.0)[..., None]
        n[n[..., 2] > 0] *= -1  # face the camera
        return pts, n, ok

    # -- model -------------------------------------------------------------------------

    def vertices(self, weights: F64) -> F64:
        """Face vertices in the head frame for ``weights``."""
        return self.neutral + (weights @ self._deltas_flat).reshape(-1, 3)

    # -- fitting -----------------------------------------------------------------------

    def _associate(
        self, cam: F64, pts: F64, normals: F64, ok: npt.NDArray[np.bool_], max_dist: float
    ) -> tuple[npt.NDArray[np.int64], F64, F64]:
        """Projective association: each posed rig vertex meets the depth pixel it projects to.

        Returns the indices of matched vertices and their observed points and normals.
        """
        h, w = ok.shape
        cal = self.calibration.scaled(w, h)
        uv = project(cam, cal)
        ui = np.round(uv[:, 0]).astype(np.int64)
        vi = np.round(uv[:, 1]).astype(np.int64)
        inside = (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h) & (cam[:, 2] > 0)
        idx = np.nonzero(inside)[0]
        ui, vi = ui[idx], vi[idx]
        good = ok[vi, ui]
        idx, ui, vi = idx[good], ui[good], vi[good]
        p = pts[vi, ui]
        m = normals[vi, ui]
        dist = np.einsum("ij,ij->i", cam[idx] - p, m)
        close = (np.abs(dist) < max_dist) & (np.linalg.norm(cam[idx] - p, axis=1) < 3 * max_dist)
        return idx[close], p[close], m[close]

    def _target_cloud(self, pts: F64, normals: F64, ok: npt.NDArray[np.bool_]) -> object:
        """The observed depth as an open3d point cloud with the image-gradient normals
        (cheaper than open3d's KD-tree normal estimation, and as good on a range image)."""
        import open3d as o3d

        s = self.cfg.depth_stride
        sel = ok[::s, ::s]
        cloud = o3d.geometry.PointCloud()
        cloud.points = o3d.utility.Vector3dVector(pts[::s, ::s][sel])
        cloud.normals = o3d.utility.Vector3dVector(normals[::s, ::s][sel])
        return cloud

    def _rigid(self, weights: F64, pose: F64, target: object) -> tuple[F64, float, float]:
        """Point-to-plane ICP (open3d's legacy pipeline) of the rig's face at ``weights`` onto
        the depth, from ``pose``. Returns the new pose, ICP fitness and inlier RMSE (mm).

        A robust (Tukey) kernel keeps hair, hands and the background from pulling.
        """
        import open3d as o3d

        reg = o3d.pipelines.registration
        rot = axis_angle_to_matrix(pose[:3])
        cam = self.vertices(weights) @ rot.T + pose[3:]
        source = o3d.geometry.PointCloud()
        source.points = o3d.utility.Vector3dVector(cam)
        result = reg.registration_icp(
            source,
            target,
            self.cfg.icp_max_distance_mm,
            np.eye(4),
            reg.TransformationEstimationPointToPlane(
                reg.TukeyLoss(k=self.cfg.icp_max_distance_mm / 2)
            ),
            reg.ICPConvergenceCriteria(max_iteration=self.cfg.icp_iterations),
        )
        delta = np.asarray(result.transformation)
        new_rot = delta[:3, :3] @ rot
        new_t = delta[:3, :3] @ pose[3:] + delta[:3, 3]
        new_pose = np.concatenate([matrix_to_axis_angle(new_rot), new_t])
        return new_pose, float(result.fitness), float(result.inlier_rmse)

    def fit(
        self,
        weights0: F64,
        pose0: F64,
        depth_mm: npt.NDArray[np.uint16] | None = None,
        landmarks_px: F64 | None = None,
        landmark_confidence: F64 | None = None,
        prior: F64 | None = None,
    ) -> FitResult:
        """Fit one frame, warm-started at ``(weights0, pose0)``.

        At least one of ``depth_mm`` and ``landmarks_px`` must be given.
        """
        if depth_mm is None and landmarks_px is None:
            raise ValueError("a frame fit needs depth or landmarks")
        cfg = self.cfg
        w = np.clip(np.asarray(weights0, dtype=np.float64), 0.0, 1.0)
        pose = np.asarray(pose0, dtype=np.float64).copy()
        depth_obs = self.depth_points(depth_mm) if depth_mm is not None else None
        target = self._target_cloud(*depth_obs) if depth_obs is not None else None
        icp = (float("nan"), float("nan"))
        for _ in range(cfg.alternations):
            if target is not None:
                pose, *stats = self._rigid(w, pose, target)
                icp = (stats[0], stats[1])
            rot = axis_angle_to_matrix(pose[:3])
            t = pose[3:]
            depth_rows = None
            if depth_obs is not None:
                cam = self.vertices(w) @ rot.T + t
                idx, p, m = self._associate(cam, *depth_obs, cfg.match_max_distance_mm)
                depth_rows = depth_equations(rot, t, self.neutral[idx], self.deltas[:, idx], p, m)
                # average over matches so the weights of the terms do not depend on resolution
                depth_rows = (depth_rows[0] / np.sqrt(max(len(idx), 1) / 1000.0),
                              depth_rows[1] / np.sqrt(max(len(idx), 1) / 1000.0))  # fmt: skip
            lm_rows = None
            if landmarks_px is not None:
                lm_rows = landmark_equations(
                    rot,
                    t,
                    self.lm_neutral,
                    self.lm_deltas,
                    landmarks_px,
                    self.calibration,
                    landmark_confidence,
                )
            w = solve_blendshapes(cfg.solve, w, depth=depth_rows, landmarks=lm_rows, prior=prior)
            if depth_obs is None:
                pose = self._pose_from_landmarks(w, pose, landmarks_px, landmark_confidence)
        quality = self.quality(w, pose, icp, landmarks_px)
        source = "+".join(
            s for s, x in (("depth", depth_mm), ("landmarks", landmarks_px)) if x is not None
        )
        return FitResult(weights=w, pose=pose, quality=quality, source=source)

    def _pose_from_landmarks(
        self, w: F64, pose: F64, landmarks_px: F64 | None, confidence: F64 | None
    ) -> F64:
        """Refine the pose from 2-D landmarks alone (Gauss-Newton on reprojection error)."""
        if landmarks_px is None:
            return pose
        import cv2

        lm_head = self.lm_neutral + np.einsum("s,slk->lk", w, self.lm_deltas)
        keep = np.ones(len(lm_head), dtype=bool) if confidence is None else confidence > 0.3
        if keep.sum() < 6:
            return pose
        rvec = pose[:3].reshape(3, 1).copy()
        tvec = pose[3:].reshape(3, 1).copy()
        ok, rvec, tvec = cv2.solvePnP(
            lm_head[keep], landmarks_px[keep].astype(np.float64), self.calibration.K, None,
            rvec, tvec, useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE,
        )  # fmt: skip
        if not ok:
            return pose
        return np.concatenate([rvec.ravel(), tvec.ravel()])

    def quality(
        self, w: F64, pose: F64, icp: tuple[float, float], landmarks_px: F64 | None
    ) -> FitQuality:
        """The quality gate: ICP fitness and inlier RMSE of the last rigid step, and the
        median landmark reprojection error."""
        cfg = self.cfg
        fitness, rmse = icp
        reasons = []
        if not np.isnan(fitness):
            if fitness < cfg.gate_min_fitness:
                reasons.append(f"ICP fitness {fitness:.2f} < {cfg.gate_min_fitness}")
            if rmse > cfg.gate_max_rmse_mm:
                reasons.append(f"ICP inlier RMSE {rmse:.1f} mm > {cfg.gate_max_rmse_mm}")
        lm_px = float("nan")
        if landmarks_px is not None:
            rot = axis_angle_to_matrix(pose[:3])
            lm_cam = (self.lm_neutral + np.einsum("s,slk->lk", w, self.lm_deltas)) @ rot.T + pose[
                3:
            ]
            err = np.linalg.norm(project(lm_cam, self.calibration) - landmarks_px, axis=1)
            lm_px = float(np.median(err))
            if lm_px > cfg.gate_max_landmark_px:
                reasons.append(f"landmark residual {lm_px:.1f} px > {cfg.gate_max_landmark_px}")
        return FitQuality(fitness, rmse, lm_px, trusted=not reasons, reason="; ".join(reasons))
