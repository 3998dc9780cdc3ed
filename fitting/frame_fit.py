"""Per-frame fitting (paper §3): rigid ICP with point-to-plane constraints and the
blendshape solve, warm-started from the previous frame.

The observation of a frame is its registered depth (millimetres, the RGB camera's geometry),
optionally 2-D landmarks in RGB pixels, and the colour image (for the gaze: the iris moves in
the texture, not in the geometry).

:class:`FrameFitter` runs the stages, each its own module, read in the order data flows:

1. :mod:`fitting.fit_geometry`: the rig's arrays (vertices at weights and pose, landmarks,
   canonical points);
2. :mod:`fitting.pose_init`: a rigid start (open3d ICP) for a first frame or a lost track;
3. :mod:`fitting.ray_cast`: depth pairs by ray, through a cached head-frame scene;
4. :mod:`fitting.fit_rows`: the linearised point-to-plane and landmark rows, solved by
   :func:`fitting.solve.box_qp` (the pose an exactly solved block) in a few Gauss-Newton
   iterations (re-cast, re-solve) with a Geman-McClure weight per pair that keeps hair,
   hands and the background out. This is ICP with the blendshapes inside it;
5. :mod:`fitting.lip_seal`: sealed lips as a contact (depth frames) and from the image
   (colour-only frames);
6. :mod:`fitting.gaze`: the eyeLook* weights from the iris in the colour image;
7. :mod:`fitting.fit_quality`: the quality gate (ICP returns a result even when it failed).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from capture.messages import CameraCalibration
from fitting.arkit import GAZE_SHAPES, INDEX, N_BLENDSHAPES
from fitting.fit_geometry import FitGeometry, face_triangles
from fitting.fit_quality import DepthStats, FitQuality, GateConfig, QualityGate
from fitting.fit_rows import depth_rows, landmark_rows, push_rows
from fitting.gaze import IrisConfig, IrisGaze, PaintedIrisGaze
from fitting.geometry import axis_angle_to_matrix, matrix_to_axis_angle
from fitting.lip_seal import ImageSeal, ImageSealConfig, sealed_solution
from fitting.pose_init import coarse_pose
from fitting.ray_cast import CastConfig, Hits, RayCaster, reintersect
from fitting.rig import FaceRig, Region
from fitting.solve import SolveConfig, box_qp

F64 = npt.NDArray[np.float64]
N_POSE = 6
GAZE_METHODS = ("iris", "painted")

__all__ = ["GAZE_SHAPES", "FitConfig", "FitQuality", "FitResult", "FrameFitter", "face_triangles"]


@dataclass(frozen=True)
class FitConfig:
    """How a frame is fitted.

    Distances in mm. ``iterations`` Gauss-Newton steps (cast, solve) per depth frame;
    ``robust_mm`` the Geman-McClure scale of the depth pairs and ``max_residual_mm`` the
    distance beyond which a pair is not a match at all, except where the camera sees past
    the rig's lips: a pair on the fitted lips measured ``max_residual_mm`` to ``cavity_mm``
    behind them (into an open mouth) is free space the lips cannot be in, and pushes them
    apart by ``cavity_push_mm`` per iteration, through jawOpen and mouthClose only (0
    ``cavity_mm``: never). Why: dropped as outliers, such pairs left nothing to say that a
    face whose lips part wider than the rig's had opened, and the seal test kept it sealed
    (a fifth of a tuning take's open frames). Pulled all the way to the depth behind,
    through every control, they rolled the lips in and pushed the jaw forward instead.
    See docs/labeller.md, "25 Dec, session 9: seen past the lips".
    Terms, per 1000 depth pairs:
    ``solve.w_depth`` (mm^2), ``solve.w_landmark`` (px^2, per landmark), ``solve.w_l1``
    (sum of weights), ``solve.w_prior`` (squared change from the previous frame).

    The quality gate flags a frame whose ICP fitness or inlier RMSE, or whose landmark
    residual (pixels, median), is worse than its bound.

    ``w_l1 = 4``: with 1 the shapes a take does not use fired at 0.05-0.16 to soak up the
    rig's small shape errors (MAE 0.044 against 0.024 on sim frames, true rig 0.026 against
    0.018). ``gaze_grey_weight`` (brightness against chroma in the iris split) 0.2: at 1
    the dark lid line passed for iris and biased vertical gaze up by 0.12-0.15.
    ``gaze_method``: ``iris`` finds the iris as a dark disc of anatomical size in the
    opening between the fitted lids (:class:`fitting.gaze.IrisGaze`, no model of how the
    eye is drawn); ``painted`` splits the rig's painted opening by chroma
    (:class:`fitting.gaze.PaintedIrisGaze`, the estimator before it, which assumes a
    painted disc: for comparison only). ``scene_rebuild_mm``/``scene_rebuild_rad``: how far the mesh may move (mm, any vertex)
    or the head turn (rad) before the cached ray-casting scene is rebuilt (0: every cast).
    """

    solve: SolveConfig = field(
        default_factory=lambda: SolveConfig(
            w_depth=1.0, w_landmark=0.02, w_l1=4.0, w_prior=0.002, sweeps=40, tol=1e-5
        )
    )
    iterations: int = 4
    recast_every: int = 1
    fine_iterations: int = 1
    depth_stride: int = 2
    coarse_stride: int = 3
    robust_mm: float = 3.0
    cavity_mm: float = 60.0
    cavity_push_mm: float = 1.5
    max_residual_mm: float = 15.0
    box_margin_px: int = 6
    min_depth_mm: float = 200.0
    max_depth_mm: float = 3000.0
    gaze: bool = True
    antagonist_l1_scale: float = 3.0
    gaze_grey_weight: float = 0.2
    gaze_method: str = "iris"
    gaze_recentre: int = 900
    gate_min_fitness: float = 0.6
    gate_max_rmse_mm: float = 3.0
    gate_max_landmark_px: float = 8.0
    gate_min_pairs: int = 300
    scene_rebuild_mm: float = 1.0
    seal_max_open: float = 0.08
    seal_tolerance: float = 0.4
    lips_min_pixels: int = 8
    lips_seal_sigma: float = 2.5
    scene_rebuild_rad: float = 0.05

    def __post_init__(self) -> None:
        if self.iterations < 1 or self.depth_stride < 1 or self.coarse_stride < 1:
            raise ValueError("iterations, depth_stride and coarse_stride must be >= 1")
        if not 0 < self.min_depth_mm < self.max_depth_mm:
            raise ValueError("need 0 < min_depth_mm < max_depth_mm")
        if self.robust_mm <= 0 or self.max_residual_mm <= 0:
            raise ValueError("robust_mm and max_residual_mm must be > 0")
        if self.cavity_mm < 0 or self.cavity_push_mm <= 0:
            raise ValueError("need cavity_mm >= 0 (0: off) and cavity_push_mm > 0")
        if self.gaze_method not in GAZE_METHODS:
            raise ValueError(f"gaze_method must be one of {GAZE_METHODS}")
        if self.scene_rebuild_mm < 0 or self.scene_rebuild_rad < 0:
            raise ValueError("scene_rebuild_mm and scene_rebuild_rad must be >= 0 (0: always)")


@dataclass(frozen=True)
class FitResult:
    weights: F64  # (52,)
    pose: F64  # (6,) rx ry rz (rad) tx ty tz (mm)
    quality: FitQuality
    source: str  # "depth+landmarks", "depth", "landmarks", plus "+gaze" when the iris was seen


# Antagonists (jawLeft/jawRight, mouthLeft/mouthRight) and the dimples move nearly the same
# depth points as other shapes in opposite senses: both active at once cancel out and only
# fit noise, so they pay a stronger L1.
_ANTAGONISTS = ("jawLeft", "jawRight", "mouthLeft", "mouthRight", "mouthDimpleLeft",
                "mouthDimpleRight", "tongueOut")  # fmt: skip


class FrameFitter:
    """Fits one rig to the frames of one camera (see the module docstring).

    Args:
        rig: the rig, usually the subject's personalized one.
        calibration: the RGB camera (depth is registered to it).
        cfg: the fit's settings.
    """

    def __init__(
        self, rig: FaceRig, calibration: CameraCalibration, cfg: FitConfig | None = None
    ) -> None:
        self.cfg = cfg = cfg or FitConfig()
        self.rig = rig
        self.calibration = calibration
        self.geo = FitGeometry(rig)
        self.caster = RayCaster(
            self.geo, calibration,
            CastConfig(depth_stride=cfg.depth_stride, box_margin_px=cfg.box_margin_px,
                       min_depth_mm=cfg.min_depth_mm, max_depth_mm=cfg.max_depth_mm,
                       rebuild_mm=cfg.scene_rebuild_mm, rebuild_rad=cfg.scene_rebuild_rad),
        )  # fmt: skip
        self.gate = QualityGate(
            self.geo, calibration,
            GateConfig(cfg.gate_min_fitness, cfg.gate_max_rmse_mm, cfg.gate_max_landmark_px,
                       cfg.gate_min_pairs),
        )  # fmt: skip
        self._l1_scale = np.ones(N_BLENDSHAPES)
        for name in _ANTAGONISTS:
            self._l1_scale[INDEX[name]] = cfg.antagonist_l1_scale
        self._gaze: IrisGaze | PaintedIrisGaze | None = None
        self._image_seal: ImageSeal | None = None
        # the rig's lips (the paint at each triangle's canonical centre), and the two
        # controls that part them
        centres = self.geo.canonical_vertices()[self.geo.faces].mean(axis=1)
        self._lip_tri = rig.paint_canonical(centres, np.zeros(N_BLENDSHAPES)) == Region.LIPS
        self._parting = N_POSE + np.array([INDEX["jawOpen"], INDEX["mouthClose"]])
        # diagnostics of the last sealed-lips test: (objective increase, free opening)
        self.last_seal: tuple[float, float] = (float("nan"), float("nan"))

    # -- the rig's geometry, for callers ---------------------------------------------------

    @property
    def lm_neutral(self) -> F64:
        return self.geo.lm_neutral

    @property
    def faces(self) -> npt.NDArray[np.int64]:
        return self.geo.faces

    @property
    def tris(self) -> npt.NDArray[np.int64]:
        return self.geo.tris

    @property
    def scene_builds(self) -> int:
        return self.caster.scene_builds

    def vertices(self, weights: F64) -> F64:
        return self.geo.vertices(weights)

    def posed(self, weights: F64, pose: F64) -> F64:
        return self.geo.posed(weights, pose)

    def landmarks_px(self, weights: F64, pose: F64) -> F64:
        """The fitted rig's 68 landmarks in the image (pixels)."""
        return self.geo.landmarks_px(weights, pose, self.calibration)

    def cast(self, weights: F64, pose: F64, depth_mm: npt.NDArray[np.uint16]) -> Hits:
        """The depth pairs of a frame at ``(weights, pose)``, a fresh scene (no cache)."""
        return self.caster.cast(self.geo.posed(weights, pose), depth_mm)

    # -- stages ----------------------------------------------------------------------------

    def coarse_pose(
        self, depth_mm: npt.NDArray[np.uint16], pose0: F64, weights: F64,
        distances_mm: tuple[float, ...] = (40.0, 15.0, 6.0),
    ) -> F64:  # fmt: skip
        """A rigid start (:func:`fitting.pose_init.coarse_pose`) around ``pose0``."""
        return coarse_pose(self.geo, self.calibration, depth_mm, pose0, weights,
                           min_depth_mm=self.cfg.min_depth_mm,
                           max_depth_mm=self.cfg.max_depth_mm,
                           distances_mm=distances_mm)  # fmt: skip

    def estimate_gaze(
        self, bgr: npt.NDArray[np.uint8], weights: F64, pose: F64,
        debug: dict[str, Any] | None = None,
    ) -> F64 | None:  # fmt: skip
        """The eyeLook* weights from the colour image (:mod:`fitting.gaze`); ``None`` when
        neither eye was seen."""
        if self._gaze is None:
            if self.cfg.gaze_method == "iris":
                self._gaze = IrisGaze(
                    self.geo, self.calibration, IrisConfig(recentre_readings=self.cfg.gaze_recentre)
                )
            else:
                self._gaze = PaintedIrisGaze(self.geo, self.calibration, self.cfg.gaze_grey_weight)
        return self._gaze(bgr, weights, pose, debug)

    def lips_sealed_in_image(
        self, bgr: npt.NDArray[np.uint8], w_open: F64, w_sealed: F64, pose: F64
    ) -> bool | None:
        """Whether the colour image shows the lips sealed (:class:`fitting.lip_seal.
        ImageSeal`); ``None``: the lips are not in view."""
        if self._image_seal is None:
            self._image_seal = ImageSeal(
                self.geo, self.calibration,
                ImageSealConfig(self.cfg.lips_min_pixels, self.cfg.lips_seal_sigma),
            )  # fmt: skip
        return self._image_seal(bgr, w_open, w_sealed, pose)

    def quality(
        self,
        w: F64,
        pose: F64,
        icp: tuple[float, float, int],
        landmarks_px: F64 | None,
        had_depth: bool = True,
    ) -> FitQuality:
        """The quality gate (:class:`fitting.fit_quality.QualityGate`) of a fit; ``icp`` is
        (fitness, inlier RMSE mm, pairs)."""
        return self.gate(w, pose, DepthStats(*icp), landmarks_px, had_depth)

    # -- the fit -------------------------------------------------------------------------

    def fit(
        self,
        weights0: F64,
        pose0: F64,
        depth_mm: npt.NDArray[np.uint16] | None = None,
        landmarks_px: F64 | None = None,
        landmark_confidence: F64 | None = None,
        prior: F64 | None = None,
        bgr: npt.NDArray[np.uint8] | None = None,
        prior_weight: float | F64 | None = None,
        locked: npt.NDArray[np.bool_] | None = None,
    ) -> FitResult:
        """Fit one frame, warm-started at ``(weights0, pose0)``.

        ``prior`` (default: ``weights0``) is what the weights are pulled towards with
        ``prior_weight`` (default ``cfg.solve.w_prior``; or 52 numbers, one per shape); a
        frame without depth is fitted from its landmarks with a strong prior (the
        interpolation of its depth neighbours).
        ``locked`` (52 bools) holds those weights at ``weights0`` (enrollment: the prompted
        expression is known, the pose is fitted).

        Raises:
            ValueError: neither depth nor landmarks were given.
        """
        if depth_mm is None and landmarks_px is None:
            raise ValueError("a frame fit needs depth or landmarks")
        cfg = self.cfg
        sc = cfg.solve
        w = np.clip(np.asarray(weights0, dtype=np.float64), 0.0, 1.0)
        pose = np.asarray(pose0, dtype=np.float64).copy()
        prior_w = w.copy() if prior is None else np.asarray(prior, dtype=np.float64)
        k_prior = sc.w_prior if prior_weight is None else prior_weight
        n = N_POSE + N_BLENDSHAPES
        lo = np.concatenate([np.full(N_POSE, -np.inf), np.zeros(N_BLENDSHAPES)])
        hi = np.concatenate([np.full(N_POSE, np.inf), np.ones(N_BLENDSHAPES)])
        lam = np.concatenate([np.zeros(N_POSE), 0.5 * sc.w_l1 * self._l1_scale])
        if bgr is not None and cfg.gaze:
            # gaze is the colour image's to say (below); the depth would only fit noise to it
            gi = N_POSE + np.asarray(GAZE_SHAPES)
            lo[gi] = hi[gi] = w[list(GAZE_SHAPES)]
        if locked is not None:
            li = N_POSE + np.nonzero(locked)[0]
            lo[li] = hi[li] = w[li - N_POSE]
        stats = (float("nan"), float("nan"), 0)
        iters = cfg.iterations if depth_mm is not None else 3
        for it in range(iters):
            rot = axis_angle_to_matrix(pose[:3])
            t = pose[3:]
            h = np.eye(n) * sc.ridge
            g = np.zeros(n)
            if depth_mm is not None:
                cam = self.posed(w, pose)
                if it % cfg.recast_every == 0:
                    # coarse to fine: sparser rays while the pose still moves, full density
                    # for the last iterations
                    fine = it >= iters - cfg.fine_iterations
                    stride = None if fine else cfg.coarse_stride
                    if cfg.scene_rebuild_mm > 0:
                        hits = self.caster.cast_cached(w, pose, depth_mm, stride)
                    else:
                        hits = self.caster.cast(cam, depth_mm, stride)
                else:
                    hits = reintersect(self.geo, hits, cam)
                if hits.n < 10:
                    stats = (0.0, float("nan"), 0)
                    break
                a, b, r0 = depth_rows(self.geo, hits, rot, t, w)
                inl = np.abs(r0) < cfg.max_residual_mm
                # Geman-McClure IRLS weight: ~1 inside robust_mm, falling off beyond
                s2 = cfg.robust_mm**2
                wt = np.where(inl, (s2 / (s2 + r0**2)) ** 2, 0.0)
                if cfg.cavity_mm > 0:  # seen past the lips: free space they cannot be in
                    behind = hits.z_obs - hits.z_rig
                    cav = self._lip_tri[hits.tri] & (behind >= cfg.max_residual_mm)
                    cav &= behind < cfg.cavity_mm
                    if cav.any():
                        a, b = push_rows(a, b, r0, cav, self._parting, w, cfg.cavity_push_mm)
                        wt = np.where(cav, 1.0, wt)
                        inl |= cav
                scale = sc.w_depth * 1000.0 / max(int(inl.sum()), 1)
                aw = a * (wt * scale)[:, None]
                h += aw.T @ a
                g += aw.T @ b
                close = np.abs(r0) < cfg.robust_mm
                rmse = float(np.sqrt(np.mean(r0[close] ** 2))) if close.any() else float("nan")
                stats = (float(close.mean()), rmse, int(close.sum()))
            if landmarks_px is not None:
                a, b = landmark_rows(self.geo, self.calibration, rot, t, w, landmarks_px,
                                     landmark_confidence)  # fmt: skip
                kl = sc.w_landmark if depth_mm is not None else 1.0
                h += kl * (a.T @ a)
                g += kl * (a.T @ b)
            if np.ndim(k_prior) > 0:  # one strength per shape (enrollment holds)
                k_vec = np.asarray(k_prior, dtype=np.float64)
                h[N_POSE:, N_POSE:] += np.diag(k_vec * 1000.0)
                g[N_POSE:] += k_vec * 1000.0 * prior_w
            elif k_prior > 0:
                h[N_POSE:, N_POSE:] += k_prior * 1000.0 * np.eye(N_BLENDSHAPES)
                g[N_POSE:] += k_prior * 1000.0 * prior_w
            x0 = np.concatenate([np.zeros(N_POSE), w])
            x = box_qp(h, g, lam, x0, lo=lo, hi=hi, polish_sweeps=2, free=N_POSE)
            if depth_mm is not None and cfg.seal_max_open > 0 and locked is None:
                x, seal = sealed_solution(h, g, lam, x, lo, hi, n_pose=N_POSE,
                                          max_open=cfg.seal_max_open,
                                          tolerance=cfg.seal_tolerance)  # fmt: skip
                if np.isfinite(seal[0]):
                    self.last_seal = seal
            dp = x[:N_POSE]
            w = x[N_POSE:]
            new_rot = axis_angle_to_matrix(dp[:3]) @ rot
            pose = np.concatenate([matrix_to_axis_angle(new_rot), t + dp[3:]])
            if np.abs(dp[:3]).max() < 1e-5 and np.abs(dp[3:]).max() < 0.01 and it >= 1:
                break
        # antagonists both active cancel out: keep only their difference (jaw and mouth
        # sideways are one signed motion each)
        for a_name, b_name in (("jawLeft", "jawRight"), ("mouthLeft", "mouthRight")):
            ia, ib = INDEX[a_name], INDEX[b_name]
            if locked is None or not (locked[ia] or locked[ib]):
                common = min(w[ia], w[ib])
                w[ia] -= common
                w[ib] -= common
        source = "+".join(
            s for s, x in (("depth", depth_mm), ("landmarks", landmarks_px)) if x is not None
        )
        if bgr is not None and cfg.gaze:
            gz = self.estimate_gaze(bgr, w, pose)
            if gz is not None:
                w = gz
                source += "+gaze"
        quality = self.quality(w, pose, stats, landmarks_px, depth_mm is not None)
        return FitResult(weights=w, pose=pose, quality=quality, source=source)
