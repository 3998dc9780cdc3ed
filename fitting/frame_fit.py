"""Per-frame fitting (paper §3): rigid ICP with point-to-plane constraints and the
blendshape solve, warm-started from the previous frame.

The observation of a frame is its registered depth (millimetres, the RGB camera's geometry),
optionally 2-D landmarks in RGB pixels, and the colour image (for the gaze: the iris moves in
the texture, not in the geometry).

Correspondences are by ray: every depth pixel inside the face's projected box (every
``depth_stride``-th) is cast into the posed rig mesh (open3d's RaycastingScene, back faces
culled), and the rig point it hits is paired with the point the sensor measured on the same
ray. That is exactly how a registered depth camera sees the surface, so a lip, a tooth or the
tongue seen through an open mouth pairs with the part of the rig that would be seen there,
and nothing hidden (inner lips, the back of the pocket) takes part. The rig point is a
barycentric mix of three vertices, so it is affine in the weights; with the pose linearised
(``R' = exp([w]x) R``, ``t' = t + tau``) each pair gives one point-to-plane row
``m . (p_rig(w, pose) - p_obs)`` in the 6 pose and 52 weight unknowns (``m``: the rig's
triangle normal). Gauss-Newton iterations re-cast and re-solve (:func:`fitting.solve.
gauss_seidel_box_l1` with the pose as an exactly solved block); a Geman-McClure weight per pair
keeps hair, hands and the background out. This is ICP (iterate: correspond, solve) with
the blendshapes inside it; the first frame, or a frame whose warm start is lost, starts with
open3d's rigid point-to-plane ICP from a coarse pose.

ICP returns a result even when it failed, so every fit carries its quality (fitness: the
share of the rig's visible face pixels with a depth inlier; inlier RMSE; landmark residual)
and a flag saying whether to trust it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from capture.messages import CameraCalibration
from fitting.arkit import INDEX, N_BLENDSHAPES
from fitting.geometry import axis_angle_to_matrix, matrix_to_axis_angle, project
from fitting.rig import FaceRig, Region
from fitting.solve import SolveConfig, box_qp

F64 = npt.NDArray[np.float64]
N_POSE = 6

# Shapes whose effect is mainly in the texture (the iris) or under the lids: the depth sees
# little of them, the gaze step estimates them from the colour image.
GAZE_SHAPES = tuple(
    INDEX[f"eyeLook{d}{s}"] for s in ("Left", "Right") for d in ("Down", "In", "Out", "Up")
)


@dataclass(frozen=True)
class FitConfig:
    """How a frame is fitted.

    Distances in mm. ``iterations`` Gauss-Newton steps (cast, solve) per depth frame;
    ``robust_mm`` the Geman-McClure scale of the depth pairs and ``max_residual_mm`` the
    distance beyond which a pair is not a match at all. Terms, per 1000 depth pairs:
    ``solve.w_depth`` (mm^2), ``solve.w_landmark`` (px^2, per landmark), ``solve.w_l1``
    (sum of weights), ``solve.w_prior`` (squared change from the previous frame).

    The quality gate flags a frame whose ICP fitness or inlier RMSE, or whose landmark
    residual (pixels, median), is worse than its bound.

    ``w_l1 = 4``: with 1 the shapes a take does not use fired at 0.05-0.16 to soak up the
    rig's small shape errors (MAE 0.044 against 0.024 on sim frames, true rig 0.026 against
    0.018). ``gaze_grey_weight`` (brightness against chroma in the iris split) 0.2: at 1
    the dark lid line passed for iris and biased vertical gaze up by 0.12-0.15.
    ``scene_rebuild_mm``/``scene_rebuild_rad``: how far the mesh may move (mm, any vertex)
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
    max_residual_mm: float = 15.0
    box_margin_px: int = 6
    min_depth_mm: float = 200.0
    max_depth_mm: float = 3000.0
    gaze: bool = True
    antagonist_l1_scale: float = 3.0
    gaze_grey_weight: float = 0.2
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
        if self.scene_rebuild_mm < 0 or self.scene_rebuild_rad < 0:
            raise ValueError("scene_rebuild_mm and scene_rebuild_rad must be >= 0 (0: always)")


@dataclass(frozen=True)
class FitQuality:
    """How well a frame was fitted, and whether to trust it."""

    fitness: float  # share of the rig's face pixels with a depth inlier (nan: no depth)
    rmse_mm: float  # inlier point-to-plane RMSE, mm
    landmark_px: float  # median landmark reprojection error (nan: no landmarks)
    trusted: bool
    reason: str = ""  # why not trusted


@dataclass(frozen=True)
class FitResult:
    weights: F64  # (52,)
    pose: F64  # (6,) rx ry rz (rad) tx ty tz (mm)
    quality: FitQuality
    source: str  # "depth+landmarks", "depth", "landmarks", plus "+gaze" when the iris was seen


def face_triangles(rig: FaceRig) -> npt.NDArray[np.int64]:
    """Indices of the triangles a camera in front can see: the face and the mouth pocket,
    not the back of the head (which halves the scene built every iteration)."""
    v = rig.neutral_mm
    centroid_z = v[rig.faces].mean(axis=1)[:, 2]
    return np.nonzero(centroid_z < 10.0)[0]


class FrameFitter:
    """Fits one rig to the frames of one camera.

    Args:
        rig: the rig, usually the subject's personalized one.
        calibration: the RGB camera (depth is registered to it).
        cfg: the fit's settings.
    """

    def __init__(
        self, rig: FaceRig, calibration: CameraCalibration, cfg: FitConfig | None = None
    ) -> None:
        self.cfg = cfg or FitConfig()
        self.rig = rig
        self.calibration = calibration
        self.neutral = np.asarray(rig.neutral_mm, dtype=np.float64)
        d = np.asarray(rig.deltas_mm, dtype=np.float32)
        self._deltas_flat = d.reshape(N_BLENDSHAPES, -1)
        self._deltas_vcs = np.ascontiguousarray(d.transpose(1, 2, 0))  # (V, 3, 52)
        self.tris = face_triangles(rig)
        self.faces = rig.faces.astype(np.int64)
        self.lm_idx = np.asarray(rig.landmark_vertices, dtype=np.int64)
        self.lm_neutral = self.neutral[self.lm_idx]
        self.lm_deltas = np.asarray(rig.deltas_mm, dtype=np.float64)[:, self.lm_idx]
        fv = np.unique(self.faces[self.tris])
        self._box_vertices = fv[self.neutral[fv, 2] < -40.0]  # the face's outline for the box
        # Antagonists (jawLeft/jawRight, mouthLeft/mouthRight) and the dimples move nearly
        # the same depth points as other shapes in opposite senses: both active at once
        # cancel out and only fit noise, so they pay a stronger L1.
        self._l1_scale = np.ones(N_BLENDSHAPES)
        for name in ("jawLeft", "jawRight", "mouthLeft", "mouthRight", "mouthDimpleLeft",
                     "mouthDimpleRight", "tongueOut"):  # fmt: skip
            self._l1_scale[INDEX[name]] = self.cfg.antagonist_l1_scale
        self._eye_cache: dict[str, Any] = {}
        self._canon_v: F64 | None = None
        # the largest vertex motion of each shape at weight 1 (mm): bounds how far the mesh
        # moved since the cached scene was built
        self._delta_max_mm = np.linalg.norm(d, axis=2).max(axis=1).astype(np.float64)
        self._scene_cache: dict[str, Any] | None = None
        self.scene_builds = 0
        # diagnostics of the last sealed-lips test: (objective increase, free opening)
        self.last_seal: tuple[float, float] = (float("nan"), float("nan"))

    # -- model -------------------------------------------------------------------------

    def canonical_vertices(self) -> F64:
        """Every vertex's canonical point (the rig's inverse warp), computed once: a hit's
        canonical point is the barycentric mix of its triangle's (the warp is smooth over a
        triangle), which spares the paint the inverse warp per pixel."""
        if self._canon_v is None:
            self._canon_v = self.rig.canonical_exact(self.neutral)
        return self._canon_v

    def _canonical_hits(self, tri: npt.NDArray[np.int64], bary: F64) -> F64:
        return np.einsum("nk,nkc->nc", bary, self.canonical_vertices()[self.faces[tri]])

    def vertices(self, weights: F64) -> F64:
        """All rig vertices in the head frame for ``weights``."""
        return self.neutral + (weights.astype(np.float32) @ self._deltas_flat).reshape(-1, 3)

    def posed(self, weights: F64, pose: F64) -> F64:
        rot = axis_angle_to_matrix(pose[:3])
        return self.vertices(weights) @ rot.T + pose[3:]

    # -- correspondences -----------------------------------------------------------------

    def _facing_tris(self, cam: F64) -> npt.NDArray[np.int64]:
        """The face triangles whose front faces the camera (``cam``: vertices in camera
        coordinates, the camera at the origin): back faces are culled from the ray casts."""
        f = self.faces[self.tris]
        a, b, c = cam[f[:, 0]], cam[f[:, 1]], cam[f[:, 2]]
        return self.tris[np.einsum("ij,ij->i", np.cross(b - a, c - a), a) < 0.0]

    def _scene(self, weights: F64, pose: F64) -> dict[str, Any]:
        """The ray-casting scene of the rig at ``weights``, in the head frame.

        Building the BVH is most of a cast's cost (about 85% at 10k triangles), so one scene
        serves every iteration of a frame, and the next frames too, while the geometry
        stays within ``cfg.scene_rebuild_mm`` of it (no vertex moved further) and the head has turned less than
        ``cfg.scene_rebuild_rad`` (the back-face culling is the build pose's). The rays are
        turned into the head frame instead of the mesh into the camera's; each hit is then
        re-intersected with its triangle at the current weights (:meth:`_reintersect`).
        """
        import open3d as o3d

        sc = self._scene_cache
        if sc is not None:
            dw = weights - sc["weights"]
            moved = 0.0
            if float(np.abs(dw) @ self._delta_max_mm) > self.cfg.scene_rebuild_mm:
                # the bound says it may have moved too far: measure it
                act = np.nonzero(np.abs(dw) > 1e-6)[0]
                disp = (dw[act].astype(np.float32) @ self._deltas_flat[act]).reshape(-1, 3)
                moved = float(np.sqrt((disp * disp).sum(axis=1).max()))
            turn = axis_angle_to_matrix(pose[:3]) @ sc["rot"].T
            angle = float(np.arccos(np.clip((np.trace(turn) - 1.0) / 2.0, -1.0, 1.0)))
            if moved <= self.cfg.scene_rebuild_mm and angle <= self.cfg.scene_rebuild_rad:
                return sc
        head = self.vertices(weights)
        rot = axis_angle_to_matrix(pose[:3])
        cam = head @ rot.T + pose[3:]
        tri_ids = self._facing_tris(cam)
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(head, dtype=np.float32)),
            o3d.core.Tensor(np.ascontiguousarray(self.faces[tri_ids]).astype(np.uint32)),
        )
        self._scene_cache = {"scene": scene, "tri_ids": tri_ids, "weights": weights.copy(),
                             "rot": rot}  # fmt: skip
        self.scene_builds += 1
        return self._scene_cache

    def _cast_cached(
        self,
        weights: F64,
        pose: F64,
        depth_mm: npt.NDArray[np.uint16],
        stride: int | None = None,
    ) -> dict[str, Any]:
        """:meth:`_cast` through the cached head-frame scene (:meth:`_scene`), the hits
        re-intersected with the rig at ``(weights, pose)``."""
        sc = self._scene(weights, pose)
        rot = axis_angle_to_matrix(pose[:3])
        cam = self.vertices(weights) @ rot.T + pose[3:]
        hits, _box = self._cast(cam, depth_mm, stride, scene=(sc, rot, pose[3:]))
        return self._reintersect(hits, cam)

    def _cast(
        self,
        cam: F64,
        depth_mm: npt.NDArray[np.uint16],
        stride: int | None = None,
        scene: tuple[dict[str, Any], F64, F64] | None = None,
    ) -> tuple[dict[str, Any], tuple[int, int, int, int]]:
        """Cast the depth pixels of the face's box into the posed mesh ``cam`` (camera frame).

        Returns per pixel with a measurement and a hit: the pixel's ray (z = 1), the
        measured and the rig's depth, the hit triangle and its barycentrics. With ``scene``
        (a :meth:`_scene` and the pose's rotation and translation) the rays are cast into
        that head-frame scene instead of a scene built from ``cam``.
        """
        import open3d as o3d

        cfg = self.cfg
        h, w = depth_mm.shape
        cal = self.calibration.scaled(w, h)
        uv = project(cam[self._box_vertices], cal)
        m = cfg.box_margin_px
        x0 = int(max(0, np.floor(uv[:, 0].min()) - m))
        x1 = int(min(w, np.ceil(uv[:, 0].max()) + m + 1))
        y0 = int(max(0, np.floor(uv[:, 1].min()) - m))
        y1 = int(min(h, np.ceil(uv[:, 1].max()) + m + 1))
        box = (x0, y0, x1, y1)
        empty: dict[str, Any] = {"n": 0}
        if x1 - x0 < 4 or y1 - y0 < 4:
            return empty, box
        s = cfg.depth_stride if stride is None else stride
        zs = depth_mm[y0:y1:s, x0:x1:s].astype(np.float64)
        vv, uu = np.nonzero((zs > cfg.min_depth_mm) & (zs < cfg.max_depth_mm))
        if vv.size == 0:
            return empty, box
        z_obs = zs[vv, uu]
        u = (x0 + uu * s).astype(np.float64)
        v = (y0 + vv * s).astype(np.float64)
        dirs = np.stack([(u - cal.cx) / cal.fx, (v - cal.cy) / cal.fy, np.ones_like(u)], axis=1)
        if scene is None:
            tri_ids = self._facing_tris(cam)
            rc = o3d.t.geometry.RaycastingScene()
            rc.add_triangles(
                o3d.core.Tensor(cam.astype(np.float32)),
                o3d.core.Tensor(np.ascontiguousarray(self.faces[tri_ids]).astype(np.uint32)),
            )
            rays = np.concatenate([np.zeros_like(dirs), dirs], axis=1).astype(np.float32)
            rot = np.eye(3)
        else:
            sc, rot, t = scene
            rc, tri_ids = sc["scene"], sc["tri_ids"]
            # the camera's rays in the head frame: origin R^T (0 - t), direction R^T d
            # (the same ray parameter, so t_hit is still the depth along z)
            origin = np.broadcast_to(-(rot.T @ t), dirs.shape)
            rays = np.concatenate([origin, dirs @ rot], axis=1).astype(np.float32)
        hit = rc.cast_rays(o3d.core.Tensor(rays), nthreads=1)
        t_hit = hit["t_hit"].numpy()
        ok = np.isfinite(t_hit)
        prim = hit["primitive_ids"].numpy()[ok]
        bary = hit["primitive_uvs"].numpy()[ok].astype(np.float64)
        return {
            "n": int(ok.sum()),
            "dirs": dirs[ok],
            "z_obs": z_obs[ok],
            "z_rig": t_hit[ok].astype(np.float64),
            "tri": tri_ids[prim],
            "bary": np.stack([1.0 - bary[:, 0] - bary[:, 1], bary[:, 0], bary[:, 1]], axis=1),
            "normal": hit["primitive_normals"].numpy()[ok].astype(np.float64) @ rot.T,
            "u": u[ok],
            "v": v[ok],
        }, box

    def _reintersect(self, hits: dict[str, Any], cam: F64) -> dict[str, Any]:
        """The same pixels on the same triangles after a small change of pose and weights:
        each ray meets its triangle's new plane (a cast costs a BVH build; this is cheap)."""
        if hits["n"] == 0:
            return hits
        f = self.faces[hits["tri"]]
        a, b, c = cam[f[:, 0]], cam[f[:, 1]], cam[f[:, 2]]
        nrm = np.cross(b - a, c - a)
        den = np.einsum("ij,ij->i", nrm, hits["dirs"])
        z = np.einsum("ij,ij->i", nrm, a) / np.where(np.abs(den) > 1e-12, den, 1e-12)
        out = dict(hits)
        out["z_rig"] = z
        out["normal"] = nrm
        return out

    # -- rows of the linearised problem ---------------------------------------------------

    def _depth_rows(
        self, hits: dict[str, Any], rot: F64, t: F64, weights: F64
    ) -> tuple[F64, F64, F64]:
        """Point-to-plane rows ``A [dpose, w] - b`` and each pair's residual (mm)."""
        d = hits["dirs"]
        m = hits["normal"]
        m = m / np.linalg.norm(m, axis=1, keepdims=True)
        p_rig = d * hits["z_rig"][:, None]
        p_obs = d * hits["z_obs"][:, None]
        r0 = np.einsum("ij,ij->i", m, p_rig - p_obs)
        arm = p_rig - t
        a_pose = np.concatenate([np.cross(arm, m), m], axis=1)
        m_head = (m @ rot).astype(np.float32)  # R' m
        vids = self.faces[hits["tri"]]  # (N, 3)
        bary = hits["bary"].astype(np.float32)
        a_w = np.zeros((len(r0), N_BLENDSHAPES), dtype=np.float32)
        for k in range(3):
            dk = self._deltas_vcs[vids[:, k]]  # (N, 3, 52)
            a_w += bary[:, k : k + 1] * np.einsum("nc,ncs->ns", m_head, dk, optimize=True)
        a_w64 = a_w.astype(np.float64)
        a = np.concatenate([a_pose, a_w64], axis=1)
        b = -r0 + a_w64 @ weights
        return a, b, r0

    def _landmark_rows(
        self,
        rot: F64,
        t: F64,
        weights: F64,
        observed_px: F64,
        confidence: F64 | None,
    ) -> tuple[F64, F64]:
        """Projective landmark rows (pixels, first order) in ``[dpose, w]``."""
        cal = self.calibration
        head = self.lm_neutral + np.einsum("s,slk->lk", weights, self.lm_deltas)
        cam = head @ rot.T + t
        z = np.maximum(cam[:, 2], 1.0)
        du = observed_px[:, 0] - cal.cx
        dv = observed_px[:, 1] - cal.cy
        zero = np.zeros_like(du)
        cu = np.stack([np.full_like(du, cal.fx), zero, -du], axis=1) / z[:, None]
        cv = np.stack([zero, np.full_like(dv, cal.fy), -dv], axis=1) / z[:, None]
        arm = cam - t
        dcam = np.einsum("ij,slj->lis", rot, self.lm_deltas, optimize=True)  # (L, 3, 52)
        rows, rhs = [], []
        for c in (cu, cv):
            r0 = np.einsum("ij,ij->i", c, cam)  # the residual now, px
            a_w = np.einsum("lc,lcs->ls", c, dcam)
            rows.append(np.concatenate([np.cross(arm, c), c, a_w], axis=1))
            rhs.append(-r0 + a_w @ weights)
        a = np.concatenate(rows)
        b = np.concatenate(rhs)
        if confidence is not None:
            cc = np.sqrt(np.clip(np.concatenate([confidence, confidence]), 0.0, 1.0))
            a, b = a * cc[:, None], b * cc
        return a, b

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
        prior_weight: float | None = None,
        locked: npt.NDArray[np.bool_] | None = None,
    ) -> FitResult:
        """Fit one frame, warm-started at ``(weights0, pose0)``.

        ``prior`` (default: ``weights0``) is what the weights are pulled towards with
        ``prior_weight`` (default ``cfg.solve.w_prior``); a frame without depth is fitted
        from its landmarks with a strong prior (the interpolation of its depth neighbours).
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
                        hits = self._cast_cached(w, pose, depth_mm, stride)
                    else:
                        hits, _box = self._cast(cam, depth_mm, stride)
                else:
                    hits = self._reintersect(hits, cam)
                if hits["n"] < 10:
                    stats = (0.0, float("nan"), 0)
                    break
                a, b, r0 = self._depth_rows(hits, rot, t, w)
                inl = np.abs(r0) < cfg.max_residual_mm
                # Geman-McClure IRLS weight: ~1 inside robust_mm, falling off beyond
                s2 = cfg.robust_mm**2
                wt = np.where(inl, (s2 / (s2 + r0**2)) ** 2, 0.0)
                scale = sc.w_depth * 1000.0 / max(int(inl.sum()), 1)
                aw = a * (wt * scale)[:, None]
                h += aw.T @ a
                g += aw.T @ b
                close = np.abs(r0) < cfg.robust_mm
                rmse = float(np.sqrt(np.mean(r0[close] ** 2))) if close.any() else float("nan")
                stats = (float(close.mean()), rmse, int(close.sum()))
            if landmarks_px is not None:
                a, b = self._landmark_rows(rot, t, w, landmarks_px, landmark_confidence)
                kl = sc.w_landmark if depth_mm is not None else 1.0
                h += kl * (a.T @ a)
                g += kl * (a.T @ b)
            if k_prior > 0:
                h[N_POSE:, N_POSE:] += k_prior * 1000.0 * np.eye(N_BLENDSHAPES)
                g[N_POSE:] += k_prior * 1000.0 * prior_w
            if depth_mm is None:
                # landmarks alone: keep the weights near the prior, the pose free
                pass
            x0 = np.concatenate([np.zeros(N_POSE), w])
            x = box_qp(h, g, lam, x0, lo=lo, hi=hi, polish_sweeps=2, free=N_POSE)
            if depth_mm is not None and cfg.seal_max_open > 0 and locked is None:
                x = self._maybe_sealed(h, g, lam, x, lo, hi)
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

    def _maybe_sealed(self, h: F64, g: F64, lam: F64, x: F64, lo: F64, hi: F64) -> F64:
        """The lips sealed (``mouthClose = jawOpen``) instead of the free solution ``x``
        when that explains the frame as well.

        Lips that touch are a contact, not a pair of numbers that happen to be equal: the
        free solve spreads the rig's small shape errors over jawOpen and mouthClose and
        leaves a closed mouth open by a few hundredths (or closed past contact). So when
        the free solution's opening ``jawOpen - mouthClose`` is within
        ``cfg.seal_max_open``, the model with one unknown fewer (both from one column, the
        sum of the two) is solved too and taken when its objective is higher by at most
        ``cfg.seal_tolerance`` (the objective's units: per-1000-pairs mm^2 / 2).
        """
        j, c = N_POSE + INDEX["jawOpen"], N_POSE + INDEX["mouthClose"]
        if abs(x[j] - x[c]) > self.cfg.seal_max_open or lo[c] == hi[c] or lo[j] == hi[j]:
            return x
        keep = np.array([i for i in range(len(x)) if i != c])
        tm = np.zeros((len(x), len(keep)))
        tm[keep, np.arange(len(keep))] = 1.0
        tm[c, int(np.nonzero(keep == j)[0][0])] = 1.0
        cvec = g - lam

        def f(v: F64) -> float:
            return float(0.5 * v @ h @ v - cvec @ v)

        hs = tm.T @ h @ tm
        gs = tm.T @ g
        ls = tm.T @ lam
        y0 = x[keep].copy()
        y0[keep == j] = 0.5 * (x[j] + x[c])
        y = box_qp(hs, gs, ls, y0, lo=lo[keep], hi=hi[keep], polish_sweeps=2, free=N_POSE)
        xs = tm @ y
        self.last_seal = (f(xs) - f(x), float(x[j] - x[c]))
        return xs if f(xs) - f(x) <= self.cfg.seal_tolerance else x

    # -- rigid start -----------------------------------------------------------------------

    def coarse_pose(self, depth_mm: npt.NDArray[np.uint16], pose0: F64, weights: F64) -> F64:
        """A rigid start for the first frame or a lost track: open3d's point-to-plane ICP
        (Tukey kernel) of the rig's face onto the depth around ``pose0``, coarse to fine."""
        import open3d as o3d

        reg = o3d.pipelines.registration
        h, w = depth_mm.shape
        cal = self.calibration.scaled(w, h)
        z = depth_mm.astype(np.float64)
        vv, uu = np.nonzero((z > self.cfg.min_depth_mm) & (z < self.cfg.max_depth_mm))
        if vv.size < 100:
            return pose0
        zz = z[vv, uu]
        pts = np.stack([(uu - cal.cx) / cal.fx * zz, (vv - cal.cy) / cal.fy * zz, zz], axis=1)
        # the near part of the scene: the face is what is closest to the camera
        near = zz < np.percentile(zz, 2) + 250.0
        target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts[near][::3]))
        target.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=8.0, max_nn=20))
        target.orient_normals_towards_camera_location(np.zeros(3))
        fv = self._box_vertices
        pose = np.asarray(pose0, dtype=np.float64).copy()
        for dist in (40.0, 15.0, 6.0):
            rot = axis_angle_to_matrix(pose[:3])
            src = o3d.geometry.PointCloud(
                o3d.utility.Vector3dVector(self.vertices(weights)[fv] @ rot.T + pose[3:])
            )
            res = reg.registration_icp(
                src, target, dist, np.eye(4),
                reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=dist / 2)),
                reg.ICPConvergenceCriteria(max_iteration=30),
            )  # fmt: skip
            dlt = np.asarray(res.transformation)
            pose = np.concatenate(
                [matrix_to_axis_angle(dlt[:3, :3] @ rot), dlt[:3, :3] @ pose[3:] + dlt[:3, 3]]
            )
        return pose

    # -- gaze ----------------------------------------------------------------------------

    def estimate_gaze(
        self,
        bgr: npt.NDArray[np.uint8],
        weights: F64,
        pose: F64,
        debug: dict[str, Any] | None = None,
    ) -> F64 | None:
        """The eyeLook* weights from where the iris is in the colour image.

        The rig paints the iris as a dark disc that slides over the eye opening (canonical
        coordinates: ``GAZE_X_MM``/``GAZE_Y_MM`` of travel at weight 1), so depth cannot see
        gaze. Each eye's opening is cast into the posed rig; every pixel there gets its
        canonical surface point, and the iris centre is the disc position that best splits
        the opening's pixels into iris (coloured or dark) and sclera (bright grey), by a grid
        search with a parabolic refinement. An eye
        with too small an opening (a blink) keeps the weights it had. Returns the new 52
        weights, or ``None`` when neither eye was seen.
        """
        import open3d as o3d

        from fitting.rig_mesh import (
            EYE_X_MM,
            EYE_Y_MM,
            GAZE_X_MM,
            GAZE_Y_MM,
            IRIS_RADIUS_MM,
        )

        rig = self.rig
        cam = self.posed(weights, pose)
        cal = self.calibration.scaled(bgr.shape[1], bgr.shape[0])
        img = bgr.astype(np.float32)
        cfg_gaze_grey = self.cfg.gaze_grey_weight
        # one grid of conjugate iris shifts (both eyes move together), in canonical mm
        sx = np.linspace(-1.0, 1.0, 33) * GAZE_X_MM
        sy = np.linspace(-1.0, 1.0, 25) * GAZE_Y_MM
        gx, gy = np.meshgrid(sx, sy, indexing="ij")
        per_eye: list[tuple[F64, Any, float]] = []
        eyes = 0
        scene = None
        for sgn, side in ((1.0, "Left"), (-1.0, "Right")):
            ex = sgn * EYE_X_MM
            if side not in self._eye_cache:
                q = self.canonical_vertices()
                near = (np.abs(q[:, 0] - ex) < 18.0) & (np.abs(q[:, 1] - EYE_Y_MM) < 14.0)
                near &= q[:, 2] < -60.0
                self._eye_cache[side] = np.nonzero(near)[0]
            ids = self._eye_cache[side]
            if "tris" not in self._eye_cache:
                q = self.canonical_vertices()
                near = (np.abs(np.abs(q[:, 0]) - EYE_X_MM) < 20.0) & (
                    np.abs(q[:, 1] - EYE_Y_MM) < 16.0
                )
                near &= q[:, 2] < -50.0
                tri_near = near[self.faces[self.tris]].all(axis=1)
                self._eye_cache["tris"] = self.tris[tri_near]
            if ids.size < 10:
                continue
            uv = project(cam[ids], cal)
            x0, y0 = np.floor(uv.min(axis=0)).astype(int)
            x1, y1 = np.ceil(uv.max(axis=0)).astype(int) + 1
            x0, y0 = max(x0, 0), max(y0, 0)
            x1, y1 = min(x1, bgr.shape[1]), min(y1, bgr.shape[0])
            if x1 - x0 < 6 or y1 - y0 < 4:
                continue
            if scene is None:
                scene = o3d.t.geometry.RaycastingScene()
                scene.add_triangles(
                    o3d.core.Tensor(cam.astype(np.float32)),
                    o3d.core.Tensor(self.faces[self._eye_cache["tris"]].astype(np.uint32)),
                )
            vv, uu = np.mgrid[y0:y1, x0:x1]
            uu = uu.ravel().astype(np.float64)
            vv = vv.ravel().astype(np.float64)
            dirs = np.stack(
                [(uu - cal.cx) / cal.fx, (vv - cal.cy) / cal.fy, np.ones_like(uu)], axis=1
            )
            rays = np.concatenate([np.zeros_like(dirs), dirs], axis=1).astype(np.float32)
            hit = scene.cast_rays(o3d.core.Tensor(rays), nthreads=1)
            ok = np.isfinite(hit["t_hit"].numpy())
            if ok.sum() < 20:
                continue
            tri = self._eye_cache["tris"][hit["primitive_ids"].numpy()[ok]]
            bc = hit["primitive_uvs"].numpy()[ok].astype(np.float64)
            bary = np.stack([1.0 - bc[:, 0] - bc[:, 1], bc[:, 0], bc[:, 1]], axis=1)
            q_all = self._canonical_hits(tri, bary)
            lab = rig.paint_canonical(q_all, weights)
            opening = np.isin(lab, (Region.SCLERA, Region.IRIS, Region.PUPIL))
            if opening.sum() < 25:
                continue  # closed or too small to see: keep the solve's values
            q = q_all[opening]
            bgr_op = img[vv[ok][opening].astype(int), uu[ok][opening].astype(int)]  # (K, 3)
            grey_op = bgr_op.mean(axis=1, keepdims=True)
            # colour features: the chroma (the iris is coloured, the sclera grey, and shading
            # under the lid or a highlight change it little) and, weakly, the brightness
            val = np.concatenate([bgr_op - grey_op, cfg_gaze_grey * grey_op], axis=1)
            per_eye.append((q, val, ex))
            eyes += 1
        if eyes == 0:
            return None

        def score(flat: npt.NDArray[np.int64]) -> F64:
            # score of each shift: the split's between-class spread in colour (Otsu's
            # criterion with a soft-edged disc as the split), which needs no model of the
            # iris colour and survives a specular highlight on it; summed over the eyes
            out = np.zeros(flat.size)
            for q, val, ex in per_eye:
                d = np.sqrt(
                    (q[None, :, 0] - ex - gx.reshape(-1)[flat, None]) ** 2
                    + (q[None, :, 1] - EYE_Y_MM - gy.reshape(-1)[flat, None]) ** 2
                )
                inside = np.clip((IRIS_RADIUS_MM - d) / 1.2 + 0.5, 0.0, 1.0).astype(np.float32)
                n_in = inside.sum(axis=1)
                n_out = inside.shape[1] - n_in
                s_in = inside @ val
                mean_in = s_in / np.maximum(n_in, 1e-6)[:, None]
                mean_out = (val.sum(axis=0)[None] - s_in) / np.maximum(n_out, 1e-6)[:, None]
                sc = np.linalg.norm(mean_in - mean_out, axis=1) * np.sqrt(n_in * n_out)
                sc /= inside.shape[1]
                sc[(n_in < 3) | (n_out < 3)] = 0.0
                out += sc
            return out

        # coarse to fine: every 4th shift each way, then the full grid within 4 steps of
        # the best (the score is smooth at the iris's scale; 144 shifts instead of 825)
        sc2 = np.full(gx.shape, -np.inf)
        ci, cj = np.meshgrid(np.arange(0, len(sx), 4), np.arange(0, len(sy), 4), indexing="ij")
        flat = np.ravel_multi_index((ci.ravel(), cj.ravel()), gx.shape)
        sc2.reshape(-1)[flat] = score(flat)
        i0, j0 = np.unravel_index(int(np.argmax(sc2)), gx.shape)
        fi, fj = np.meshgrid(
            np.arange(max(i0 - 4, 0), min(i0 + 5, len(sx))),
            np.arange(max(j0 - 4, 0), min(j0 + 5, len(sy))),
            indexing="ij",
        )
        flat = np.ravel_multi_index((fi.ravel(), fj.ravel()), gx.shape)
        sc2.reshape(-1)[flat] = score(flat)
        if debug is not None:
            debug["score"] = sc2
        i, j = np.unravel_index(int(np.argmax(sc2)), gx.shape)
        ix = sx[i] + _parabola(sc2[max(i - 1, 0) : i + 2, j], i, len(sx)) * (sx[1] - sx[0])
        iy = sy[j] + _parabola(sc2[i, max(j - 1, 0) : j + 2], j, len(sy)) * (sy[1] - sy[0])
        out = weights.copy()
        for sgn, side in ((1.0, "Left"), (-1.0, "Right")):
            horiz = float(np.clip(sgn * ix / GAZE_X_MM, -1.0, 1.0))  # out - in
            vert = float(np.clip(iy / GAZE_Y_MM, -1.0, 1.0))  # down - up
            out[INDEX["eyeLookOut" + side]] = max(horiz, 0.0)
            out[INDEX["eyeLookIn" + side]] = max(-horiz, 0.0)
            out[INDEX["eyeLookDown" + side]] = max(vert, 0.0)
            out[INDEX["eyeLookUp" + side]] = max(-vert, 0.0)
        return out

    # -- lips --------------------------------------------------------------------------

    def lips_sealed_in_image(
        self, bgr: npt.NDArray[np.uint8], w_open: F64, w_sealed: F64, pose: F64
    ) -> bool | None:
        """Whether the colour image shows the lips sealed (``w_sealed``) rather than parted
        (``w_open``), for a colour frame without depth (its weights are interpolated, and
        between a sealed and a parted depth frame the interpolation parts the lips halfway).

        The rig paints the mouth: with the lips parted some pixels see the pocket (teeth,
        tongue, the dark cavity) that the sealed lips cover. Those pixels are cast into the
        posed rig under both hypotheses; where they differ, the image is lip-coloured (near
        the mean of the pixels that are lip under both, within ``cfg.lips_seal_sigma`` of
        their spread) if the lips are sealed. When fewer than ``cfg.lips_min_pixels`` pixels
        tell the two apart, the parting is below what the camera resolves: sealed (the
        caller asks only next to a sealed depth frame). ``None``: the lips are not in view.
        """
        import open3d as o3d

        if "mouth_tris" not in self._eye_cache:
            q = self.canonical_vertices()
            near = (np.abs(q[:, 0]) < 34.0) & (q[:, 1] > 22.0) & (q[:, 1] < 82.0)
            tri_near = near[self.faces[self.tris]].all(axis=1)
            self._eye_cache["mouth_tris"] = self.tris[tri_near]
            self._eye_cache["mouth_v"] = np.nonzero(near & (q[:, 2] < -40.0))[0]
        tris = self._eye_cache["mouth_tris"]
        cal = self.calibration.scaled(bgr.shape[1], bgr.shape[0])
        labels = []
        box = None
        cams = [self.posed(w, pose) for w in (w_open, w_sealed)]
        for cam in cams:
            uv = project(cam[self._eye_cache["mouth_v"]], cal)
            b = np.concatenate([np.floor(uv.min(axis=0)), np.ceil(uv.max(axis=0)) + 1])
            box = b if box is None else np.concatenate([np.minimum(box[:2], b[:2]),
                                                        np.maximum(box[2:], b[2:])])  # fmt: skip
        assert box is not None
        x0, y0 = max(int(box[0]), 0), max(int(box[1]), 0)
        x1, y1 = min(int(box[2]), bgr.shape[1]), min(int(box[3]), bgr.shape[0])
        if x1 - x0 < 6 or y1 - y0 < 4:
            return None
        vv, uu = np.mgrid[y0:y1, x0:x1]
        uu, vv = uu.ravel(), vv.ravel()
        dirs = np.stack([(uu - cal.cx) / cal.fx, (vv - cal.cy) / cal.fy, np.ones(uu.size)], axis=1)
        rays = o3d.core.Tensor(
            np.concatenate([np.zeros_like(dirs), dirs], axis=1).astype(np.float32)
        )
        for cam, w in zip(cams, (w_open, w_sealed), strict=True):
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(
                o3d.core.Tensor(cam.astype(np.float32)),
                o3d.core.Tensor(self.faces[tris].astype(np.uint32)),
            )
            hit = scene.cast_rays(rays, nthreads=1)
            ok = np.isfinite(hit["t_hit"].numpy())
            lab = np.full(uu.size, 255, dtype=np.uint8)
            if ok.any():
                tri = tris[hit["primitive_ids"].numpy()[ok]]
                bc = hit["primitive_uvs"].numpy()[ok].astype(np.float64)
                bary = np.stack([1.0 - bc[:, 0] - bc[:, 1], bc[:, 0], bc[:, 1]], axis=1)
                lab[ok] = self.rig.paint_canonical(self._canonical_hits(tri, bary), w)
            labels.append(lab)
        pocket = (Region.MOUTH_INTERIOR, Region.TEETH, Region.TONGUE)
        differ = np.isin(labels[0], pocket) & (labels[1] == Region.LIPS)
        lips = (labels[0] == Region.LIPS) & (labels[1] == Region.LIPS)
        if lips.sum() < 20:
            return None
        if differ.sum() < self.cfg.lips_min_pixels:
            # parted as interpolated, the lips would show no pocket the camera can resolve:
            # nothing in the image says they parted, so they stay in contact
            return True
        img = bgr[vv, uu].astype(np.float64)
        ref = img[lips]
        mu = ref.mean(axis=0)
        cov = np.cov(ref.T) + np.eye(3) * 4.0
        d = img[differ] - mu
        m2 = np.einsum("ni,ij,nj->n", d, np.linalg.inv(cov), d)
        return bool(np.mean(m2 < self.cfg.lips_seal_sigma**2) > 0.5)

    # -- quality -------------------------------------------------------------------------

    def quality(
        self,
        w: F64,
        pose: F64,
        icp: tuple[float, float, int],
        landmarks_px: F64 | None,
        had_depth: bool = True,
    ) -> FitQuality:
        """The quality gate: the depth fit's fitness and inlier RMSE, and the median
        landmark reprojection error."""
        cfg = self.cfg
        fitness, rmse, pairs = icp
        reasons = []
        if had_depth:
            if pairs < cfg.gate_min_pairs:
                reasons.append(f"{pairs} depth pairs < {cfg.gate_min_pairs} (no face in depth?)")
            if not fitness >= cfg.gate_min_fitness:
                reasons.append(f"ICP fitness {fitness:.2f} < {cfg.gate_min_fitness}")
            if not rmse <= cfg.gate_max_rmse_mm:
                reasons.append(f"ICP inlier RMSE {rmse:.1f} mm > {cfg.gate_max_rmse_mm}")
        lm_px = float("nan")
        if landmarks_px is not None:
            rot = axis_angle_to_matrix(pose[:3])
            head = self.lm_neutral + np.einsum("s,slk->lk", w, self.lm_deltas)
            err = np.linalg.norm(
                project(head @ rot.T + pose[3:], self.calibration) - landmarks_px, axis=1
            )
            lm_px = float(np.median(err))
            if lm_px > cfg.gate_max_landmark_px:
                reasons.append(f"landmark residual {lm_px:.1f} px > {cfg.gate_max_landmark_px}")
        return FitQuality(fitness, rmse, lm_px, trusted=not reasons, reason="; ".join(reasons))


def _parabola(y: F64, i: int, n: int) -> float:
    """Sub-step offset of a peak from three samples (0 at the edges of the grid)."""
    if len(y) < 3 or i == 0 or i == n - 1 or not np.all(np.isfinite(y)):
        return 0.0
    den = y[0] - 2 * y[1] + y[2]
    return float(np.clip(0.5 * (y[0] - y[2]) / den, -0.5, 0.5)) if den < 0 else 0.0
