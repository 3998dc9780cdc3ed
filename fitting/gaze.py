"""Gaze from the colour image: the eyeLook* weights from where the iris is.

The rig's eyeLook* shapes move the iris in the paint, not in the geometry, so neither depth
nor the landmarks see gaze.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from capture.messages import CameraCalibration
from fitting.arkit import INDEX
from fitting.fit_geometry import FitGeometry, barycentrics, pixel_rays
from fitting.geometry import project
from fitting.rig import Region

F64 = npt.NDArray[np.float64]

# Shapes whose effect is mainly in the texture (the iris) or under the lids: the depth sees
# little of them, the gaze step estimates them from the colour image.
GAZE_SHAPES = tuple(
    INDEX[f"eyeLook{d}{s}"] for s in ("Left", "Right") for d in ("Down", "In", "Out", "Up")
)


def gaze_weights(weights: F64, horiz_left: float, horiz_right: float, vert: float) -> F64:
    """``weights`` with the eight eyeLook* set from signed gaze (out - in per eye, down - up,
    each in [-1, 1] of the shapes' travel)."""
    out = weights.copy()
    for side, horiz in (("Left", horiz_left), ("Right", horiz_right)):
        h = float(np.clip(horiz, -1.0, 1.0))
        v = float(np.clip(vert, -1.0, 1.0))
        out[INDEX["eyeLookOut" + side]] = max(h, 0.0)
        out[INDEX["eyeLookIn" + side]] = max(-h, 0.0)
        out[INDEX["eyeLookDown" + side]] = max(v, 0.0)
        out[INDEX["eyeLookUp" + side]] = max(-v, 0.0)
    return out


class PaintedIrisGaze:
    """The iris as the rig paints it: a disc that slides over the painted eye opening."""

    def __init__(
        self, geo: FitGeometry, calibration: CameraCalibration, grey_weight: float
    ) -> None:
        self.geo = geo
        self.calibration = calibration
        self.grey_weight = grey_weight
        self._eye_cache: dict[str, Any] = {}

    def __call__(
        self,
        bgr: npt.NDArray[np.uint8],
        weights: F64,
        pose: F64,
        debug: dict[str, Any] | None = None,
    ) -> F64 | None:
        """The eyeLook* weights from where the iris is in the colour image.

        The rig paints the iris as a dark disc that slides over the eye opening (canonical
        coordinates: ``GAZE_X_MM``/``GAZE_Y_MM`` of travel at weight 1). Each eye's opening
        is cast into the posed rig; every pixel there gets its canonical surface point, and
        the iris centre is the disc position that best splits the opening's pixels into iris
        (coloured or dark) and sclera (bright grey), by a grid search with a parabolic
        refinement. An eye with too small an opening (a blink) keeps the weights it had.
        Returns the new 52 weights, or ``None`` when neither eye was seen.
        """
        import open3d as o3d

        from fitting.rig_mesh import EYE_X_MM, EYE_Y_MM, GAZE_X_MM, GAZE_Y_MM, IRIS_RADIUS_MM

        geo = self.geo
        cam = geo.posed(weights, pose)
        cal = self.calibration.scaled(bgr.shape[1], bgr.shape[0])
        img = bgr.astype(np.float32)
        cfg_gaze_grey = self.grey_weight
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
                q = geo.canonical_vertices()
                near = (np.abs(q[:, 0] - ex) < 18.0) & (np.abs(q[:, 1] - EYE_Y_MM) < 14.0)
                near &= q[:, 2] < -60.0
                self._eye_cache[side] = np.nonzero(near)[0]
            ids = self._eye_cache[side]
            if "tris" not in self._eye_cache:
                q = geo.canonical_vertices()
                near = (np.abs(np.abs(q[:, 0]) - EYE_X_MM) < 20.0) & (
                    np.abs(q[:, 1] - EYE_Y_MM) < 16.0
                )
                near &= q[:, 2] < -50.0
                tri_near = near[geo.faces[geo.tris]].all(axis=1)
                self._eye_cache["tris"] = geo.tris[tri_near]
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
                    o3d.core.Tensor(geo.faces[self._eye_cache["tris"]].astype(np.uint32)),
                )
            vv, uu = np.mgrid[y0:y1, x0:x1]
            uu = uu.ravel().astype(np.float64)
            vv = vv.ravel().astype(np.float64)
            hit = scene.cast_rays(o3d.core.Tensor(pixel_rays(uu, vv, cal)), nthreads=1)
            ok = np.isfinite(hit["t_hit"].numpy())
            if ok.sum() < 20:
                continue
            tri = self._eye_cache["tris"][hit["primitive_ids"].numpy()[ok]]
            bary = barycentrics(hit["primitive_uvs"].numpy()[ok])
            q_all = geo.canonical_hits(tri, bary)
            lab = geo.rig.paint_canonical(q_all, weights)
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
        # out - in per eye (the left eye's out is +x), down - up
        return gaze_weights(weights, ix / GAZE_X_MM, -ix / GAZE_X_MM, iy / GAZE_Y_MM)


def _parabola(y: F64, i: int, n: int) -> float:
    """Sub-step offset of a peak from three samples (0 at the edges of the grid)."""
    if len(y) < 3 or i == 0 or i == n - 1 or not np.all(np.isfinite(y)):
        return 0.0
    den = y[0] - 2 * y[1] + y[2]
    return float(np.clip(0.5 * (y[0] - y[2]) / den, -0.5, 0.5)) if den < 0 else 0.0
