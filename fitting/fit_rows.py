"""Rows of one linearised Gauss-Newton step of the frame fit, in the 6 pose and 52 weight
unknowns ``[dpose, w]``.

With the pose linearised (``R' = exp([omega]x) R``, ``t' = t + tau``):

* a depth pair gives the point-to-plane row ``m . (p_rig(w, pose) - p_obs)`` (``m``: the
  rig's triangle normal): ``(arm x m, m)`` for the pose (arm = p - t) and ``(R' m) . D_v``
  barycentrically mixed for the weights;
* a landmark gives two projective rows (``fx X - (u - cx) Z`` and ``fy Y - (v - cy) Z``,
  divided by the current depth: pixels to first order).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from capture.messages import CameraCalibration
from fitting.arkit import N_BLENDSHAPES
from fitting.fit_geometry import FitGeometry
from fitting.ray_cast import Hits

F64 = npt.NDArray[np.float64]


def depth_rows(
    geo: FitGeometry, hits: Hits, rot: F64, t: F64, weights: F64
) -> tuple[F64, F64, F64]:
    """Point-to-plane rows ``A [dpose, w] - b`` and each pair's residual (mm)."""
    d = hits.dirs
    m = hits.normal
    m = m / np.linalg.norm(m, axis=1, keepdims=True)
    p_rig = d * hits.z_rig[:, None]
    p_obs = d * hits.z_obs[:, None]
    r0 = np.einsum("ij,ij->i", m, p_rig - p_obs)
    arm = p_rig - t
    a_pose = np.concatenate([np.cross(arm, m), m], axis=1)
    m_head = (m @ rot).astype(np.float32)  # R' m
    vids = geo.faces[hits.tri]  # (N, 3)
    bary = hits.bary.astype(np.float32)
    a_w = np.zeros((len(r0), N_BLENDSHAPES), dtype=np.float32)
    for k in range(3):
        dk = geo.deltas_vcs[vids[:, k]]  # (N, 3, 52)
        a_w += bary[:, k : k + 1] * np.einsum("nc,ncs->ns", m_head, dk, optimize=True)
    a_w64 = a_w.astype(np.float64)
    a = np.concatenate([a_pose, a_w64], axis=1)
    b = -r0 + a_w64 @ weights
    return a, b, r0


def landmark_rows(
    geo: FitGeometry,
    cal: CameraCalibration,
    rot: F64,
    t: F64,
    weights: F64,
    observed_px: F64,
    confidence: F64 | None,
) -> tuple[F64, F64]:
    """Projective landmark rows (pixels, first order) in ``[dpose, w]``."""
    head = geo.lm_neutral + np.einsum("s,slk->lk", weights, geo.lm_deltas)
    cam = head @ rot.T + t
    z = np.maximum(cam[:, 2], 1.0)
    du = observed_px[:, 0] - cal.cx
    dv = observed_px[:, 1] - cal.cy
    zero = np.zeros_like(du)
    cu = np.stack([np.full_like(du, cal.fx), zero, -du], axis=1) / z[:, None]
    cv = np.stack([zero, np.full_like(dv, cal.fy), -dv], axis=1) / z[:, None]
    arm = cam - t
    dcam = np.einsum("ij,slj->lis", rot, geo.lm_deltas, optimize=True)  # (L, 3, 52)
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


def push_rows(
    a: F64, b: F64, r0: F64, rows: npt.NDArray[np.bool_], keep: npt.NDArray[np.intp],
    weights: F64, push_mm: float,
) -> tuple[F64, F64]:  # fmt: skip
    """``a, b`` with each of ``rows`` made a push of ``push_mm`` along its pair's normal,
    towards the measured point, through the weight columns ``keep`` of ``[dpose, w]`` alone
    (their other columns 0): a free-space pair (the rig's surface in front of where the
    camera saw through) moves only what may clear it, by a bounded step per iteration."""
    a = a.copy()
    b = b.copy()
    sub = a[np.ix_(rows, keep)]
    a[rows] = 0.0
    a[np.ix_(rows, keep)] = sub
    step = np.sign(r0[rows]) * np.minimum(np.abs(r0[rows]), push_mm)
    n_pose = a.shape[1] - len(weights)
    b[rows] = -step + sub @ weights[keep - n_pose]
    return a, b
