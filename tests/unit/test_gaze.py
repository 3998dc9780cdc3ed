"""The iris finder on eyes drawn here with OpenCV (not by avrig's renderer): an almond
opening between two lids, an iris of some colour with a texture, a pupil, a specular
highlight, the upper lid over part of the iris, a lash line, blur and noise, at known
positions. And the gaze read from such eyes drawn where the generic rig's eyes are."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from fitting.gaze import find_iris, lid_opening_mask

SKIN = (110, 140, 190)
SCLERA = (215, 220, 228)
BROWN = (35, 60, 95)
BLUE = (150, 120, 90)


def _fx(p) -> tuple[int, int]:
    """A point in OpenCV's fixed point (4 fractional bits, ``shift=4``)."""
    return int(np.round(p[0] * 16)), int(np.round(p[1] * 16))


def _poly(curve: np.ndarray) -> list[np.ndarray]:
    return [np.round(curve * 16).astype(np.int32)]


def almond(c0, c1, up_px: float, low_px: float, n: int = 40):
    """Upper and lower lid curves (n points each, corner to corner) and the six iBUG points."""
    s = np.linspace(0, 1, n)
    c0 = np.asarray(c0, float)
    ax = np.asarray(c1, float) - c0
    ex = ax / np.linalg.norm(ax)
    ey = np.array([ex[1], -ex[0]])
    top = c0 + s[:, None] * ax + (up_px * 4 * s * (1 - s))[:, None] * ey
    bot = c0 + s[:, None] * ax - (low_px * 4 * s * (1 - s))[:, None] * ey
    k = [round(n / 3), round(2 * n / 3)]
    six = np.array([top[0], top[k[0]], top[k[1]], top[-1], bot[k[1]], bot[k[0]]])
    return top, bot, six


def draw_eye(img, top, bot, iris_c, r, colour, rng, pupil=True, highlight=(-0.35, -0.35)):
    """An eye into ``img``: sclera between the lids, the iris (textured), pupil and
    highlight inside the opening only, and a lash line on the upper lid."""
    opening = np.concatenate([top, bot[::-1]])
    inside = np.zeros(img.shape[:2], np.uint8)
    cv2.fillPoly(inside, _poly(opening), 255, cv2.LINE_AA, shift=4)
    eye = np.full_like(img, SCLERA)
    ring = np.zeros(img.shape[:2], np.uint8)
    cv2.circle(ring, _fx(iris_c), int(r * 16), 255, -1, cv2.LINE_AA, shift=4)
    tex = np.clip(np.array(colour, float) + rng.normal(0, 12, img.shape), 0, 255)
    a = (ring / 255.0)[..., None]
    eye = (eye * (1 - a) + tex * a).astype(np.uint8)
    if pupil:
        cv2.circle(eye, _fx(iris_c), int(r * 0.42 * 16), (12, 12, 14), -1, cv2.LINE_AA, shift=4)
    hl = np.asarray(iris_c) + np.asarray(highlight) * r
    cv2.circle(
        eye, _fx(hl), int(max(r * 0.18, 0.8) * 16), (250, 250, 250), -1, cv2.LINE_AA, shift=4
    )
    m = (inside / 255.0)[..., None]
    img[:] = (img * (1 - m) + eye * m).astype(np.uint8)
    cv2.polylines(img, _poly(top), False, (45, 45, 55), 1, cv2.LINE_AA, shift=4)


def _finish(img, rng, noise=4.0):
    img = cv2.GaussianBlur(img, (0, 0), 0.7)
    return np.clip(img + rng.normal(0, noise, img.shape), 0, 255).astype(np.uint8)


@pytest.mark.parametrize(
    ("r", "colour", "centre", "seed"),
    [
        (8.0, BROWN, (30.0, 21.0), 0),
        (8.0, BROWN, (24.3, 23.6), 1),  # looking in and down
        (8.0, BLUE, (36.6, 18.2), 2),  # up: the upper lid covers a third of the iris
        (4.5, BROWN, (27.4, 20.5), 3),  # the labeller's scale: an iris 9 px across
        (4.5, BLUE, (33.2, 21.3), 4),
    ],
)
def test_the_iris_centre_is_found_under_lids_highlight_and_noise(r, colour, centre, seed):
    rng = np.random.default_rng(seed)
    k = r / 8.0
    img = np.full((44, 64, 3), SKIN, np.uint8)
    top, bot, six = almond((32 - 21 * k, 22.0), (32 + 21 * k, 21.0), 8.5 * k, 6.0 * k)
    c = (32 + (centre[0] - 30) * k, 21 + (centre[1] - 21) * k)
    draw_eye(img, top, bot, c, r, colour, rng)
    img = _finish(img, rng)
    six = six + rng.normal(0, 0.3, six.shape)  # landmarks are never exact
    found = find_iris(img, lid_opening_mask(six, img.shape[:2], 0.7), r * 1.05)
    assert found is not None
    err = np.hypot(found.centre_px[0] - c[0], found.centre_px[1] - c[1])
    # a tenth of the radius (0.45 px at the labeller's scale, 0.07 of eyeLook travel)
    assert err < 0.12 * r, (found, c)


def test_a_closed_eye_shows_no_iris():
    rng = np.random.default_rng(7)
    img = _finish(np.full((44, 64, 3), SKIN, np.uint8), rng)
    _top, _bot, six = almond((11.0, 22.0), (53.0, 21.0), 0.6, 0.4)
    assert find_iris(img, lid_opening_mask(six, img.shape[:2], 0.7), 8.0) is None


def test_a_dark_spot_outside_the_opening_does_not_pull_the_iris_out():
    rng = np.random.default_rng(8)
    img = np.full((44, 64, 3), SKIN, np.uint8)
    cv2.circle(img, (44, 34), 5, (20, 25, 30), -1, cv2.LINE_AA)  # a mole under the eye
    top, bot, six = almond((11.0, 22.0), (53.0, 21.0), 8.5, 6.0)
    draw_eye(img, top, bot, (26.0, 21.5), 8.0, BROWN, rng)
    img = _finish(img, rng)
    found = find_iris(img, lid_opening_mask(six, img.shape[:2], 0.7), 8.0)
    assert found is not None and np.hypot(found.centre_px[0] - 26, found.centre_px[1] - 21.5) < 1


def _lid_through(p0, p1, p2, p3, n: int = 40) -> np.ndarray:
    """The cubic through four points at s = 0, 1/3, 2/3, 1 (a lid through its landmarks)."""
    pts = np.array([p0, p1, p2, p3])
    coef = np.polyfit([0.0, 1 / 3, 2 / 3, 1.0], pts, 3)
    s = np.linspace(0, 1, n)
    return np.stack([np.polyval(coef[:, k], s) for k in range(2)], axis=1)


def test_gaze_is_read_from_eyes_drawn_where_the_rigs_eyes_are():
    """The chain from pixels to eyeLook* weights, on the generic rig at a turned pose: each
    eye's opening is drawn through the rig's six eye landmarks, the iris where the rig's
    definition of gaze puts it (GAZE_X_MM, GAZE_Y_MM of travel at weight 1), by OpenCV."""
    from capture.messages import CameraCalibration
    from fitting.arkit import INDEX
    from fitting.fit_geometry import FitGeometry
    from fitting.gaze import (
        IRIS_RADIUS_ANATOMY_MM,
        LEFT_EYE_LANDMARKS,
        RIGHT_EYE_LANDMARKS,
        IrisGaze,
    )
    from fitting.geometry import pose_points, project
    from fitting.rig import generic_rig
    from fitting.rig_mesh import EYE_X_MM, EYE_Y_MM, GAZE_X_MM, GAZE_Y_MM

    geo = FitGeometry(generic_rig())
    # a camera closer than the bench's, so the test sees ~1/3 px errors as ~0.05 of gaze
    cal = CameraCalibration(640, 400, 900.0, 900.0, 319.5, 199.5)
    pose = np.array([0.04, 0.12, -0.03, 5.0, -10.0, 560.0])
    rng = np.random.default_rng(11)
    lm_px = project(pose_points(geo.lm_neutral, pose), cal)
    for look_x, look_y in ((0.5, 0.0), (-0.4, 0.3), (0.0, -0.3), (0.2, 0.2)):
        img = np.full((400, 640, 3), SKIN, np.uint8)
        for sgn, sl in ((1.0, LEFT_EYE_LANDMARKS), (-1.0, RIGHT_EYE_LANDMARKS)):
            e = lm_px[sl]
            z_eye = geo.lm_neutral[sl, 2].mean()
            # both eyes turn together: the same shift in x (out for the left eye, +x)
            iris_head = np.array(
                [sgn * EYE_X_MM + look_x * GAZE_X_MM, EYE_Y_MM + look_y * GAZE_Y_MM, z_eye]
            )
            c_px = project(pose_points(iris_head[None], pose), cal)[0]
            r_px = (
                cal.fx * IRIS_RADIUS_ANATOMY_MM / pose_points(geo.lm_neutral[sl], pose)[:, 2].mean()
            )
            top = _lid_through(e[0], e[1], e[2], e[3])
            bot = _lid_through(e[0], e[5], e[4], e[3])
            draw_eye(img, top, bot, c_px, r_px, BROWN, rng)
        img = _finish(img, rng)
        w = IrisGaze(geo, cal)(img, np.zeros(52), pose)
        assert w is not None
        out_l = w[INDEX["eyeLookOutLeft"]] - w[INDEX["eyeLookInLeft"]]
        out_r = w[INDEX["eyeLookOutRight"]] - w[INDEX["eyeLookInRight"]]
        down = w[INDEX["eyeLookDownLeft"]] - w[INDEX["eyeLookUpLeft"]]
        assert abs(out_l - look_x) < 0.08 and abs(out_r + look_x) < 0.08, (look_x, out_l, out_r)
        assert abs(down - look_y) < 0.12, (look_y, down)


def test_the_subjects_rest_is_the_takes_median_reading():
    """A subject whose iris rests 1.2 mm out and 0.9 mm below where the rig's does: read
    against the rig's rest every look is off by that much; with ``recentre_readings`` the
    take's median reading (mostly looking ahead) is the rest, and the looks come back."""
    from capture.messages import CameraCalibration
    from fitting.arkit import INDEX
    from fitting.fit_geometry import FitGeometry
    from fitting.gaze import (
        IRIS_RADIUS_ANATOMY_MM,
        LEFT_EYE_LANDMARKS,
        RIGHT_EYE_LANDMARKS,
        IrisConfig,
        IrisGaze,
    )
    from fitting.geometry import pose_points, project
    from fitting.rig import generic_rig
    from fitting.rig_mesh import EYE_X_MM, EYE_Y_MM, GAZE_X_MM, GAZE_Y_MM

    geo = FitGeometry(generic_rig())
    cal = CameraCalibration(640, 400, 900.0, 900.0, 319.5, 199.5)
    pose = np.array([0.02, -0.1, 0.0, 0.0, -5.0, 560.0])
    lm_px = project(pose_points(geo.lm_neutral, pose), cal)
    rest_x, rest_y = 1.2, 0.9
    looks = [(0.0, 0.0)] * 4 + [(0.4, 0.0), (-0.3, 0.0), (0.0, 0.0), (0.3, 0.0), (-0.4, 0.0)]
    rng = np.random.default_rng(3)
    frames = []
    for look_x, look_y in looks:
        img = np.full((400, 640, 3), SKIN, np.uint8)
        for sgn, sl in ((1.0, LEFT_EYE_LANDMARKS), (-1.0, RIGHT_EYE_LANDMARKS)):
            e = lm_px[sl]
            iris_head = np.array([sgn * EYE_X_MM + rest_x + look_x * GAZE_X_MM,
                                  EYE_Y_MM + rest_y + look_y * GAZE_Y_MM,
                                  geo.lm_neutral[sl, 2].mean()])  # fmt: skip
            c_px = project(pose_points(iris_head[None], pose), cal)[0]
            z = pose_points(geo.lm_neutral[sl], pose)[:, 2].mean()
            top = _lid_through(e[0], e[1], e[2], e[3])
            bot = _lid_through(e[0], e[5], e[4], e[3])
            draw_eye(img, top, bot, c_px, cal.fx * IRIS_RADIUS_ANATOMY_MM / z, BROWN, rng)
        frames.append(_finish(img, rng))

    def errors(cfg: IrisConfig) -> np.ndarray:
        gaze = IrisGaze(geo, cal, cfg)
        out = []
        for img, (look_x, _y) in zip(frames, looks, strict=True):
            w = gaze(img, np.zeros(52), pose)
            assert w is not None
            out.append(w[INDEX["eyeLookOutLeft"]] - w[INDEX["eyeLookInLeft"]] - look_x)
        return np.abs(np.array(out[4:]))  # after the first looks ahead

    assert errors(IrisConfig()).min() > 0.15  # the rig's rest: 1.2 mm is 0.4 of travel
    got = errors(IrisConfig(recentre_readings=50))
    assert got.max() < 0.08, got


def test_skin_the_lids_take_in_past_the_eye_corner_is_not_taken_for_the_iris():
    """The rig's lids reach past the subject's inner eye corner (as on a held-out sim subject):
    the opening takes in dark, shadowed skin by the nose, darker than the iris. Searched over
    the whole opening the shadow wins; within the eye's travel window the iris is found."""
    rng = np.random.default_rng(9)
    dark_skin = (45, 55, 70)
    img = np.full((44, 80, 3), dark_skin, np.uint8)
    top, bot, _six = almond((11.0, 22.0), (53.0, 21.0), 8.5, 6.0)
    draw_eye(img, top, bot, (30.0, 21.5), 4.5, BROWN, rng)
    cv2.ellipse(img, (62, 22), (7, 5), 0, 0, 360, (12, 14, 18), -1, cv2.LINE_AA)  # the shadow
    img = _finish(img, rng)
    # the rig's lids: from the subject's outer corner to 16 px past the inner one
    _t, _b, lids = almond((11.0, 22.0), (69.0, 21.0), 8.5, 6.0)
    opening = lid_opening_mask(lids, img.shape[:2], 0.7)
    whole = find_iris(img, opening, 4.5)
    assert whole is not None and whole.centre_px[0] > 55, whole  # the shadow
    # rest at x 32, full travel 7 px a side, 1.5 times: centres within x 21.5-42.5
    found = find_iris(img, opening, 4.5, window=(21.5, 42.5, 14.0, 29.0))
    assert found is not None, found
    assert np.hypot(found.centre_px[0] - 30.0, found.centre_px[1] - 21.5) < 1.0, found
    # a window the opening does not reach: no iris
    assert find_iris(img, opening, 4.5, window=(90.0, 95.0, 14.0, 29.0)) is None
