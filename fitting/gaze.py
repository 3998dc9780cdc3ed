"""Gaze from the colour image: the eyeLook* weights from where the iris is.

Neither depth nor the landmarks see gaze (the eyeball turns under the lids, the lids stay),
so the colour image must. :class:`IrisGaze` looks for the iris as a real eye shows it, with
no model of how the eye was drawn: inside each eye's opening (bounded by the fitted rig's
lids: its six eye landmarks, the lids' curves through them), a dark, roughly circular region
of the size an iris has at that distance, partly covered by the lids and carrying a
specular highlight (:func:`find_iris`). Its centre, back-projected onto the eye's plane in
the head frame, is an offset from where the rig's iris sits at rest; the rig's eyeLook*
shapes define how far the iris travels at weight 1 (``GAZE_X_MM`` / ``GAZE_Y_MM``).

The iris's size is anatomy, not a fitted constant: the visible iris of adults is 11.7 +-
0.5 mm across (horizontal visible iris diameter), so its radius in pixels follows from the
eye's depth; the search allows +-10% for the person and the cornea's magnification.

:class:`PaintedIrisGaze` is the estimator before this one (a disc slid over the rig's
painted eye opening, split by chroma): kept for comparison (``FitConfig.gaze_method``).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from capture.messages import CameraCalibration
from fitting.arkit import INDEX
from fitting.fit_geometry import FitGeometry, barycentrics, pixel_rays
from fitting.geometry import axis_angle_to_matrix, project
from fitting.rig import Region

F64 = npt.NDArray[np.float64]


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


# iBUG-68 eye contours: corner, upper lid, upper lid, corner, lower lid, lower lid
LEFT_EYE_LANDMARKS = slice(42, 48)  # the subject's left eye (+x), on the image's right
RIGHT_EYE_LANDMARKS = slice(36, 42)
IRIS_RADIUS_ANATOMY_MM = 11.7 / 2  # horizontal visible iris diameter of adults, 11.7 +- 0.5


@dataclass(frozen=True)
class IrisConfig:
    """How the iris is looked for (pixels unless said).

    ``radius_scales``: the radii tried, as shares of the anatomical one at the eye's depth.
    ``min_contrast``: the iris must be darker than the rest of the opening by this many
    grey levels (0-255), else the eye is not read (closed, or nothing dark in it).
    ``highlight_grey``: a pixel this much brighter than its 5x5 neighbourhood is a specular
    highlight (or glint) and takes no part. ``lid_margin_mm``: the opening is shrunk by this
    at the upper lid, whose margin, lashes and shadow are dark too. 0.9 mm (0.7 px at 600 mm):
    on the current sim's eyes it reads vertical gaze 0.07 too high (10 frames), 2 mm 0.06 too
    low but horizontal gaze 0.15 too far on an eye looking down and out; to be measured on
    the new sim's eyes, not tuned on these. ``min_pixels``: fewer visible
    opening pixels and the eye is not read (a blink). ``travel_window`` (> 0): the iris
    centre is looked for only within this many times the rig's full gaze travel
    (``GAZE_X_MM`` / ``GAZE_Y_MM`` at eyeLook* = 1) of where the rig's iris sits at rest: an
    eye cannot turn further, and the rig's lids, where they reach past the subject's eye
    corner, bring skin into the opening (on a dark-skinned held-out subject the shadow by the
    nose was the darkest disc there, 14 mm from the eye's rest; 0: the whole opening).
    ``recentre_readings`` (> 0): the
    rest position is the subject's, not the rig's: the median of the last this many
    readings (per estimator, i.e. per take) is taken as looking ahead and subtracted
    (0: the rig's rest; see :class:`IrisGaze`).
    """

    radius_scales: tuple[float, ...] = (0.9, 1.0, 1.1)
    step_px: float = 0.25
    min_contrast: float = 12.0
    highlight_grey: float = 30.0
    lid_margin_mm: float = 0.9
    min_pixels: int = 20
    recentre_readings: int = 0
    travel_window: float = 1.5

    def __post_init__(self) -> None:
        if not self.radius_scales or min(self.radius_scales) <= 0 or self.step_px <= 0:
            raise ValueError("radius_scales must be > 0 and step_px > 0")


@dataclass(frozen=True)
class IrisFound:
    centre_px: tuple[float, float]  # (u, v) in the image
    radius_px: float
    contrast: float  # grey levels between the opening outside the iris and the iris
    support: float = 0.0  # visible iris pixels x contrast: how much evidence there is


def lid_opening_mask(eye_px: F64, shape: tuple[int, int], lid_margin_px: float = 0.0) -> F64:
    """The eye's opening (soft mask in [0, 1]) in an image of ``shape`` (h, w), from the six
    contour points of an eye (iBUG order: corner, upper, upper, corner, lower, lower).

    Each lid is the cubic through the two corners and its two points, in the frame of the
    corners' line (a lid is a curve, and a hexagon through six points cuts off its arcs);
    the upper lid is moved in by ``lid_margin_px``.
    """
    c0, c1 = eye_px[0], eye_px[3]
    axis = c1 - c0
    length = float(np.linalg.norm(axis))
    h, w = shape
    if length < 2.0:
        return np.zeros(shape)
    ex = axis / length
    ey = np.array([ex[1], -ex[0]])  # perpendicular, towards the image's top when ex is +u

    def st(p: F64) -> tuple[F64, F64]:
        d = p - c0
        return d @ ex / length, d @ ey

    def lid(points: F64) -> F64:
        s, t = st(points)
        basis = np.stack([s * (1 - s), s * (1 - s) * (2 * s - 1)], axis=1)
        coef, *_ = np.linalg.lstsq(basis, t, rcond=None)
        return coef

    up_pts, low_pts = eye_px[[1, 2]], eye_px[[4, 5]]
    if np.mean(st(up_pts)[1]) < np.mean(st(low_pts)[1]):
        up_pts, low_pts = low_pts, up_pts  # the corners' order was the other way round
    cu, cl = lid(up_pts), lid(low_pts)
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    s, t = st(np.stack([uu.ravel(), vv.ravel()], axis=1))
    b1, b2 = s * (1 - s), s * (1 - s) * (2 * s - 1)
    top = b1 * cu[0] + b2 * cu[1] - lid_margin_px
    bot = b1 * cl[0] + b2 * cl[1]
    inside = np.clip(np.minimum(top - t, t - bot) + 0.5, 0.0, 1.0)
    inside *= (s > 0) & (s < 1)
    return inside.reshape(shape)


def find_iris(
    bgr: npt.NDArray[np.uint8],
    opening: F64,
    radius_px: float,
    cfg: IrisConfig | None = None,
    window: tuple[float, float, float, float] | None = None,
) -> IrisFound | None:
    """The iris in an eye crop: the disc (of one of ``cfg.radius_scales`` x ``radius_px``)
    that best splits the opening's pixels into dark (inside) and bright (outside), by
    Otsu's between-class criterion with a soft-edged disc, over a grid of centres and a
    parabolic refinement. Only the visible opening counts, so a disc partly under a lid is
    scored by what shows of it; highlights are left out.

    The darkness is the smallest of the three channels: the sclera is bright in all three,
    an iris of any colour (brown, green, blue) is dark in at least one, the pupil in all.
    ``window`` (u0, u1, v0, v1, crop pixels): the centres looked at (default: the opening
    and half a radius above and below it).
    ``None``: the opening shows too few pixels or nothing dark enough.
    """
    import cv2

    cfg = cfg or IrisConfig()
    grey = bgr.min(axis=2).astype(np.float32)
    local = cv2.blur(grey, (5, 5))
    weight = opening * ((grey - local) < cfg.highlight_grey)
    vis = weight > 0.05
    if vis.sum() < cfg.min_pixels:
        return None
    vv, uu = np.nonzero(vis)
    f = grey[vv, uu].astype(np.float64)
    wt = weight[vv, uu]
    # coarse: the anatomical radius, centres every pixel over the opening and up to half a
    # radius beyond it (under a lid); fine: every radius, centres ``cfg.step_px`` apart around
    # the best coarse centre (within 1 px), refined by a parabola
    r0 = radius_px
    cx = np.arange(uu.min(), uu.max() + 1e-9, 1.0)
    cy = np.arange(vv.min() - 0.5 * r0, vv.max() + 0.5 * r0 + 1e-9, 1.0)
    if window is not None:
        # the same lattice, cut to the window (a lattice moved by a fraction of a pixel
        # can settle the fine search in another of the score's local maxima)
        cx = cx[(cx >= window[0]) & (cx <= window[1])]
        cy = cy[(cy >= window[2]) & (cy <= window[3])]
        if cx.size == 0 or cy.size == 0:
            return None
    coarse = _split_scores(uu, vv, f, wt, cx, cy, r0)
    i, j = np.unravel_index(int(np.argmax(coarse)), coarse.shape)
    if not np.isfinite(coarse[i, j]):
        return None
    fine_off = np.arange(-1.0, 1.0 + 1e-9, cfg.step_px)
    best: tuple[float, float, float, float] | None = None
    for scale in cfg.radius_scales:
        r = radius_px * scale
        fx, fy = cx[i] + fine_off, cy[j] + fine_off
        score = _split_scores(uu, vv, f, wt, fx, fy, r)
        k = int(np.argmax(score))
        if best is None or score.flat[k] > best[0]:
            a_, b_ = np.unravel_index(k, score.shape)
            dx = _parabola(score[max(a_ - 1, 0) : a_ + 2, b_], int(a_), score.shape[0])
            dy = _parabola(score[a_, max(b_ - 1, 0) : b_ + 2], int(b_), score.shape[1])
            best = (float(score.flat[k]), r, fx[a_] + dx * cfg.step_px, fy[b_] + dy * cfg.step_px)
    assert best is not None
    _s, r, x, y = best
    a = np.clip(r - np.hypot(uu - x, vv - y) + 0.5, 0.0, 1.0) * wt
    n_in, n_out = a.sum(), (wt - a).sum()
    if n_in < 3 or n_out < 3:
        return None
    contrast = float(((wt - a) @ f) / n_out - (a @ f) / n_in)
    if contrast < cfg.min_contrast:
        return None
    return IrisFound((float(x), float(y)), float(r), contrast, float(n_in) * contrast)


def _split_scores(
    uu: npt.NDArray[np.int64], vv: npt.NDArray[np.int64], f: F64, wt: F64, cx: F64, cy: F64,
    r: float,
) -> F64:  # fmt: skip
    """Otsu's between-class score of a soft disc of radius ``r`` at every centre (cx x cy):
    (mean outside - mean inside) * sqrt(n_in n_out) / n, signed: the inside must be darker."""
    gx, gy = np.meshgrid(cx, cy, indexing="ij")
    d = np.hypot(uu[None, :] - gx.reshape(-1, 1), vv[None, :] - gy.reshape(-1, 1))
    a = np.clip(r - d + 0.5, 0.0, 1.0) * wt[None, :]
    n_in = a.sum(axis=1)
    n_all = wt.sum()
    n_out = n_all - n_in
    s_in = a @ f
    s_all = wt @ f
    mean_in = s_in / np.maximum(n_in, 1e-6)
    mean_out = (s_all - s_in) / np.maximum(n_out, 1e-6)
    sc = (mean_out - mean_in) * np.sqrt(np.maximum(n_in * n_out, 0.0)) / n_all
    sc[(n_in < 3) | (n_out < 3)] = -np.inf
    return sc.reshape(gx.shape)


class IrisGaze:
    """Gaze from the iris found in each eye's opening (see the module docstring)."""

    def __init__(
        self, geo: FitGeometry, calibration: CameraCalibration, cfg: IrisConfig | None = None
    ) -> None:
        self.geo = geo
        self.calibration = calibration
        self.cfg = cfg or IrisConfig()
        self._readings: deque[tuple[float, float]] = deque(
            maxlen=max(self.cfg.recentre_readings, 1)
        )

    def _window(
        self, lids_head: F64, rot: F64, pose: F64, cal: CameraCalibration,
        origin: tuple[int, int], sgn: float,
    ) -> tuple[float, float, float, float] | None:  # fmt: skip
        """Where in the crop the iris centre can be (``cfg.travel_window``): the rig's iris at
        rest (its canonical place moved by the warp as the lids around it are) plus and minus
        that many times the full travel, in pixels at the eye's depth."""
        from fitting.rig_mesh import EYE_X_MM, EYE_Y_MM, GAZE_X_MM, GAZE_Y_MM

        k = self.cfg.travel_window
        if k <= 0:
            return None
        mid = lids_head.mean(axis=0)
        q = self.geo.rig.canonical_exact(mid[None])[0]
        rest = mid + np.array([sgn * EYE_X_MM - q[0], EYE_Y_MM - q[1], 0.0])
        cam = rest @ rot.T + pose[3:]
        if cam[2] <= 1.0:
            return None
        u, v = project(cam[None], cal)[0]
        du, dv = cal.fx * k * GAZE_X_MM / cam[2], cal.fy * k * GAZE_Y_MM / cam[2]
        return (u - du - origin[0], u + du - origin[0], v - dv - origin[1], v + dv - origin[1])

    def __call__(
        self,
        bgr: npt.NDArray[np.uint8],
        weights: F64,
        pose: F64,
        debug: dict[str, Any] | None = None,
    ) -> F64 | None:
        """The 52 weights with the eyeLook* read from the image; ``None`` when neither eye
        was seen (an eye in a blink keeps the weights it had)."""
        from fitting.rig_mesh import EYE_X_MM, EYE_Y_MM, GAZE_X_MM, GAZE_Y_MM

        geo = self.geo
        cal = self.calibration.scaled(bgr.shape[1], bgr.shape[0])
        rot = axis_angle_to_matrix(pose[:3])
        head = geo.lm_neutral + np.einsum("s,slk->lk", weights, geo.lm_deltas)
        cam = head @ rot.T + pose[3:]
        px = project(cam, cal)
        offsets = []
        for sgn, sl in ((1.0, LEFT_EYE_LANDMARKS), (-1.0, RIGHT_EYE_LANDMARKS)):
            eye_px = px[sl]
            z_mm = float(cam[sl, 2].mean())
            if z_mm <= 1.0:
                continue
            r_px = cal.fx * IRIS_RADIUS_ANATOMY_MM / z_mm
            m = int(np.ceil(r_px)) + 2
            x0 = max(int(np.floor(eye_px[:, 0].min())) - m, 0)
            y0 = max(int(np.floor(eye_px[:, 1].min())) - m, 0)
            x1 = min(int(np.ceil(eye_px[:, 0].max())) + m + 1, bgr.shape[1])
            y1 = min(int(np.ceil(eye_px[:, 1].max())) + m + 1, bgr.shape[0])
            if x1 - x0 < 6 or y1 - y0 < 4:
                continue
            crop = bgr[y0:y1, x0:x1]
            margin_px = cal.fx * self.cfg.lid_margin_mm / z_mm
            opening = lid_opening_mask(eye_px - [x0, y0], crop.shape[:2], margin_px)
            found = find_iris(crop, opening, r_px, self.cfg,
                              self._window(head[sl], rot, pose, cal, (x0, y0), sgn))  # fmt: skip
            if debug is not None:
                debug["Left" if sgn > 0 else "Right"] = (found, (x0, y0))
            if found is None:
                continue
            # the iris centre's ray meets the eye's plane (the lid contour's mean depth in
            # the head frame); the offset from the rig's iris at rest, in canonical mm
            u, v = found.centre_px[0] + x0, found.centre_px[1] + y0
            d_head = np.array([(u - cal.cx) / cal.fx, (v - cal.cy) / cal.fy, 1.0]) @ rot
            o_head = -(rot.T @ pose[3:])
            z_eye = float(head[sl, 2].mean())
            p = o_head + d_head * (z_eye - o_head[2]) / d_head[2]
            q = geo.rig.canonical_exact(p[None])[0]
            offsets.append((q[0] - sgn * EYE_X_MM, q[1] - EYE_Y_MM, found.support))
        if not offsets:
            return None
        # the eyes turn together: one conjugate shift, the eyes weighted by how much iris
        # each shows against how bright a sclera (the far eye of a turned head, or an iris
        # mostly under the lid, shows less and is read worse)
        o = np.asarray(offsets)
        ix, iy = (o[:, :2] * o[:, 2:]).sum(axis=0) / max(float(o[:, 2].sum()), 1e-9)
        if self.cfg.recentre_readings > 0:
            # where the subject's iris sits when looking ahead is not where the rig's does
            # (on the sim's own eyes the finder read 0.36 of horizontal and 0.77 of vertical
            # travel off at rest, 10 frames of subject 4): the take's median reading is
            # taken as ahead (a subject talking to the camera fixates near it)
            self._readings.append((float(ix), float(iy)))
            mx, my = np.median(np.asarray(self._readings), axis=0)
            ix, iy = ix - mx, iy - my
        return gaze_weights(weights, ix / GAZE_X_MM, -ix / GAZE_X_MM, iy / GAZE_Y_MM)
