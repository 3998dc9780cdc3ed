"""The blendshape solve: Gauss-Seidel on the box-constrained L1 quadratic, and the rows of
the depth and landmark terms."""

from __future__ import annotations

import numpy as np
from scipy.optimize import minimize

from capture.messages import CameraCalibration
from fitting.geometry import axis_angle_to_matrix, project, rigid_align
from fitting.solve import (
    SolveConfig,
    depth_equations,
    landmark_equations,
    objective,
    solve_blendshapes,
)

CAL = CameraCalibration(640, 400, 450.0, 450.0, 319.5, 199.5)


def test_gauss_seidel_reaches_the_constrained_optimum() -> None:
    rng = np.random.default_rng(0)
    a = rng.normal(size=(400, 52))
    w_true = np.clip(rng.normal(0.3, 0.4, 52), 0, 1)
    b = a @ w_true + rng.normal(0, 0.05, 400)
    cfg = SolveConfig(w_l1=5.0, sweeps=500, tol=1e-12, ridge=0.0)
    w = solve_blendshapes(cfg, np.zeros(52), depth=(a, b))
    ref = minimize(
        lambda x: objective(cfg, x, depth=(a, b)),
        np.full(52, 0.5),
        jac=lambda x: 2 * a.T @ (a @ x - b) + cfg.w_l1,
        bounds=[(0, 1)] * 52,
        method="L-BFGS-B",
        options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 10_000},
    )
    assert objective(cfg, w, depth=(a, b)) <= ref.fun + 1e-6
    assert np.abs(w - ref.x).max() < 1e-3
    assert w.min() >= 0 and w.max() <= 1
    # the L1 term keeps coefficients that are truly zero at exactly zero
    assert np.all(w[w_true == 0] < 0.05)


def _toy_rig(rng: np.random.Generator, n: int = 300) -> tuple[np.ndarray, np.ndarray]:
    neutral = rng.normal(0, 40, size=(n, 3))
    deltas = rng.normal(0, 3, size=(52, n, 3))
    return neutral, deltas


def test_depth_rows_are_point_to_plane_distances() -> None:
    rng = np.random.default_rng(1)
    neutral, deltas = _toy_rig(rng)
    rot = axis_angle_to_matrix(np.array([0.1, -0.2, 0.05]))
    t = np.array([5.0, -10.0, 600.0])
    w = rng.uniform(0, 1, 52)
    verts = (neutral + np.einsum("s,snk->nk", w, deltas)) @ rot.T + t
    normals = rng.normal(size=(len(neutral), 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    offset = rng.normal(0, 2, len(neutral))
    points = verts - offset[:, None] * normals  # each point 'offset' mm behind along its normal
    a, b = depth_equations(rot, t, neutral, deltas, points, normals)
    assert np.allclose(a @ w - b, offset)


def test_landmark_rows_measure_pixels_and_recover_the_weights() -> None:
    rng = np.random.default_rng(2)
    neutral, deltas = _toy_rig(rng, 68)
    neutral[:, 2] *= 0.3
    rot = axis_angle_to_matrix(np.array([0.0, 0.15, 0.0]))
    t = np.array([0.0, 0.0, 600.0])
    w_true = np.zeros(52)
    w_true[[3, 17, 40]] = [0.8, 0.5, 0.3]
    cam = (neutral + np.einsum("s,snk->nk", w_true, deltas)) @ rot.T + t
    px = project(cam, CAL)
    a, b = landmark_equations(rot, t, neutral, deltas, px, CAL)
    assert np.abs(a @ w_true - b).max() < 0.1  # ~zero pixels at the truth
    shifted = px + np.array([3.0, 0.0])
    a2, b2 = landmark_equations(rot, t, neutral, deltas, shifted, CAL)
    err = (a2 @ w_true - b2).reshape(2, -1)
    assert np.allclose(np.abs(err[0]), 3.0, rtol=0.05)  # a 3 px shift reads as ~3 px
    w = solve_blendshapes(
        SolveConfig(w_l1=0.01, w_landmark=1.0, sweeps=300), np.zeros(52), landmarks=(a, b)
    )
    assert np.abs(w - w_true).max() < 0.02


def test_active_set_qp_matches_gauss_seidel_on_collinear_shapes() -> None:
    from fitting.solve import box_qp, gauss_seidel_box_l1

    rng = np.random.default_rng(3)
    a = rng.normal(size=(300, 52))
    a[:, 1] = a[:, 0] + 0.02 * rng.normal(size=300)  # two nearly collinear shapes
    w_true = np.clip(rng.normal(0.3, 0.4, 52), 0, 1)
    b = a @ w_true
    h, g = a.T @ a, a.T @ b
    x_qp = box_qp(h, g, 1.0, np.zeros(52))
    x_gs = gauss_seidel_box_l1(h, g, 1.0, np.zeros(52), sweeps=20_000, tol=1e-13)
    f = lambda x: 0.5 * x @ h @ x - (g - 1.0) @ x  # noqa: E731
    assert f(x_qp) <= f(x_gs) + 1e-7
    assert np.abs(x_qp - x_gs).max() < 1e-4
    assert x_qp.min() >= 0 and x_qp.max() <= 1


def test_pose_block_is_solved_exactly_and_left_unbounded() -> None:
    from fitting.solve import box_qp

    rng = np.random.default_rng(4)
    a = rng.normal(size=(200, 10))
    x_true = np.concatenate([rng.normal(0, 5, 3), rng.uniform(0, 1, 7)])  # 3 free, 7 boxed
    b = a @ x_true
    lo = np.concatenate([np.full(3, -np.inf), np.zeros(7)])
    hi = np.concatenate([np.full(3, np.inf), np.ones(7)])
    x = box_qp(a.T @ a, a.T @ b, np.zeros(10), np.zeros(10), lo=lo, hi=hi, free=3)
    assert np.abs(x - x_true).max() < 1e-6  # free values far outside [0, 1] are reached


def test_rigid_align_recovers_a_rotation_and_translation_without_reflecting() -> None:
    rng = np.random.default_rng(5)
    src = rng.normal(0, 50, (200, 3))
    rot = axis_angle_to_matrix([0.2, -0.4, 0.1])
    t = np.array([3.0, -7.0, 600.0])
    r_fit, t_fit = rigid_align(src, src @ rot.T + t + rng.normal(0, 0.01, (200, 3)))
    assert np.abs(r_fit - rot).max() < 1e-4 and np.abs(t_fit - t).max() < 1e-2
    # a mirrored target still gets a proper rotation (det +1), never a reflection
    r_m, _ = rigid_align(src, src * [-1.0, 1.0, 1.0])
    assert np.linalg.det(r_m) > 0.999
