"""Depth correspondences by ray (paper §3's ICP pairs, the way a registered depth camera
sees the surface).

Every depth pixel inside the face's projected box (every ``stride``-th) is cast into the
posed rig mesh (open3d's RaycastingScene, back faces culled), and the rig point it hits is
paired with the point the sensor measured on the same ray. A lip, a tooth or the tongue seen
through an open mouth pairs with the part of the rig that would be seen there, and nothing
hidden (inner lips, the back of the pocket) takes part.

Building the BVH is most of a cast's cost (about 85% at 10k triangles), so
:class:`RayCaster` keeps one scene in the head frame and turns the camera's rays into it;
the scene serves every iteration of a frame, and the next frames too, while no vertex has
moved more than ``rebuild_mm`` since its build and the head has turned less than
``rebuild_rad`` (the back-face culling is the build pose's). Each hit is then
re-intersected with its triangle at the current weights (:func:`reintersect`).

A cast's result is a :class:`Hits`: per pixel with a measurement and a hit, its ray
(z = 1), the measured and the rig's depth, the hit triangle, its barycentrics and normal.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from capture.messages import CameraCalibration
from fitting.fit_geometry import FitGeometry, barycentrics
from fitting.geometry import axis_angle_to_matrix, project

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]


@dataclass(frozen=True)
class Hits:
    """Ray pairs of one cast (camera frame, mm); every array has one row per pair."""

    dirs: F64  # (N, 3) the pixel's ray, z = 1
    z_obs: F64  # measured depth
    z_rig: F64  # the rig's depth along the ray
    tri: I64  # hit triangle
    bary: F64  # (N, 3) barycentrics in it
    normal: F64  # (N, 3) the triangle's normal (not unit)
    u: F64
    v: F64

    @property
    def n(self) -> int:
        return int(self.z_obs.shape[0])

    def select(self, keep: npt.NDArray[np.bool_]) -> Hits:
        return Hits(*(getattr(self, k)[keep] for k in self.__dataclass_fields__))


def _no_hits() -> Hits:
    e3 = np.zeros((0, 3))
    e = np.zeros(0)
    return Hits(e3, e, e, np.zeros(0, dtype=np.int64), e3, e3, e, e)


@dataclass(frozen=True)
class CastConfig:
    """Which depth pixels take part (``FitConfig`` carries the same fields)."""

    depth_stride: int = 2
    box_margin_px: int = 6
    min_depth_mm: float = 200.0
    max_depth_mm: float = 3000.0
    rebuild_mm: float = 1.0
    rebuild_rad: float = 0.05


@dataclass
class _Scene:
    scene: Any  # open3d RaycastingScene of the head-frame mesh
    tri_ids: I64
    weights: F64
    rot: F64


def reintersect(geo: FitGeometry, hits: Hits, cam: F64) -> Hits:
    """The same pixels on the same triangles after a small change of pose and weights:
    each ray meets its triangle's new plane (a cast costs a BVH build; this is cheap)."""
    if hits.n == 0:
        return hits
    f = geo.faces[hits.tri]
    a, b, c = cam[f[:, 0]], cam[f[:, 1]], cam[f[:, 2]]
    nrm = np.cross(b - a, c - a)
    den = np.einsum("ij,ij->i", nrm, hits.dirs)
    z = np.einsum("ij,ij->i", nrm, a) / np.where(np.abs(den) > 1e-12, den, 1e-12)
    return replace(hits, z_rig=z, normal=nrm)


class RayCaster:
    """Casts a depth frame's face pixels into one rig (see the module docstring)."""

    def __init__(self, geo: FitGeometry, calibration: CameraCalibration, cfg: CastConfig) -> None:
        self.geo = geo
        self.calibration = calibration
        self.cfg = cfg
        self._scene: _Scene | None = None
        self.scene_builds = 0

    def cast_cached(
        self, weights: F64, pose: F64, depth_mm: npt.NDArray[np.uint16], stride: int | None = None
    ) -> Hits:
        """:meth:`cast` through the cached head-frame scene, the hits re-intersected with
        the rig at ``(weights, pose)``."""
        sc = self._cached_scene(weights, pose)
        rot = axis_angle_to_matrix(pose[:3])
        cam = self.geo.vertices(weights) @ rot.T + pose[3:]
        hits = self.cast(cam, depth_mm, stride, scene=(sc, rot, pose[3:]))
        return reintersect(self.geo, hits, cam)

    def _cached_scene(self, weights: F64, pose: F64) -> _Scene:
        import open3d as o3d

        geo, sc = self.geo, self._scene
        if sc is not None:
            dw = weights - sc.weights
            moved = 0.0
            if float(np.abs(dw) @ geo.delta_max_mm) > self.cfg.rebuild_mm:
                # the bound says it may have moved too far: measure it
                act = np.nonzero(np.abs(dw) > 1e-6)[0]
                disp = (dw[act].astype(np.float32) @ geo.deltas_flat[act]).reshape(-1, 3)
                moved = float(np.sqrt((disp * disp).sum(axis=1).max()))
            turn = axis_angle_to_matrix(pose[:3]) @ sc.rot.T
            angle = float(np.arccos(np.clip((np.trace(turn) - 1.0) / 2.0, -1.0, 1.0)))
            if moved <= self.cfg.rebuild_mm and angle <= self.cfg.rebuild_rad:
                return sc
        head = geo.vertices(weights)
        rot = axis_angle_to_matrix(pose[:3])
        tri_ids = geo.facing_tris(head @ rot.T + pose[3:])
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(head, dtype=np.float32)),
            o3d.core.Tensor(np.ascontiguousarray(geo.faces[tri_ids]).astype(np.uint32)),
        )
        self._scene = _Scene(scene, tri_ids, weights.copy(), rot)
        self.scene_builds += 1
        return self._scene

    def face_box(self, cam: F64, shape: tuple[int, int]) -> tuple[int, int, int, int]:
        """The face's projected box (x0, y0, x1, y1) in an image of ``shape`` (h, w)."""
        h, w = shape
        uv = project(cam[self.geo.box_vertices], self.calibration.scaled(w, h))
        m = self.cfg.box_margin_px
        x0 = int(max(0, np.floor(uv[:, 0].min()) - m))
        x1 = int(min(w, np.ceil(uv[:, 0].max()) + m + 1))
        y0 = int(max(0, np.floor(uv[:, 1].min()) - m))
        y1 = int(min(h, np.ceil(uv[:, 1].max()) + m + 1))
        return x0, y0, x1, y1

    def cast(
        self,
        cam: F64,
        depth_mm: npt.NDArray[np.uint16],
        stride: int | None = None,
        scene: tuple[_Scene, F64, F64] | None = None,
    ) -> Hits:
        """Cast the depth pixels of the face's box into the posed mesh ``cam`` (camera
        frame). With ``scene`` (a cached head-frame scene and the pose's rotation and
        translation) the rays are cast into it instead of a scene built from ``cam``."""
        import open3d as o3d

        cfg = self.cfg
        h, w = depth_mm.shape
        cal = self.calibration.scaled(w, h)
        x0, y0, x1, y1 = self.face_box(cam, (h, w))
        if x1 - x0 < 4 or y1 - y0 < 4:
            return _no_hits()
        s = cfg.depth_stride if stride is None else stride
        zs = depth_mm[y0:y1:s, x0:x1:s].astype(np.float64)
        vv, uu = np.nonzero((zs > cfg.min_depth_mm) & (zs < cfg.max_depth_mm))
        if vv.size == 0:
            return _no_hits()
        z_obs = zs[vv, uu]
        u = (x0 + uu * s).astype(np.float64)
        v = (y0 + vv * s).astype(np.float64)
        dirs = np.stack([(u - cal.cx) / cal.fx, (v - cal.cy) / cal.fy, np.ones_like(u)], axis=1)
        if scene is None:
            tri_ids = self.geo.facing_tris(cam)
            rc = o3d.t.geometry.RaycastingScene()
            rc.add_triangles(
                o3d.core.Tensor(cam.astype(np.float32)),
                o3d.core.Tensor(np.ascontiguousarray(self.geo.faces[tri_ids]).astype(np.uint32)),
            )
            rays = np.concatenate([np.zeros_like(dirs), dirs], axis=1).astype(np.float32)
            rot = np.eye(3)
        else:
            sc, rot, t = scene
            rc, tri_ids = sc.scene, sc.tri_ids
            # the camera's rays in the head frame: origin R^T (0 - t), direction R^T d
            # (the same ray parameter, so t_hit is still the depth along z)
            origin = np.broadcast_to(-(rot.T @ t), dirs.shape)
            rays = np.concatenate([origin, dirs @ rot], axis=1).astype(np.float32)
        hit = rc.cast_rays(o3d.core.Tensor(rays), nthreads=1)
        t_hit = hit["t_hit"].numpy()
        ok = np.isfinite(t_hit)
        prim = hit["primitive_ids"].numpy()[ok]
        return Hits(
            dirs=dirs[ok],
            z_obs=z_obs[ok],
            z_rig=t_hit[ok].astype(np.float64),
            tri=tri_ids[prim],
            bary=barycentrics(hit["primitive_uvs"].numpy()[ok]),
            normal=hit["primitive_normals"].numpy()[ok].astype(np.float64) @ rot.T,
            u=u[ok],
            v=v[ok],
        )
