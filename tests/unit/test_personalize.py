"""Personalization on rendered neutral frames of a synthetic subject: the identity warp
brings the rig's neutral towards the subject's; too few frames is a clear error."""

from __future__ import annotations

import numpy as np
import pytest

from fitting.geometry import rigid_align
from fitting.personalize import EnrollFrame, PersonalizeConfig, PersonalizeError, personalize
from fitting.rig import generic_rig


def _neutral_frames(n: int):
    from sim.render import RenderConfig, Renderer, oak_d_calibration
    from tests.rig_subjects import make_rig_subject

    s = make_rig_subject(4)
    cal = oak_d_calibration()
    ren = Renderer(cal, s.rig, s.palette, RenderConfig(cast_threads=1))
    frames = []
    for k, yaw in enumerate(np.linspace(-0.3, 0.3, n)):
        pose = np.array([0.05 * np.sin(k), yaw, 0.0, 0.0, 0.0, 600.0])
        r = ren.render(np.zeros(52), pose, 0.0, np.random.default_rng(k), with_depth=True)
        frames.append(EnrollFrame("neutral", r.depth_mm, None, np.zeros(52),
                                  np.ones(52, dtype=bool)))  # fmt: skip
    return s, cal, frames


def test_identity_fit_moves_the_neutral_towards_the_subject() -> None:
    s, cal, frames = _neutral_frames(8)
    gen = generic_rig()
    rig, report = personalize(gen, frames, cal, PersonalizeConfig(identity_rounds=3))
    face = np.nonzero(gen.neutral_mm[:, 2] < -60.0)[0]  # the front of the face, seen by depth

    def shape_error(v: np.ndarray) -> float:
        # after the best rigid alignment: a head frame is only defined up to one
        a, b = v[face], s.rig.neutral_mm[face]
        r, t = rigid_align(a, b)
        return float(np.linalg.norm(a @ r.T + t - b, axis=1).mean())

    err_generic = shape_error(gen.neutral_mm)
    err_personal = shape_error(rig.neutral_mm)
    assert err_personal < 0.8 * err_generic, (err_generic, err_personal)
    assert report.neutral_rms_mm < report.neutral_rms_generic_mm
    prov = rig.provenance_dict
    assert prov["residuals"]["neutral_frames"] == 8 and "config" in prov
    # the warp is the rig's own: paint still finds the eyes on the personalised neutral
    assert rig.warp_centres_mm.shape[0] > 0


def test_too_few_neutral_frames_is_an_error_with_a_hint() -> None:
    _s, cal, frames = _neutral_frames(2)
    with pytest.raises(PersonalizeError) as e:
        personalize(generic_rig(), frames, cal)
    assert e.value.hint


def test_jaw_calibration_makes_the_labeller_read_the_prompted_jaw() -> None:
    """Step 4 on the generic rig and a subject whose jaw travels differently: after the
    calibration the labeller's free fit of a jaw hold reads the prompted jawOpen."""
    from fitting.arkit import INDEX
    from fitting.frame_fit import FitConfig, FrameFitter
    from fitting.personalize import calibrate_jaw, locked_for
    from sim.render import RenderConfig, Renderer, oak_d_calibration
    from tests.rig_subjects import make_rig_subject

    s = make_rig_subject(3)  # its jawOpen delta is about 0.78 of the generic one
    cal = oak_d_calibration()
    ren = Renderer(cal, s.rig, s.palette, RenderConfig(cast_threads=1))
    w, locked = locked_for({"jawOpen": 0.9, "mouthLowerDownLeft": 0.3,
                            "mouthLowerDownRight": 0.3})  # fmt: skip
    frames = []
    for k, yaw in enumerate((-0.15, 0.15)):
        pose = np.array([0.0, yaw, 0.0, 0.0, 0.0, 600.0])
        r = ren.render(w, pose, 0.0, np.random.default_rng(30 + k), with_depth=True)
        frames.append(EnrollFrame("jaw_open", r.depth_mm, None, w, locked))
    p0 = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 600.0])

    def read_jaw(rig) -> float:
        ff = FrameFitter(rig, cal, FitConfig(gaze=False))
        x, pose = w.copy(), ff.coarse_pose(frames[0].depth_mm, p0, w)
        for _ in range(3):
            res = ff.fit(x, pose, depth_mm=frames[0].depth_mm)
            x, pose = res.weights, res.pose
        return float(x[INDEX["jawOpen"]])

    before = read_jaw(generic_rig())
    rig, gain = calibrate_jaw(generic_rig(), frames, cal, PersonalizeConfig(), p0)
    after = read_jaw(rig)
    assert gain < 0.95  # the generic jaw travels too far for this subject
    assert abs(after - 0.9) < abs(before - 0.9) and abs(after - 0.9) < 0.05, (before, after)
