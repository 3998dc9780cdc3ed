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


# -- holds not performed as prompted ----------------------------------------------------
# Depth frames here are ray casts of the fitting rig itself (the generic rig is the
# subject's true rig): these tests are of the enrollment algorithm, not of how real a face
# is, so any error left is the algorithm's.


def _rig_depth(rig, w: np.ndarray, pose: np.ndarray, cal, seed: int) -> np.ndarray:
    """Registered depth (mm, uint16) of ``rig`` at ``(w, pose)``, with 0.3 mm noise."""
    import open3d as o3d

    from fitting.fit_geometry import FitGeometry

    cam = FitGeometry(rig).posed(np.asarray(w, float), np.asarray(pose, float))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(cam.astype(np.float32)),
                        o3d.core.Tensor(rig.faces.astype(np.uint32)))  # fmt: skip
    vv, uu = np.mgrid[0 : cal.height, 0 : cal.width].astype(np.float64)
    d = np.stack([(uu - cal.cx) / cal.fx, (vv - cal.cy) / cal.fy, np.ones_like(uu)], -1)
    rays = np.concatenate([np.zeros_like(d), d], -1).reshape(-1, 6).astype(np.float32)
    z = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(cal.height, cal.width)
    z = z + np.random.default_rng(seed).normal(0, 0.3, z.shape)
    return np.where(np.isfinite(z), np.round(z), 0).astype(np.uint16)


def _cal():
    from capture.messages import CameraCalibration

    return CameraCalibration(640, 400, 465.6, 465.6, 319.5, 199.5)


def _hold(rig, name, prompt: dict, performed: list[dict], seed: int):
    """Frames of one hold: each performed with its own weights, all prompted ``prompt``."""
    from fitting.personalize import locked_for

    w_prompt, locked = locked_for(prompt)
    from fitting.arkit import INDEX

    frames = []
    for k, perf in enumerate(performed):
        w = np.zeros(52)
        for n, v in perf.items():
            w[INDEX[n]] = v
        pose = np.array([0.02, -0.15 + 0.1 * k, 0.0, 2.0, -3.0, 600.0])
        frames.append(EnrollFrame(name, _rig_depth(rig, w, pose, _cal(), seed + k), None,
                                  w_prompt, locked))  # fmt: skip
    return frames


JAW = {"jawOpen": 0.9, "mouthLowerDownLeft": 0.3, "mouthLowerDownRight": 0.3}


def _scaled(prompt: dict, k: float, **extra: float) -> dict:
    return {**{n: v * k for n, v in prompt.items()}, **extra}


def test_jaw_calibration_reads_the_plateau_of_a_hold_with_a_late_start_and_an_overshoot():
    """The jaw hold starts late (0.55 and 0.8 of the prompt) and overshoots once (1.15);
    the subject's jaw is the rig's (true gain 1). Taking every frame as the prompt (the
    locked model) shrinks the jaw; the plateau (the hold's median) does not."""
    from fitting.personalize import calibrate_jaw

    rig = generic_rig()
    perf = [_scaled(JAW, k) for k in (0.55, 0.8, 1.0, 1.0, 1.15, 1.0)]
    frames = _hold(rig, "jaw_open", JAW, perf, seed=40)
    p0 = np.array([0.0, -0.15, 0.0, 0.0, 0.0, 600.0])
    _, g_float = calibrate_jaw(
        rig, frames, _cal(), PersonalizeConfig(hold_model="float", jaw_calibration_rounds=1), p0
    )
    _, g_locked = calibrate_jaw(rig, frames, _cal(),
                                PersonalizeConfig(hold_model="locked", jaw_calibration_rounds=1), p0)  # fmt: skip
    assert abs(g_float - 1.0) < 0.05, g_float
    assert g_locked < g_float - 0.05, (g_locked, g_float)


def test_a_hold_reads_its_achieved_intensity_and_lets_unprompted_shapes_float():
    """A smile hold performed at 0.5 -> 1.1 of its prompt, with the jaw dropped a little
    (0.15, not prompted) and a blink: each frame's intensity is read relative to the
    plateau, and the jaw floats to what was done instead of being held at 0."""
    from fitting.arkit import INDEX
    from fitting.frame_fit import FrameFitter
    from fitting.personalize import _fit_hold, achieved_intensity

    rig = generic_rig()
    smile = {"mouthSmileLeft": 0.7, "mouthSmileRight": 0.7, "cheekSquintLeft": 0.3,
             "cheekSquintRight": 0.3}  # fmt: skip
    ks = (0.5, 0.8, 1.0, 1.0, 1.1)
    perf = [_scaled(smile, k, jawOpen=0.15, eyeBlinkLeft=0.5) for k in ks]
    frames = _hold(rig, "smile", smile, perf, seed=60)
    cfg = PersonalizeConfig(hold_model="float")
    ff = FrameFitter(rig, _cal(), cfg.fit)
    ws, poses = [], []
    for k, fr in enumerate(frames):
        pose0 = np.array([0.02, -0.15 + 0.1 * k, 0.0, 2.0, -3.0, 600.0])
        start = ff.coarse_pose(fr.depth_mm, pose0 + np.array([0, 0, 0, 3.0, 2.0, 5.0]), fr.weights)
        res = _fit_hold(ff, fr, fr.weights, start, cfg)
        res = _fit_hold(ff, fr, res.weights, res.pose, cfg)
        ws.append(res.weights)
        poses.append(res.pose)
    r = achieved_intensity(frames, ws, cfg)
    assert np.abs(r - np.array(ks)).max() < 0.08, r
    jaw = []
    for fr, w, pose, ri in zip(frames, ws, poses, r, strict=True):
        res = _fit_hold(ff, fr, w, pose, cfg, intensity=float(ri))
        jaw.append(res.weights[INDEX["jawOpen"]])
        locked = _fit_hold(ff, fr, fr.weights, pose, PersonalizeConfig(hold_model="locked"))
        assert locked.weights[INDEX["jawOpen"]] == 0.0  # the old model holds it at the prompt
    assert np.abs(np.array(jaw) - 0.15).max() < 0.05, jaw


def test_the_stillest_frames_of_a_hold_are_chosen():
    rng = np.random.default_rng(0)
    t = np.arange(30)
    level = np.clip((t - 6) / 6.0, 0, 1)  # a late start, then the hold
    level[24:] += 0.3 * np.sin(np.arange(6))  # then a tremor
    w = np.zeros((30, 52))
    w[:, 17] = 0.9 * level + rng.normal(0, 0.002, 30)
    from fitting.personalize import select_stable_frames

    chosen = select_stable_frames(w, 4)
    assert len(chosen) == 4 and all(13 <= c <= 23 for c in chosen), chosen
    assert min(np.diff(chosen)) >= 2


def test_jaw_map_reads_a_jaw_that_opens_more_than_prompted_at_small_openings():
    """Step 5 on a subject whose jaw is the rig's but who opens it to 0.45 when 0.3 is
    prompted (as a linear rig reads a hinged jaw's small openings): the map takes the
    labeller's reading of each hold to its prompt; holds read out of order leave no map."""
    from fitting.jaw_map import map_jaw
    from fitting.personalize import fit_rig_jaw_map, jaw_map_frames

    rig = generic_rig()
    small = {"jawOpen": 0.3, "mouthLowerDownLeft": 0.1, "mouthLowerDownRight": 0.1}
    neutral = _hold(rig, "neutral", {}, [{}, {}], seed=70)
    wide = _hold(rig, "jaw_open", JAW, [JAW, JAW], seed=72)
    opened = _hold(rig, "jaw_small", small, [_scaled(small, 1.5)] * 2, seed=74)
    smile = _hold(rig, "smile", {"mouthSmileLeft": 0.9}, [{"mouthSmileLeft": 0.9}], seed=76)
    frames = [*neutral, *wide, *smile, *opened]
    assert [f.segment for f in jaw_map_frames(frames)] == ["neutral"] * 2 + ["jaw_open"] * 2 + [
        "jaw_small"
    ] * 2
    p0 = np.array([0.02, -0.15, 0.0, 2.0, -3.0, 600.0])
    said: list[str] = []
    mapped = fit_rig_jaw_map(rig, frames, _cal(), p0, said.append)
    knots = mapped.jaw_map
    assert len(knots) == 3 and said and "jaw map" in said[0]
    np.testing.assert_allclose(knots[:, 1], [0.0, 0.3, 0.9])
    assert abs(knots[1, 0] - 0.45) < 0.05 and abs(knots[2, 0] - 0.9) < 0.05, knots
    assert abs(float(map_jaw(knots, 0.45)) - 0.3) < 0.03
    # the small hold performed wider than the wide one: no map, and why
    swapped = _hold(rig, "jaw_small", small, [JAW, JAW], seed=78)
    wide_low = _hold(rig, "jaw_open", JAW, [_scaled(JAW, 0.4)] * 2, seed=80)
    said.clear()
    same = fit_rig_jaw_map(rig, [*neutral, *wide_low, *swapped], _cal(), p0, said.append)
    assert same.jaw_map.shape == (0, 2) and "left out" in said[0], said


def test_label_map_takes_out_what_a_subject_reads_that_no_prompt_named():
    """Step 6 on a subject whose face the rig reads with a forward jaw whenever the jaw opens
    (rendered here as jawForward 0.3 with every jaw hold; prompted without it): through the
    map the jaw holds read no forward jaw, the neutral and the other holds stay as read,
    and the holds' error over the mapped shapes falls."""
    from fitting.arkit import INDEX
    from fitting.frame_fit import FitConfig, FrameFitter
    from fitting.label_map import apply_label_map
    from fitting.personalize import fit_rig_label_map, hold_readings

    rig = generic_rig()
    small = {"jawOpen": 0.3, "mouthLowerDownLeft": 0.1, "mouthLowerDownRight": 0.1}
    smile = {"mouthSmileLeft": 0.8, "mouthSmileRight": 0.8}
    frames = [
        *_hold(rig, "neutral", {}, [{}] * 4, seed=90),
        *_hold(rig, "jaw_open", JAW, [_scaled(JAW, 1.0, jawForward=0.3)] * 4, seed=91),
        *_hold(rig, "jaw_small", small, [_scaled(small, 1.0, jawForward=0.3)] * 4, seed=92),
        *_hold(rig, "smile", smile, [smile] * 4, seed=93),
    ]
    p0 = np.array([0.02, -0.15, 0.0, 2.0, -3.0, 600.0])
    said: list[str] = []
    mapped, (before, after) = fit_rig_label_map(rig, frames, _cal(), p0, 1.0, said.append)
    assert mapped.label_map.shape == (52, 53) and said and "label map" in said[0]
    assert after < 0.7 * before, (before, after)
    fwd = INDEX["jawForward"]
    read = hold_readings(FrameFitter(rig, _cal(), FitConfig(gaze=False)), frames, p0)
    assert read[4:12, fwd].mean() > 0.2  # the rig reads the forward jaw
    out = apply_label_map(mapped.label_map, read)
    assert out[4:12, fwd].mean() < 0.08, out[4:12, fwd]
    assert abs(out[12:, INDEX["mouthSmileLeft"]].mean() - 0.8) < 0.1
    np.testing.assert_array_equal(
        out[:, INDEX["jawOpen"]], read[:, INDEX["jawOpen"]].astype(np.float32)
    )


def test_readings_that_cannot_make_a_label_map_leave_the_rig_without_one(monkeypatch):
    """A hold frame the fit lost (its readings not finite): the rig is built without a
    map, and the progress says why."""
    import fitting.personalize as pers

    rig = generic_rig()
    frames = _hold(rig, "neutral", {}, [{}] * 2, seed=95)
    monkeypatch.setattr(pers, "hold_readings", lambda *a: np.full((len(frames), 52), np.nan))
    said: list[str] = []
    p0 = np.array([0.02, -0.15, 0.0, 2.0, -3.0, 600.0])
    same, (before, after) = pers.fit_rig_label_map(rig, frames, _cal(), p0, 1.0, said.append)
    assert same.label_map.shape == (0, 53) and np.isnan(before) and np.isnan(after)
    assert said and "left out" in said[0] and "not finite" in said[0], said
