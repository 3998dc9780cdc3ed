"""The frame fit on rendered frames of a synthetic subject with its own (true) rig: pose,
blendshapes and gaze recovered; the quality gate flags a frame without a face."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from fitting.arkit import INDEX
from fitting.frame_fit import FitConfig, FrameFitter


@functools.lru_cache(maxsize=1)
def _scene():
    from sim.render import RenderConfig, Renderer, oak_d_calibration
    from tests.rig_subjects import make_rig_subject

    s = make_rig_subject(2)
    cal = oak_d_calibration()
    return s, cal, Renderer(cal, s.rig, s.palette, RenderConfig(cast_threads=1))


def _render(w: np.ndarray, pose: np.ndarray, seed: int = 0):
    _s, _cal, ren = _scene()
    return ren.render(w, pose, 0.0, np.random.default_rng(seed), with_depth=True)


def test_pose_and_mouth_are_recovered_from_depth() -> None:
    s, cal, _ = _scene()
    w = np.zeros(52)
    w[INDEX["jawOpen"]] = 0.35
    w[INDEX["mouthSmileLeft"]] = 0.5
    w[INDEX["mouthSmileRight"]] = 0.4
    pose = np.array([0.08, -0.15, 0.03, 12.0, -8.0, 620.0])
    r = _render(w, pose)
    ff = FrameFitter(s.rig, cal)
    start = pose + np.array([0.03, -0.03, 0.02, 6.0, -5.0, 12.0])
    start = ff.coarse_pose(r.depth_mm, start, np.zeros(52))
    res = ff.fit(np.zeros(52), start, depth_mm=r.depth_mm, bgr=r.bgr)
    res = ff.fit(res.weights, res.pose, depth_mm=r.depth_mm, bgr=r.bgr)  # the next frame
    rot_err = np.degrees(np.linalg.norm(res.pose[:3] - pose[:3]))
    assert rot_err < 0.5 and np.linalg.norm(res.pose[3:] - pose[3:]) < 1.0
    assert abs(res.weights[INDEX["jawOpen"]] - 0.35) < 0.03
    assert abs(res.weights[INDEX["mouthSmileLeft"]] - 0.5) < 0.1
    from fitting.frame_fit import GAZE_SHAPES

    geometric = np.setdiff1d(np.arange(52), GAZE_SHAPES)
    # one frame at a turned pose; the take-level bound (0.03) is asserted by
    # tests/sim/test_labeller_sim.py over a whole take
    assert np.abs(res.weights - w)[geometric].mean() < 0.04
    assert res.quality.trusted, res.quality.reason


def test_gaze_is_read_from_the_iris() -> None:
    s, cal, _ = _scene()
    w = np.zeros(52)
    w[INDEX["eyeLookOutLeft"]] = w[INDEX["eyeLookInRight"]] = 0.6
    w[INDEX["eyeLookDownLeft"]] = w[INDEX["eyeLookDownRight"]] = 0.4
    pose = np.array([0.0, 0.1, 0.0, 0.0, 0.0, 600.0])
    r = _render(w, pose, seed=1)
    # one frame against the rig's own rest (a take's reading is recentred on its median:
    # tests/unit/test_gaze.py)
    ff = FrameFitter(s.rig, cal, FitConfig(gaze_recentre=0))
    est = ff.estimate_gaze(r.bgr, np.zeros(52), pose)
    assert est is not None
    assert abs(est[INDEX["eyeLookOutLeft"]] - 0.6) < 0.15
    assert abs(est[INDEX["eyeLookInRight"]] - 0.6) < 0.15
    assert est[INDEX["eyeLookInLeft"]] < 0.05
    # vertical gaze is weakly observed (the iris fills the opening's height): only its
    # sign is asserted (see docs/labeller.md, "gaze")
    assert est[INDEX["eyeLookUpLeft"]] < 0.2


def test_a_frame_without_a_face_is_flagged() -> None:
    s, cal, _ = _scene()
    wall = np.full((400, 640), 1500, dtype=np.uint16)
    ff = FrameFitter(s.rig, cal, FitConfig(gaze=False))
    res = ff.fit(np.zeros(52), np.array([0, 0, 0, 0, 0, 600.0]), depth_mm=wall)
    assert not res.quality.trusted
    assert "pairs" in res.quality.reason or "fitness" in res.quality.reason


def test_fit_needs_an_observation() -> None:
    s, cal, _ = _scene()
    with pytest.raises(ValueError):
        FrameFitter(s.rig, cal).fit(np.zeros(52), np.zeros(6))


def test_the_cached_scene_fits_as_a_scene_per_cast_does() -> None:
    s, cal, _ = _scene()
    w = np.zeros(52)
    w[INDEX["jawOpen"]] = 0.25
    w[INDEX["mouthFunnel"]] = 0.4
    pose = np.array([0.05, 0.12, -0.02, -6.0, 4.0, 610.0])
    r = _render(w, pose, seed=3)
    out = []
    for rebuild_mm in (0.0, 1.0):  # 0: a fresh scene for every cast (the reference)
        ff = FrameFitter(s.rig, cal, FitConfig(gaze=False, scene_rebuild_mm=rebuild_mm))
        start = ff.coarse_pose(r.depth_mm, pose + np.array([0, 0, 0, 4.0, -3.0, 8.0]), w * 0)
        res = ff.fit(np.zeros(52), start, depth_mm=r.depth_mm)
        res = ff.fit(res.weights, res.pose, depth_mm=r.depth_mm)
        out.append((res, ff.scene_builds))
    (ref, _), (cached, builds) = out
    # fewer BVH builds than casts (8 casts over the two fits), as good an answer (nearly
    # collinear shapes may trade a little between the two runs from a cold start)
    assert builds < 8
    err_ref, err_cached = np.abs(ref.weights - w).mean(), np.abs(cached.weights - w).mean()
    assert err_cached <= err_ref + 0.003, (err_ref, err_cached)
    for name in ("jawOpen", "mouthFunnel"):
        assert abs(cached.weights[INDEX[name]] - ref.weights[INDEX[name]]) < 0.02
    assert np.linalg.norm(cached.pose[3:] - ref.pose[3:]) < 0.1


def test_lips_pressed_together_are_labelled_sealed() -> None:
    """A bilabial closure: the jaw is open (0.15) and mouthClose holds the lips together,
    so the opening jawOpen - mouthClose is 0; the free solve alone lands a few hundredths
    away, the sealed model brings it to contact."""
    s, cal, _ = _scene()
    w = np.zeros(52)
    w[INDEX["jawOpen"]] = w[INDEX["mouthClose"]] = 0.15
    w[INDEX["mouthPressLeft"]] = w[INDEX["mouthPressRight"]] = 0.3
    pose = np.array([0.02, -0.1, 0.0, 3.0, -2.0, 600.0])
    r = _render(w, pose, seed=4)
    ff = FrameFitter(s.rig, cal, FitConfig(gaze=False))
    start = ff.coarse_pose(r.depth_mm, pose + np.array([0, 0, 0, 3.0, 3.0, 6.0]), w * 0)
    res = ff.fit(np.zeros(52), start, depth_mm=r.depth_mm)
    res = ff.fit(res.weights, res.pose, depth_mm=r.depth_mm)
    opening = res.weights[INDEX["jawOpen"]] - res.weights[INDEX["mouthClose"]]
    assert abs(opening) <= 0.02, opening
    assert abs(res.weights[INDEX["jawOpen"]] - 0.15) < 0.03
    # and an open mouth is not sealed
    w2 = np.zeros(52)
    w2[INDEX["jawOpen"]] = 0.25
    r2 = _render(w2, pose, seed=5)
    res2 = ff.fit(res.weights, res.pose, depth_mm=r2.depth_mm)
    res2 = ff.fit(res2.weights, res2.pose, depth_mm=r2.depth_mm)
    assert res2.weights[INDEX["jawOpen"]] - res2.weights[INDEX["mouthClose"]] > 0.15


def test_an_opening_seen_past_the_lips_unseals_them() -> None:
    """The jaw drops from a bilabial closure (0.15, sealed) to 0.45 within one depth frame
    (a release at 30 fps). The camera sees past the sealed lips, into the mouth: those
    pairs are free space, not outliers, and part the lips in that first frame; without them
    (``cavity_mm=0``) the fit warm-started sealed parts them less. Where the rig explains
    the depth (the next frame) the term adds nothing: both land on 0.45."""
    s, cal, _ = _scene()
    j, c = INDEX["jawOpen"], INDEX["mouthClose"]
    w = np.zeros(52)
    w[j] = w[c] = 0.15
    pose = np.array([0.02, -0.1, 0.0, 3.0, -2.0, 600.0])
    r = _render(w, pose, seed=4)
    w2 = np.zeros(52)
    w2[j] = 0.45
    r2 = _render(w2, pose, seed=5)
    openings = {}
    for cavity_mm in (0.0, FitConfig().cavity_mm):
        ff = FrameFitter(s.rig, cal, FitConfig(gaze=False, cavity_mm=cavity_mm))
        start = ff.coarse_pose(r.depth_mm, pose + np.array([0, 0, 0, 3.0, 3.0, 6.0]), w * 0)
        res = ff.fit(np.zeros(52), start, depth_mm=r.depth_mm)
        res = ff.fit(res.weights, res.pose, depth_mm=r.depth_mm)
        assert abs(res.weights[j] - res.weights[c]) <= 0.02  # sealed at the closure
        first = ff.fit(res.weights, res.pose, depth_mm=r2.depth_mm)  # the next depth frame
        second = ff.fit(first.weights, first.pose, depth_mm=r2.depth_mm)
        openings[cavity_mm] = [x.weights[j] - x.weights[c] for x in (first, second)]
    off, on = openings[0.0], openings[FitConfig().cavity_mm]
    assert off[0] < 0.12 and on[0] > off[0] + 0.04, openings  # 0.10 -> 0.16
    assert abs(off[1] - 0.45) < 0.02 and abs(on[1] - 0.45) < 0.02, openings


def test_cavity_config_is_checked() -> None:
    with pytest.raises(ValueError, match="cavity"):
        FitConfig(cavity_mm=-1.0)
    with pytest.raises(ValueError, match="cavity"):
        FitConfig(cavity_push_mm=0.0)
