"""The rig as the frame fit sees it: vertices at given weights and pose, the triangles a
camera in front can see, the landmark vertices, and each vertex's canonical point.

Everything here is arrays prepared once per rig (the deltas as float32 in the layouts the
fit multiplies them in) and pure functions of ``(weights, pose)``; the stages of a frame fit
(:mod:`fitting.ray_cast`, :mod:`fitting.fit_rows`, :mod:`fitting.gaze`, :mod:`fitting.lip_seal`,
:mod:`fitting.fit_quality`) read it, none of them changes it.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from capture.messages import CameraCalibration
from fitting.arkit import N_BLENDSHAPES
from fitting.geometry import axis_angle_to_matrix, project
from fitting.rig import FaceRig

F64 = npt.NDArray[np.float64]


def face_triangles(rig: FaceRig) -> npt.NDArray[np.int64]:
    """Indices of the triangles a camera in front can see: the face and the mouth pocket,
    not the back of the head (which halves the scene built every iteration)."""
    v = rig.neutral_mm
    centroid_z = v[rig.faces].mean(axis=1)[:, 2]
    return np.nonzero(centroid_z < 10.0)[0]


class FitGeometry:
    """One rig's arrays for the frame fit (head frame, mm)."""

    def __init__(self, rig: FaceRig) -> None:
        self.rig = rig
        self.neutral = np.asarray(rig.neutral_mm, dtype=np.float64)
        d = np.asarray(rig.deltas_mm, dtype=np.float32)
        self.deltas_flat = d.reshape(N_BLENDSHAPES, -1)  # (52, 3V)
        self.deltas_vcs = np.ascontiguousarray(d.transpose(1, 2, 0))  # (V, 3, 52)
        self.tris = face_triangles(rig)
        self.faces = rig.faces.astype(np.int64)
        self.lm_idx = np.asarray(rig.landmark_vertices, dtype=np.int64)
        self.lm_neutral = self.neutral[self.lm_idx]
        self.lm_deltas = np.asarray(rig.deltas_mm, dtype=np.float64)[:, self.lm_idx]
        fv = np.unique(self.faces[self.tris])
        self.box_vertices = fv[self.neutral[fv, 2] < -40.0]  # the face's outline for the box
        # the largest vertex motion of each shape at weight 1 (mm): bounds how far the mesh
        # moved since a cached scene was built
        self.delta_max_mm = np.linalg.norm(d, axis=2).max(axis=1).astype(np.float64)
        self._canon_v: F64 | None = None

    def vertices(self, weights: F64) -> F64:
        """All rig vertices in the head frame for ``weights``."""
        return self.neutral + (weights.astype(np.float32) @ self.deltas_flat).reshape(-1, 3)

    def posed(self, weights: F64, pose: F64) -> F64:
        """All rig vertices in the camera frame."""
        rot = axis_angle_to_matrix(pose[:3])
        return self.vertices(weights) @ rot.T + pose[3:]

    def landmarks_px(self, weights: F64, pose: F64, calibration: CameraCalibration) -> F64:
        """The rig's 68 landmark vertices projected into the image (pixels)."""
        rot = axis_angle_to_matrix(pose[:3])
        head = self.lm_neutral + np.einsum("s,slk->lk", weights, self.lm_deltas)
        return project(head @ rot.T + pose[3:], calibration)

    def canonical_vertices(self) -> F64:
        """Every vertex's canonical point (the rig's inverse warp), computed once: a hit's
        canonical point is the barycentric mix of its triangle's (the warp is smooth over a
        triangle), which spares the per-pixel inverse warp."""
        if self._canon_v is None:
            self._canon_v = self.rig.canonical_exact(self.neutral)
        return self._canon_v

    def canonical_hits(self, tri: npt.NDArray[np.int64], bary: F64) -> F64:
        """Canonical points of ray hits (triangle ids and barycentrics)."""
        return np.einsum("nk,nkc->nc", bary, self.canonical_vertices()[self.faces[tri]])

    def facing_tris(
        self, cam: F64, tris: npt.NDArray[np.int64] | None = None
    ) -> npt.NDArray[np.int64]:
        """The triangles (of ``tris``, default the face's) whose front faces the camera
        (``cam``: vertices in camera coordinates, the camera at the origin): back faces are
        culled from the ray casts."""
        tris = self.tris if tris is None else tris
        f = self.faces[tris]
        a, b, c = cam[f[:, 0]], cam[f[:, 1]], cam[f[:, 2]]
        return tris[np.einsum("ij,ij->i", np.cross(b - a, c - a), a) < 0.0]


def barycentrics(primitive_uvs: npt.NDArray[np.float32]) -> F64:
    """open3d's hit ``primitive_uvs`` (u, v) as three barycentric weights (1-u-v, u, v)."""
    bc = primitive_uvs.astype(np.float64)
    return np.stack([1.0 - bc[:, 0] - bc[:, 1], bc[:, 0], bc[:, 1]], axis=1)


def pixel_rays(uu: F64, vv: F64, cal: CameraCalibration) -> F64:
    """Rays (origin at the camera, direction with z = 1) of pixels, as open3d's (N, 6)."""
    dirs = np.stack([(uu - cal.cx) / cal.fx, (vv - cal.cy) / cal.fy, np.ones_like(uu)], axis=1)
    return np.concatenate([np.zeros_like(dirs), dirs], axis=1).astype(np.float32)
