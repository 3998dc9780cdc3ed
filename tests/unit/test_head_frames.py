"""One rigid alignment of head frames: a constant offset is taken out, tracking error stays."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation as R

from fitting.geometry import align_head_frames, compose_head_frame


def _trajectory(n: int, rng: np.random.Generator) -> np.ndarray:
    rot = R.from_euler("yxz", rng.normal(0, [12, 6, 3], (n, 3)), degrees=True).as_rotvec()
    t = np.array([0.0, 0.0, 600.0]) + rng.normal(0, [20, 15, 30], (n, 3))
    return np.concatenate([rot, t], axis=1)


def _errors(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rot = (R.from_rotvec(a[:, :3]).inv() * R.from_rotvec(b[:, :3])).magnitude()
    return np.degrees(rot), np.linalg.norm(a[:, 3:] - b[:, 3:], axis=1)


def test_a_constant_head_frame_offset_is_recovered_exactly() -> None:
    rng = np.random.default_rng(3)
    true = _trajectory(200, rng)
    # the labeller's frame: 9 degrees of pitch and 14 mm away from the truth's
    x_rot = R.from_euler("x", 9.0, degrees=True)
    x_t = np.array([1.0, -6.0, 12.5])
    inv_rot = x_rot.inv()
    pred = compose_head_frame(true, inv_rot.as_matrix(), -inv_rot.apply(x_t))
    rot_before, tr_before = _errors(pred, true)
    assert np.median(rot_before) > 8.0 and np.median(tr_before) > 10.0
    r_x, t_x = align_head_frames(pred, true)
    assert np.allclose(r_x, x_rot.as_matrix(), atol=1e-9) and np.allclose(t_x, x_t, atol=1e-6)
    rot, tr = _errors(compose_head_frame(pred, r_x, t_x), true)
    assert rot.max() < 1e-6 and tr.max() < 1e-6


def test_tracking_error_is_not_aligned_away() -> None:
    rng = np.random.default_rng(4)
    true = _trajectory(300, rng)
    jitter = R.from_rotvec(rng.normal(0, np.radians(0.5), (300, 3)))
    pred = true.copy()
    pred[:, :3] = (R.from_rotvec(true[:, :3]) * jitter).as_rotvec()
    pred[:, 3:] += rng.normal(0, 1.0, (300, 3))
    r_x, t_x = align_head_frames(pred, true)
    rot, tr = _errors(compose_head_frame(pred, r_x, t_x), true)
    rot0, tr0 = _errors(pred, true)
    # the alignment is near identity, and the per-frame error survives it
    assert np.median(rot) > 0.8 * np.median(rot0) and np.median(tr) > 0.8 * np.median(tr0)


def test_aligned_errors_are_the_alignment_then_the_per_frame_errors() -> None:
    from fitting.geometry import aligned_head_pose_errors

    rng = np.random.default_rng(5)
    true = _trajectory(120, rng)
    x_rot = R.from_euler("x", 9.0, degrees=True).inv()
    pred = compose_head_frame(true, x_rot.as_matrix(), np.array([2.0, -3.0, 5.0]))
    pred[7, 3] += 4.0  # one frame tracked 4 mm off
    rows = np.ones(len(true), bool)
    rows[7] = False  # fitted without it
    rot, tr = aligned_head_pose_errors(pred, true, rows)
    assert np.median(rot) < 1e-6 and np.median(tr) < 1e-6
    assert tr[7] == pytest.approx(4.0, abs=1e-6)
