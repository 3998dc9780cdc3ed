"""Sealed lips: a contact, not a pair of numbers that happen to be equal.

Two tests, one per kind of frame:

* :func:`sealed_solution` (a depth frame): the free solve spreads the rig's small shape
  errors over jawOpen and mouthClose and leaves a closed mouth open by a few hundredths (or
  closed past contact). When the free solution's opening ``jawOpen - mouthClose`` is within
  ``max_open``, the model with one unknown fewer (both from one column, the sum of the two)
  is solved too and taken when its objective is higher by at most ``tolerance`` (the
  objective's units: per-1000-pairs mm^2 / 2); a solution closed past contact (an opening
  below 0, by any amount) is always replaced by the sealed one (the contact is a
  constraint: ``mouthClose <= jawOpen``).
* :class:`ImageSeal` (a colour frame without depth, whose weights are interpolated: between
  a sealed and a parted depth frame the interpolation parts the lips halfway): whether the
  colour image shows the lips sealed rather than parted.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from capture.messages import CameraCalibration
from fitting.arkit import INDEX
from fitting.fit_geometry import FitGeometry, barycentrics, pixel_rays
from fitting.geometry import project
from fitting.rig import Region
from fitting.solve import box_qp

F64 = npt.NDArray[np.float64]


def sealed_solution(
    h: F64, g: F64, lam: F64, x: F64, lo: F64, hi: F64, *, n_pose: int, max_open: float,
    tolerance: float,
) -> tuple[F64, tuple[float, float]]:  # fmt: skip
    """The lips sealed (``mouthClose = jawOpen``) instead of the free solution ``x`` of
    ``0.5 x'hx - (g - lam)'x`` in the box when that explains the frame as well (see the
    module docstring). Returns the chosen solution and, when the sealed model was tried,
    (its objective increase, the free opening); else (nan, nan)."""
    j, c = n_pose + INDEX["jawOpen"], n_pose + INDEX["mouthClose"]
    # closed past contact (mouthClose > jawOpen) is no mouth: lips stop where they meet (the
    # ARKit meaning, and the sim's face's). The objective is convex, so when the box's
    # optimum lies past the contact the optimum with the contact lies on it: sealed, by
    # any margin (on the sim's own face the free solve put mouthClose above jawOpen on 68%
    # of a take's frames, by up to 0.2, to bend the linear rig's lower lip into the
    # face's own lip shape: docs/labeller.md, 22 Dec)
    past_contact = bool(x[c] > x[j])
    if x[j] - x[c] > max_open or lo[c] == hi[c] or lo[j] == hi[j]:
        return x, (float("nan"), float("nan"))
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
    y = box_qp(hs, gs, ls, y0, lo=lo[keep], hi=hi[keep], polish_sweeps=2, free=n_pose)
    xs = tm @ y
    diag = (f(xs) - f(x), float(x[j] - x[c]))
    return (xs if past_contact or f(xs) - f(x) <= tolerance else x), diag


@dataclass(frozen=True)
class ImageSealConfig:
    min_pixels: int = 8  # fewer pixels telling the two apart: below what the camera resolves
    sigma: float = 2.5  # lip-coloured: within this many spreads of the lips' own colour


class ImageSeal:
    """Whether the colour image shows the lips sealed (``w_sealed``) rather than parted
    (``w_open``).

    The rig paints the mouth: with the lips parted some pixels see the pocket (teeth,
    tongue, the dark cavity) that the sealed lips cover. Those pixels are cast into the
    posed rig under both hypotheses; where they differ, the image is lip-coloured (near the
    mean of the pixels that are lip under both, within ``sigma`` of their spread) if the
    lips are sealed. When fewer than ``min_pixels`` pixels tell the two apart, the parting
    is below what the camera resolves: sealed (the caller asks only next to a sealed depth
    frame).
    """

    def __init__(
        self, geo: FitGeometry, calibration: CameraCalibration, cfg: ImageSealConfig
    ) -> None:
        self.geo = geo
        self.calibration = calibration
        self.cfg = cfg
        q = geo.canonical_vertices()
        near = (np.abs(q[:, 0]) < 34.0) & (q[:, 1] > 22.0) & (q[:, 1] < 82.0)
        tri_near = near[geo.faces[geo.tris]].all(axis=1)
        self._tris = geo.tris[tri_near]
        self._verts = np.nonzero(near & (q[:, 2] < -40.0))[0]

    def __call__(
        self, bgr: npt.NDArray[np.uint8], w_open: F64, w_sealed: F64, pose: F64
    ) -> bool | None:
        """True: sealed; False: parted; None: the lips are not in view."""
        import open3d as o3d

        geo, tris = self.geo, self._tris
        cal = self.calibration.scaled(bgr.shape[1], bgr.shape[0])
        box = None
        cams = [geo.posed(w, pose) for w in (w_open, w_sealed)]
        for cam in cams:
            uv = project(cam[self._verts], cal)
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
        rays = o3d.core.Tensor(pixel_rays(uu.astype(np.float64), vv.astype(np.float64), cal))
        labels = []
        for cam, w in zip(cams, (w_open, w_sealed), strict=True):
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(
                o3d.core.Tensor(cam.astype(np.float32)),
                o3d.core.Tensor(geo.faces[tris].astype(np.uint32)),
            )
            hit = scene.cast_rays(rays, nthreads=1)
            ok = np.isfinite(hit["t_hit"].numpy())
            lab = np.full(uu.size, 255, dtype=np.uint8)
            if ok.any():
                tri = tris[hit["primitive_ids"].numpy()[ok]]
                bary = barycentrics(hit["primitive_uvs"].numpy()[ok])
                lab[ok] = geo.rig.paint_canonical(geo.canonical_hits(tri, bary), w)
            labels.append(lab)
        pocket = (Region.MOUTH_INTERIOR, Region.TEETH, Region.TONGUE)
        differ = np.isin(labels[0], pocket) & (labels[1] == Region.LIPS)
        lips = (labels[0] == Region.LIPS) & (labels[1] == Region.LIPS)
        if lips.sum() < 20:
            return None
        if differ.sum() < self.cfg.min_pixels:
            # parted as interpolated, the lips would show no pocket the camera can resolve:
            # nothing in the image says they parted, so they stay in contact
            return True
        img = bgr[vv, uu].astype(np.float64)
        ref = img[lips]
        mu = ref.mean(axis=0)
        cov = np.cov(ref.T) + np.eye(3) * 4.0
        d = img[differ] - mu
        m2 = np.einsum("ni,ij,nj->n", d, np.linalg.inv(cov), d)
        return bool(np.mean(m2 < self.cfg.sigma**2) > 0.5)
