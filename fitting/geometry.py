"""Rigid transforms and the pinhole projection shared by the renderer, the labeller and the
network's targets.

Head pose contract: 6 numbers ``rx ry rz tx ty tz``: an axis-angle rotation (radians) and a
translation (mm) of the head in the RGB camera's frame (x right, y down, z forward), so a
point ``p`` of the head frame is at ``R @ p + t`` in the camera frame.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from capture.messages import CameraCalibration

F64 = npt.NDArray[np.float64]


def axis_angle_to_matrix(rvec: npt.ArrayLike) -> F64:
    """Rodrigues' formula, vectorised: (..., 3) axis-angle vectors -> (..., 3, 3) rotations."""
    r = np.asarray(rvec, dtype=np.float64)
    theta = np.linalg.norm(r, axis=-1, keepdims=True)
    small = theta < 1e-12
    axis = np.where(small, 0.0, r / np.where(small, 1.0, theta))
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    zero = np.zeros_like(x)
    k = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=-1).reshape((*r.shape[:-1], 3, 3))
    th = theta[..., None]
    eye = np.broadcast_to(np.eye(3), k.shape)
    return eye + np.sin(th) * k + (1.0 - np.cos(th)) * (k @ k)


def matrix_to_axis_angle(rot: npt.ArrayLike) -> F64:
    """Inverse of :func:`axis_angle_to_matrix` for (..., 3, 3) rotations (angles in [0, pi])."""
    from scipy.spatial.transform import Rotation

    m = np.asarray(rot, dtype=np.float64)
    flat = Rotation.from_matrix(m.reshape(-1, 3, 3)).as_rotvec()
    return flat.reshape((*m.shape[:-2], 3))


def rigid_align(src: npt.ArrayLike, dst: npt.ArrayLike) -> tuple[F64, F64]:
    """The rotation ``R`` and translation ``t`` that best map ``src`` onto ``dst`` (N x 3,
    corresponding rows) in the least-squares sense, ``dst ~ src @ R.T + t`` (Kabsch: the SVD
    of the cross-covariance, with the reflection removed)."""
    a, b = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
    rot = (u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt).T
    return rot, cb - rot @ ca


def align_head_frames(pred_pose: npt.ArrayLike, true_pose: npt.ArrayLike) -> tuple[F64, F64]:
    """The one rigid transform ``X`` between two head frames, from pose trajectories.

    Two systems that track the same head may each put its head frame elsewhere in the head
    (a rig's origin and axes are its author's choice), so their poses differ by a constant
    ``X`` applied on the head side: ``T_true(t) ~ T_pred(t) X``, i.e. ``R_true = R_pred R_X``
    and ``t_true = R_pred t_X + t_pred``. ``R_X`` is the chordal mean of ``R_pred^T R_true``
    over the frames (the SVD projection of their sum onto SO(3)) and ``t_X`` the least-squares
    translation given it. Only a constant offset is taken out: a per-frame tracking error
    stays. Poses are (N, 6): axis-angle (rad) then mm.

    Returns:
        ``(R_X, t_X)``: apply with :func:`compose_head_frame`.
    """
    p, q = np.asarray(pred_pose, np.float64), np.asarray(true_pose, np.float64)
    rp, rq = axis_angle_to_matrix(p[:, :3]), axis_angle_to_matrix(q[:, :3])
    m = np.einsum("nji,njk->ik", rp, rq)  # sum of R_pred^T R_true
    u, _, vt = np.linalg.svd(m)
    rot = u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt
    t = np.einsum("nji,nj->ni", rp, q[:, 3:] - p[:, 3:]).mean(axis=0)
    return rot, t


def compose_head_frame(pose: npt.ArrayLike, rot: npt.ArrayLike, t: npt.ArrayLike) -> F64:
    """Poses (N, 6) with the head frame moved by ``(rot, t)``: ``T(t) X``."""
    p = np.asarray(pose, np.float64)
    rp = axis_angle_to_matrix(p[:, :3])
    r_new = rp @ np.asarray(rot, np.float64)
    t_new = np.einsum("nij,j->ni", rp, np.asarray(t, np.float64)) + p[:, 3:]
    return np.concatenate([matrix_to_axis_angle(r_new), t_new], axis=1)


def aligned_head_pose_errors(
    pred_pose: npt.ArrayLike, true_pose: npt.ArrayLike, fit_rows: npt.ArrayLike
) -> tuple[F64, F64]:
    """Per-frame rotation (deg) and translation (mm) errors of ``pred_pose`` against
    ``true_pose`` (N, 6) after one rigid alignment of head frames
    (:func:`align_head_frames`), fitted on the rows ``fit_rows`` (a boolean mask)."""
    from scipy.spatial.transform import Rotation

    p, q = np.asarray(pred_pose, np.float64), np.asarray(true_pose, np.float64)
    rows = np.asarray(fit_rows, bool)
    aligned = compose_head_frame(p, *align_head_frames(p[rows], q[rows]))
    rel = Rotation.from_rotvec(aligned[:, :3]).inv() * Rotation.from_rotvec(q[:, :3])
    return np.degrees(rel.magnitude()), np.linalg.norm(aligned[:, 3:] - q[:, 3:], axis=1)


def pose_points(points_head: npt.ArrayLike, pose: npt.ArrayLike) -> F64:
    """Head-frame points (..., N, 3) in the camera frame for poses (..., 6)."""
    p = np.asarray(points_head, dtype=np.float64)
    q = np.asarray(pose, dtype=np.float64)
    rot = axis_angle_to_matrix(q[..., :3])
    return np.einsum("...ij,...nj->...ni", rot, p) + q[..., None, 3:6]


def project(points_cam: npt.ArrayLike, calibration: CameraCalibration) -> F64:
    """Pinhole projection of camera-frame points (..., 3) to pixels (..., 2) (no distortion:
    the simulator's camera has none, and the OAK's colour frames are undistorted enough for a
    face-sized region; the labeller undistorts landmarks before it projects)."""
    p = np.asarray(points_cam, dtype=np.float64)
    z = p[..., 2]
    u = calibration.fx * p[..., 0] / z + calibration.cx
    v = calibration.fy * p[..., 1] / z + calibration.cy
    return np.stack([u, v], axis=-1)


def project_points(
    points_head: npt.ArrayLike, pose: npt.ArrayLike, calibration: CameraCalibration
) -> F64:
    """Head-frame points posed by ``pose`` and projected to pixels."""
    return project(pose_points(points_head, pose), calibration)
