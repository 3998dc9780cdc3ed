"""The blendshape solve (paper §3): depth point-to-plane, 2-D landmark and L1 terms, box
constrained, by a Gauss-Seidel solver (projected coordinate descent).

With the head pose ``(R, t)`` held fixed, a vertex of the rig is affine in the weights,
``v(w) = R (n + D w) + t``, so both data terms are linear least squares in ``w``:

* depth, point-to-plane: for a rig vertex matched to an observed point ``p`` with the
  surface normal ``m`` there, ``m . (v(w) - p)``;
* landmarks, in the projective form: a landmark seen at pixel ``(u, v)`` lies on its viewing
  ray, so ``fx X - (u - cx) Z = 0`` and ``fy Y - (v - cy) Z = 0`` for its camera-frame point
  ``(X, Y, Z)``: linear in ``w``; divided by the current depth ``Z`` it is the reprojection
  error in pixels, to first order.

The objective ``w_d |A_d w - b_d|^2 + w_l |A_l w - b_l|^2 + w_r sum(w)`` over ``0 <= w <= 1``
(the L1 norm is ``sum(w)`` there) is a box-constrained quadratic; coordinate descent on its
52 x 52 normal equations converges in a few sweeps from a warm start, costs nothing next to
building the equations, and keeps unused shapes at exactly zero.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from capture.messages import CameraCalibration

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class SolveConfig:
    """Weights of the three terms and the solver's effort.

    ``w_depth`` multiplies squared millimetres, ``w_landmark`` squared pixels, ``w_l1`` the sum
    of the coefficients; ``w_prior`` pulls towards the previous frame's weights (temporal
    smoothness for frames whose data is weak) and ``ridge`` keeps the equations definite.
    """

    w_depth: float = 1.0
    w_landmark: float = 0.5
    w_l1: float = 2.0
    w_prior: float = 0.0
    ridge: float = 1e-6
    sweeps: int = 50
    tol: float = 1e-6

    def __post_init__(self) -> None:
        for name in ("w_depth", "w_landmark", "w_l1", "w_prior", "ridge", "tol"):
            if getattr(self, name) < 0:
                raise ValueError(f"SolveConfig.{name} must be >= 0")
        if self.sweeps < 1:
            raise ValueError("SolveConfig.sweeps must be >= 1")


def gauss_seidel_box_l1(
    h: F64,
    g: F64,
    l1: float | F64,
    w0: F64,
    *,
    lo: float | F64 = 0.0,
    hi: float | F64 = 1.0,
    sweeps: int = 50,
    tol: float = 1e-6,
    free: int = 0,
) -> F64:
    """Minimise ``0.5 w'Hw - g'w + l1 . w`` over ``lo <= w <= hi`` by projected Gauss-Seidel.

    Each coordinate step is the exact minimiser along that axis, clipped to the box, so the
    objective never rises; it stops when a sweep moves no coefficient more than ``tol``.

    ``lo``, ``hi`` and ``l1`` may be per coordinate. The first ``free`` coordinates (the head
    pose update of a joint solve: strongly coupled among themselves, unbounded, no L1) are
    one block, solved exactly at the start of each sweep (block Gauss-Seidel), which keeps
    the rotation/translation coupling from slowing the coordinate sweeps down.
    """
    n = np.asarray(w0).shape[0]
    lo_v = np.broadcast_to(np.asarray(lo, dtype=np.float64), (n,)).copy()
    hi_v = np.broadcast_to(np.asarray(hi, dtype=np.float64), (n,)).copy()
    w = np.clip(np.asarray(w0, dtype=np.float64).copy(), lo_v, hi_v)
    lam = np.broadcast_to(np.asarray(l1, dtype=np.float64), (n,)).copy()
    diag = np.diag(h).copy()
    active = [j for j in range(free, n) if diag[j] > 0]
    grad = h @ w - g + lam  # kept up to date as coordinates change
    hcols = np.ascontiguousarray(h.T)  # row j = column j, contiguous
    block = None
    if free:
        hb = h[:free, :free]
        block = np.linalg.inv(hb + np.eye(free) * 1e-12 * max(1.0, float(np.trace(hb))))
    for _ in range(sweeps):
        biggest = 0.0
        if block is not None:
            step_b = -block @ grad[:free]
            w[:free] += step_b
            grad += h[:, :free] @ step_b
            biggest = float(np.abs(step_b).max()) * 1e-3  # pose steps count less (rad, mm)
        for j in active:
            wj = w[j]
            new = wj - grad[j] / diag[j]
            if new < lo_v[j]:
                new = lo_v[j]
            elif new > hi_v[j]:
                new = hi_v[j]
            step = new - wj
            if step != 0.0:
                grad += hcols[j] * step
                w[j] = new
                if abs(step) > biggest:
                    biggest = abs(step)
        if biggest <= tol:
            break
    return w


def depth_equations(
    rot: F64,
    t_mm: F64,
    neutral_mm: F64,
    deltas_mm: F64,
    points_mm: F64,
    normals: F64,
) -> tuple[F64, F64]:
    """Point-to-plane rows for matched rig vertices.

    Args:
        rot, t_mm: head pose (3x3, mm).
        neutral_mm: (M, 3) neutral positions of the matched vertices (head frame).
        deltas_mm: (52, M, 3) their blendshape deltas.
        points_mm: (M, 3) observed points (camera frame).
        normals: (M, 3) unit normals at the observations (camera frame).

    Returns ``(A, b)`` with ``A w - b`` the signed point-to-plane distances in mm.
    """
    # m . (R (n + D w) + t - p) = (R' m) . D w - m . (p - t - R n)
    m_head = normals @ rot  # rows R' m
    a = np.einsum("mk,smk->ms", m_head, deltas_mm, optimize=True)
    posed = neutral_mm @ rot.T + t_mm
    b = np.einsum("mk,mk->m", normals, points_mm - posed)
    return a, b


def landmark_equations(
    rot: F64,
    t_mm: F64,
    neutral_mm: F64,
    deltas_mm: F64,
    observed_px: F64,
    calibration: CameraCalibration,
    confidence: F64 | None = None,
) -> tuple[F64, F64]:
    """Projective landmark rows: ``A w - b`` is the reprojection error in pixels (to first
    order) of each landmark's u and v.

    Args:
        neutral_mm: (L, 3) landmark vertices at neutral (head frame).
        deltas_mm: (52, L, 3) their blendshape deltas.
        observed_px: (L, 2) where the landmarks are seen.
        confidence: (L,) weights in [0, 1] (0 drops a landmark).
    """
    fx, fy, cx, cy = calibration.fx, calibration.fy, calibration.cx, calibration.cy
    cam0 = neutral_mm @ rot.T + t_mm  # (L, 3) at w = 0
    dcam = np.einsum("ij,slj->sli", rot, deltas_mm, optimize=True)  # (52, L, 3)
    z = np.maximum(cam0[:, 2], 1.0)
    du = observed_px[:, 0] - cx
    dv = observed_px[:, 1] - cy
    # row_u(w) = (fx X - du Z) / z ; X = cam0_x + dcam_x w, Z = cam0_z + dcam_z w
    a_u = (fx * dcam[:, :, 0] - du[None] * dcam[:, :, 2]) / z[None]
    a_v = (fy * dcam[:, :, 1] - dv[None] * dcam[:, :, 2]) / z[None]
    b_u = -(fx * cam0[:, 0] - du * cam0[:, 2]) / z
    b_v = -(fy * cam0[:, 1] - dv * cam0[:, 2]) / z
    a = np.concatenate([a_u.T, a_v.T], axis=0)  # (2L, 52)
    b = np.concatenate([b_u, b_v])
    if confidence is not None:
        c = np.sqrt(np.clip(np.concatenate([confidence, confidence]), 0.0, 1.0))
        a = a * c[:, None]
        b = b * c
    return a, b


def solve_blendshapes(
    cfg: SolveConfig,
    w0: F64,
    depth: tuple[F64, F64] | None = None,
    landmarks: tuple[F64, F64] | None = None,
    prior: F64 | None = None,
    l1_scale: F64 | None = None,
) -> F64:
    """One blendshape solve from the rows of the data terms, warm-started at ``w0``.

    ``l1_scale`` (52,) scales the L1 weight per coefficient (e.g. less for shapes that must
    reach 1). Terms that are ``None`` are left out.
    """
    n = w0.shape[0]
    h = np.eye(n) * cfg.ridge
    g = np.zeros(n)
    if depth is not None and depth[0].shape[0]:
        a, b = depth
        h += cfg.w_depth * (a.T @ a)
        g += cfg.w_depth * (a.T @ b)
    if landmarks is not None and landmarks[0].shape[0]:
        a, b = landmarks
        h += cfg.w_landmark * (a.T @ a)
        g += cfg.w_landmark * (a.T @ b)
    if prior is not None and cfg.w_prior > 0:
        h += cfg.w_prior * np.eye(n)
        g += cfg.w_prior * prior
    lam = cfg.w_l1 * (l1_scale if l1_scale is not None else 1.0) * 0.5
    # 0.5 factor: the quadratic above is |Aw-b|^2 = w'Hw - 2g'w, i.e. twice the solver's form
    return gauss_seidel_box_l1(h, g, lam, w0, sweeps=cfg.sweeps, tol=cfg.tol)


def objective(
    cfg: SolveConfig,
    w: F64,
    depth: tuple[F64, F64] | None = None,
    landmarks: tuple[F64, F64] | None = None,
) -> float:
    """The objective :func:`solve_blendshapes` minimises (for tests and diagnostics)."""
    total = cfg.w_l1 * float(np.sum(np.abs(w)))
    if depth is not None:
        total += cfg.w_depth * float(np.sum((depth[0] @ w - depth[1]) ** 2))
    if landmarks is not None:
        total += cfg.w_landmark * float(np.sum((landmarks[0] @ w - landmarks[1]) ** 2))
    return total


def box_qp(
    h: F64,
    g: F64,
    l1: float | F64,
    x0: F64,
    *,
    lo: float | F64 = 0.0,
    hi: float | F64 = 1.0,
    iterations: int = 30,
    polish_sweeps: int = 2,
    free: int = 0,
) -> F64:
    """The same problem as :func:`gauss_seidel_box_l1`, solved by a projected Newton
    (active set) method, then polished by a few Gauss-Seidel sweeps.

    Gauss-Seidel alone needs hundreds of sweeps when shapes are nearly collinear (mouthLeft
    and jawLeft seen by depth move almost the same points); here each iteration fixes the
    coordinates at a bound whose gradient pushes outwards and solves the rest exactly
    (``H_FF d = -grad_F``), then projects a step of the best length back into the box. The
    objective never rises; it ends when the free set stops changing.
    """
    n = np.asarray(x0).shape[0]
    lo_v = np.broadcast_to(np.asarray(lo, dtype=np.float64), (n,))
    hi_v = np.broadcast_to(np.asarray(hi, dtype=np.float64), (n,))
    lam = np.broadcast_to(np.asarray(l1, dtype=np.float64), (n,))
    c = g - lam

    def f(x: F64) -> float:
        return float(0.5 * x @ h @ x - c @ x)

    x = np.clip(np.asarray(x0, dtype=np.float64).copy(), lo_v, hi_v)
    fx = f(x)
    eps = 1e-12
    for _ in range(iterations):
        grad = h @ x - c
        at_lo = (x <= lo_v + eps) & (grad > 0)
        at_hi = (x >= hi_v - eps) & (grad < 0)
        fr = ~(at_lo | at_hi)
        if not fr.any():
            break
        hf = h[np.ix_(fr, fr)]
        try:
            d_f = -np.linalg.solve(hf + np.eye(hf.shape[0]) * 1e-12, grad[fr])
        except np.linalg.LinAlgError:
            break
        d = np.zeros(n)
        d[fr] = d_f
        step = 1.0
        improved = False
        for _ls in range(12):
            xn = np.clip(x + step * d, lo_v, hi_v)
            fn = f(xn)
            if fn < fx - 1e-15:
                improved = True
                break
            step *= 0.5
        if not improved:
            break
        moved = float(np.abs(xn - x).max())
        x, fx = xn, fn
        if moved < 1e-9:
            break
    if polish_sweeps:
        x = gauss_seidel_box_l1(
            h, g, l1, x, lo=lo_v, hi=hi_v, sweeps=polish_sweeps, tol=0.0, free=free
        )
    return x
