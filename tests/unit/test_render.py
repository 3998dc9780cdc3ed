"""The renderer: geometry it must get exactly right, and the looks each condition must have."""

from __future__ import annotations

import pickle
from dataclasses import dataclass, replace

import cv2
import numpy as np
import pytest

from capture.errors import ConfigError
from fitting.geometry import pose_points, project_points
from fitting.rig import Region as RigRegion
from fitting.rig import generic_rig
from sim.face.regions import Region
from sim.render import (
    CONDITIONS,
    Background,
    DepthNoise,
    RenderConfig,
    Renderer,
    RigBake,
    bake_rig,
    oak_d_calibration,
)

CAL = oak_d_calibration()
NEUTRAL = np.zeros(52)
POSE = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 600.0])


# A painted rig's palette (the renderer's other path: a rig with ``paint``), sRGB BGR.
PALETTE = {
    RigRegion.SKIN: (125, 155, 205),
    RigRegion.LIPS: (95, 95, 170),
    RigRegion.SCLERA: (225, 230, 235),
    RigRegion.IRIS: (50, 75, 95),
    RigRegion.PUPIL: (15, 15, 15),
    RigRegion.BROW: (40, 50, 65),
    RigRegion.MOUTH_INTERIOR: (45, 40, 95),
    RigRegion.TEETH: (205, 220, 228),
    RigRegion.TONGUE: (95, 95, 175),
    RigRegion.NOSTRIL: (45, 55, 85),
    RigRegion.EYELID_LINE: (50, 60, 95),
}


@dataclass(frozen=True)
class _Subject:
    rig: object
    palette: dict
    bake: RigBake


@pytest.fixture(scope="module")
def subject():
    """The sim's default subject: its own face, with per-vertex materials."""
    from sim.subject import make_subject

    s = make_subject(7)
    return _Subject(s.face, s.palette, bake_rig(s.face))


@pytest.fixture(scope="module")
def painted():
    """A rig with procedural paint (the labeller's generic rig), the renderer's other path."""
    rig = generic_rig()
    return _Subject(rig, PALETTE, bake_rig(rig))


def make_renderer(subject, **config):
    return Renderer(CAL, subject.rig, subject.palette, RenderConfig(**config), bake=subject.bake)


@pytest.fixture(scope="module")
def renderer(subject):
    return make_renderer(subject)


def render(r, weights=NEUTRAL, pose=POSE, seed=0, depth=True, t_s=0.5):
    return r.render(weights, pose, t_s, np.random.default_rng(seed), with_depth=depth)


def grey(img):
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float64)


def material_pixel(rig, region, pose=POSE, weights=NEUTRAL):
    """Pixels of the vertices made of ``region`` (posed and projected)."""
    verts = rig.shape(weights)
    sel = np.asarray(rig.vertex_regions) == region
    assert sel.any(), f"the face has no vertex of {region!r}"
    return project_points(verts[sel], pose, CAL), sel


def test_oak_calibration_has_the_oak_field_of_view():
    cal = oak_d_calibration(640, 400)
    hfov = 2 * np.degrees(np.arctan(cal.width / 2 / cal.fx))
    assert hfov == pytest.approx(69.0, abs=1e-9)
    assert cal.fx == cal.fy
    assert (cal.cx, cal.cy) == (319.5, 199.5)
    big = oak_d_calibration(1280, 800)
    assert big.fx == pytest.approx(2 * cal.fx)


def test_config_rejects_an_unknown_condition_and_a_size_mismatch(subject):
    with pytest.raises(ConfigError, match="condition"):
        RenderConfig(condition="foggy")
    with pytest.raises(ConfigError, match="calibration"):
        Renderer(oak_d_calibration(640, 360), subject.rig, subject.palette, RenderConfig())


def test_face_depth_at_the_default_distance(renderer):
    res = render(renderer)
    face = (res.coverage == 1) & (res.depth_mm > 0)
    assert face.sum() > 10_000, "the head should cover a good part of the frame"
    d = res.depth_mm[face].astype(float)
    assert 300 <= d.min() and d.max() <= 1200
    # the face's front lies 500-600 mm away when the head centre is at 600 mm
    assert 480 <= np.median(d) <= 620


def test_head_is_tall_enough_for_face_detectors(renderer):
    res = render(renderer, depth=False)
    rows = np.flatnonzero((res.coverage == 1).any(axis=1))
    assert rows[-1] - rows[0] >= 170, "MediaPipe needs ~120 px; Haar is happier above ~150 px"


def test_landmarks_are_the_exact_projection_of_the_posed_mesh(renderer, subject):
    rig = subject.rig
    w = NEUTRAL.copy()
    w[17], w[23], w[41] = 0.5, 0.4, 0.3  # jawOpen, mouthSmileLeft, browDownLeft
    pose = np.array([0.05, 0.2, -0.04, 15.0, -10.0, 620.0])
    res = render(renderer, w, pose)
    expect = project_points(rig.landmarks(rig.shape(w)), pose, CAL)
    assert np.abs(res.landmarks_2d - expect).max() < 0.5
    x0, y0, x1, y1 = res.face_box
    p = res.landmarks_2d
    assert ((p[:, 0] >= x0) & (p[:, 0] <= x1) & (p[:, 1] >= y0) & (p[:, 1] <= y1)).all()
    # near-frontal: brows, nose, eyes and mouth (17-67) are all in sight, on head pixels
    assert res.landmarks_visible[17:].all()
    ij = np.round(p[17:]).astype(int)
    assert (res.coverage[ij[:, 1], ij[:, 0]] == 1).all()


def test_a_turned_head_hides_the_far_side_landmarks(renderer, subject):
    lm_head = subject.rig.landmarks(subject.rig.neutral_mm)
    hidden_x = []
    for yaw in (1.2, -1.2):  # ~70 deg either way
        res = render(renderer, pose=np.array([0.0, yaw, 0.0, 0.0, 0.0, 600.0]), depth=False)
        hidden = ~res.landmarks_visible[17:]
        assert 3 <= hidden.sum() <= 35
        hidden_x.append(np.median(lm_head[17:][hidden, 0]))
    # turning one way hides one half of the face, the other way the other half
    assert hidden_x[0] * hidden_x[1] < 0


def test_pupils_and_lips_are_darker_than_skin(renderer, subject):
    rig = subject.rig
    res = render(renderer, depth=False)
    g = cv2.GaussianBlur(grey(res.bgr), (0, 0), 1.0)

    def mean_at(px):
        ij = np.round(px).astype(int)
        return float(g[ij[:, 1], ij[:, 0]].mean())

    # skin: the median over skin vertices inside the landmarks' box (the frontal face)
    skin_px, _ = material_pixel(rig, Region.SKIN)
    lo, hi = res.landmarks_2d.min(axis=0), res.landmarks_2d.max(axis=0)
    inside = np.all((skin_px > lo) & (skin_px < hi), axis=1)
    ij = np.round(skin_px[inside]).astype(int)
    on_head = res.coverage[ij[:, 1], ij[:, 0]] == 1
    skin = float(np.median(g[ij[on_head, 1], ij[on_head, 0]]))
    pupil_px, _ = material_pixel(rig, Region.PUPIL)
    lips_px, _ = material_pixel(rig, Region.LIPS)
    sclera_px, _ = material_pixel(rig, Region.SCLERA)
    # the pupil is about 3 px across at 600 mm: after the optics' blur it reads dark, not black
    assert mean_at(pupil_px) < 0.6 * skin
    assert mean_at(pupil_px) < 0.6 * np.percentile(
        g[tuple(np.round(sclera_px[:, ::-1]).astype(int).T)], 90
    )
    assert mean_at(lips_px) < skin


def test_same_rng_state_gives_the_same_frame_and_pickling_keeps_it(renderer):
    a = render(renderer, seed=3)
    b = render(renderer, seed=3)
    c = render(pickle.loads(pickle.dumps(renderer)), seed=3)
    d = render(renderer, seed=4)
    assert np.array_equal(a.bgr, b.bgr) and np.array_equal(a.depth_mm, b.depth_mm)
    assert np.array_equal(a.bgr, c.bgr) and np.array_equal(a.depth_mm, c.depth_mm)
    assert not np.array_equal(a.bgr, d.bgr), "another rng state must give other noise"


def test_back_face_culling_changes_nothing_visible(subject):
    # depth without random parts: the rng draws for holes depend on the whole frame
    exact = DepthNoise(disparity_sigma_px=0.0, grazing_ramp_deg=0.0, dropout=0.0)
    on = make_renderer(subject, depth=exact)
    off = make_renderer(subject, depth=exact, cull_back_faces=False)
    w = NEUTRAL.copy()
    w[23] = w[24] = 0.5  # a smile, the mouth closed
    w[2] = w[9] = 0.4  # eyes turned, lids following
    pose = np.array([0.1, -0.25, 0.05, 0.0, 0.0, 600.0])
    a, b = render(on, w, pose), render(off, w, pose)
    # With the mouth closed the face is a closed surface; only the open bottom of the neck
    # differs (without culling one sees into it), so compare the face. (The mouth's cavity
    # is wound inwards and relies on culling once the lips part: RenderConfig's note.)
    box = _box(a)
    assert np.array_equal(a.bgr[box], b.bgr[box])
    assert np.array_equal(a.depth_mm[box], b.depth_mm[box])
    assert np.array_equal(a.coverage[box], b.coverage[box])


class _Plane:
    """A flat 400 x 400 mm square facing the camera, at z = 0 of its head frame."""

    def __init__(self) -> None:
        n = 21
        u, v = np.meshgrid(np.linspace(-200, 200, n), np.linspace(-200, 200, n))
        self.neutral_mm = np.stack([u.ravel(), v.ravel(), np.zeros(n * n)], axis=1)
        idx = np.arange(n * n).reshape(n, n)
        a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
        # counter-clockwise seen from -z (the camera side), with y down
        self.faces = np.concatenate(
            [np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)]
        ).astype(np.int32)

    def shape(self, weights):
        return self.neutral_mm

    def landmarks(self, vertices):
        return vertices[np.arange(68) * 6]

    def paint(self, points, weights):
        return np.zeros(len(points), np.uint8)


def test_depth_noise_grows_with_the_square_of_distance():
    plane = _Plane()
    r = Renderer(CAL, plane, {RigRegion.SKIN: (150, 160, 170)}, RenderConfig())
    stds = []
    for z in (600.0, 1200.0):
        res = render(r, pose=np.array([0, 0, 0, 0, 0, z]), seed=11)
        patch = res.depth_mm[170:230, 290:350].astype(float)
        assert (patch > 0).mean() > 0.98, "a frontal plane has (almost) no holes"
        patch = patch[patch > 0]
        assert abs(np.median(patch) - z) <= 0.01 * z
        stds.append(patch.std())
    # sigma_z = z^2 / (f B) * sigma_d: four times at twice the distance (quantisation adds)
    assert stds[0] > 0.5, "depth at 600 mm should not be exact"
    assert 2.5 < stds[1] / stds[0] < 6.0


def test_grazing_angles_leave_holes_at_the_silhouette(renderer):
    res = render(renderer)
    head = (res.coverage == 1).astype(np.uint8)
    interior = cv2.erode(head, np.ones((17, 17), np.uint8)).astype(bool)
    rim = head.astype(bool) & ~cv2.erode(head, np.ones((3, 3), np.uint8)).astype(bool)
    holes = res.depth_mm == 0
    assert holes[rim].mean() > 0.5
    assert holes[interior].mean() < 0.05


@pytest.fixture(scope="module")
def by_condition(subject):
    w = NEUTRAL.copy()
    w[17] = 0.2
    pose = np.array([0.0, 0.1, 0.0, 0.0, 0.0, 600.0])
    out = {}
    for c in CONDITIONS:
        r = make_renderer(subject, condition=c)
        out[c] = render(r, w, pose, seed=5)
    return out


def test_dark_is_darker(by_condition):
    assert grey(by_condition["dark"].bgr).mean() < 0.5 * grey(by_condition["clean"].bgr).mean()


def _box(res):
    x0, y0, x1, y1 = (round(v) for v in res.face_box)
    return slice(max(y0, 0), y1), slice(max(x0, 0), x1)


def test_blur_lowers_high_frequency_energy(by_condition):
    def hf(res):
        g = grey(res.bgr)[_box(res)]
        return cv2.Laplacian(cv2.GaussianBlur(g, (0, 0), 0.8), cv2.CV_64F).var()

    assert hf(by_condition["blur"]) < 0.5 * hf(by_condition["clean"])


def test_noisy_has_more_pixel_noise(by_condition):
    def noise(res):
        g = grey(res.bgr)[20:120, 20:200]  # a patch of wall
        return (g - cv2.GaussianBlur(g, (0, 0), 2.0)).std()

    assert noise(by_condition["noisy"]) > 2.0 * noise(by_condition["clean"])


def test_occluder_covers_the_face_in_rgb_and_depth(by_condition):
    clean, occ = by_condition["clean"], by_condition["occluded"]
    box = _box(clean)
    hand = occ.coverage[box] == 2
    assert 0.1 < hand.mean() < 0.6, "the hand covers part of the face, not all of it"
    was_head = clean.coverage[box] == 1
    covered = hand & was_head
    diff = np.abs(grey(occ.bgr)[box] - grey(clean.bgr)[box])
    assert diff[covered].mean() > 3 * diff[~hand & was_head].mean()
    d_occ = occ.depth_mm[box].astype(float)
    d_clean = clean.depth_mm[box].astype(float)
    both = covered & (d_occ > 0) & (d_clean > 0)
    assert np.median(d_clean[both] - d_occ[both]) > 15, "the hand is in front of the face"
    assert occ.landmarks_visible.sum() < clean.landmarks_visible.sum()


def test_the_wall_gives_depth_behind_the_head(renderer):
    res = render(renderer)
    wall = (res.coverage == 0) & (res.depth_mm > 0)
    assert wall.mean() > 0.7
    d = res.depth_mm[wall].astype(float)
    bg = Background()
    assert np.median(d) == pytest.approx(bg.distance_mm, rel=0.15)


HAAR_POSES = [
    (np.zeros(52), (0.0, 0.0, 0.0)),
    ({17: 0.4}, (0.0, np.radians(15), 0.0)),  # jawOpen, yaw +15
    ({23: 0.6, 24: 0.6}, (0.0, np.radians(-15), 0.0)),  # smile, yaw -15
    ({43: 0.5}, (np.radians(8), np.radians(8), np.radians(4))),  # browInnerUp, pitch, roll
]


# Subjects across the Monk scale: 22 (tone 1.5), 2 (2.2, stubble), 3 (4.7, beard), 4 (6.6,
# glasses), 1 (9.3), 19 (9.7, beard). Subject 16 (1.4 with a full beard and glasses) misses
# one of the four (the smile at -15 deg yaw): a beard with glasses is hard for the cascade;
# the take-level test (tests/sim/test_sim_detectors.py, >= 80% a take) covers it (100%).
@pytest.mark.parametrize("seed", [22, 2, 3, 4, 1, 19])
def test_haar_cascade_finds_the_face(seed):
    subject_mod = pytest.importorskip("sim.subject", reason="needs sim/subject.py (subjects)")
    subject = subject_mod.make_subject(seed)
    r = Renderer(CAL, subject.face, subject.palette, RenderConfig())
    cascade = cv2.CascadeClassifier(cv2.data.haarcascades + "haarcascade_frontalface_default.xml")
    found = 0
    for i, (w, rot) in enumerate(HAAR_POSES):
        weights = np.zeros(52)
        if isinstance(w, dict):
            for k, v in w.items():
                weights[k] = v
        res = render(r, weights, np.array([*rot, 0.0, 0.0, 600.0]), seed=i, depth=False)
        faces = cascade.detectMultiScale(grey(res.bgr).astype(np.uint8), 1.1, 4, minSize=(60, 60))
        cx = (res.face_box[0] + res.face_box[2]) / 2
        cy = (res.face_box[1] + res.face_box[3]) / 2
        hit = any(x <= cx <= x + fw and y <= cy <= y + fh for x, y, fw, fh in faces)
        found += hit
    assert found == len(HAAR_POSES), f"subject {seed}: Haar found {found}/{len(HAAR_POSES)}"


def test_replace_keeps_validation():
    with pytest.raises(ConfigError):
        replace(RenderConfig(), noisy_gain=0.5)


def test_painting_only_feature_triangles_changes_no_pixel(painted):
    fast = make_renderer(painted)
    full = make_renderer(painted, paint_features_only=False)
    rng = np.random.default_rng(8)
    for _ in range(3):
        w = rng.uniform(0.0, 0.8, 52)  # eyes half shut, looking about, mouth moving
        pose = np.array([*rng.normal(0.0, 0.12, 3), 0.0, 0.0, 600.0])
        a, b = render(fast, w, pose, depth=False), render(full, w, pose, depth=False)
        assert np.array_equal(a.bgr, b.bgr)


def test_a_bake_of_another_mesh_is_refused(subject):
    plane = _Plane()
    with pytest.raises(ConfigError, match="bake"):
        Renderer(CAL, plane, PALETTE, RenderConfig(), bake=subject.bake)


def test_casting_only_inside_the_hull_misses_no_head_pixel(subject):
    import open3d as o3d

    renderer = make_renderer(subject, background=Background(torso=False))
    w = NEUTRAL.copy()
    w[17] = 0.4
    pose = np.array([0.1, 0.3, -0.1, 20.0, 10.0, 560.0])
    res = render(renderer, w, pose, depth=False)
    # every pixel's ray against the posed mesh's camera-facing triangles, no box, no hull
    # (culling is checked on its own above; it differs only inside the open neck)
    v = pose_points(subject.rig.shape(w), pose).astype(np.float32)
    f = subject.rig.faces
    facing = (
        np.einsum(
            "ij,ij->i", np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), v[f[:, 0]]
        )
        < 0
    )
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f[facing].astype(np.uint32)))
    u, vv = np.meshgrid(np.arange(CAL.width), np.arange(CAL.height))
    d = np.stack([(u - CAL.cx) / CAL.fx, (vv - CAL.cy) / CAL.fy, np.ones_like(u, float)], -1)
    rays = np.concatenate([np.zeros_like(d), d], -1).astype(np.float32)
    hit = np.isfinite(scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy())
    assert np.array_equal(hit, res.coverage == 1)


def test_the_eyes_are_geometry_that_turns_and_closes(renderer, subject):
    rig = subject.rig
    g0 = cv2.GaussianBlur(grey(render(renderer, depth=False).bgr), (0, 0), 1.0)
    pupil_px, _ = material_pixel(rig, Region.PUPIL)
    left = pupil_px[:, 0] > CAL.cx
    ij = np.round(pupil_px[left].mean(axis=0)).astype(int)
    w = NEUTRAL.copy()
    w[0] = w[7] = 1.0  # eyeBlink: the lid shell covers the eyeball
    g_blink = cv2.GaussianBlur(grey(render(renderer, w, depth=False).bgr), (0, 0), 1.0)
    assert g_blink[ij[1], ij[0]] > 2.0 * g0[ij[1], ij[0]]
    w = NEUTRAL.copy()
    w[3] = 1.0  # eyeLookOutLeft: the left eye (image right) turns to image right
    turned_px, _ = material_pixel(rig, Region.PUPIL, weights=w)
    shift = turned_px[turned_px[:, 0] > CAL.cx].mean(axis=0) - pupil_px[left].mean(axis=0)
    assert shift[0] > 3.0 and abs(shift[1]) < 1.5
    g_turn = cv2.GaussianBlur(grey(render(renderer, w, depth=False).bgr), (0, 0), 1.0)
    kj = np.round(turned_px[turned_px[:, 0] > CAL.cx].mean(axis=0)).astype(int)
    assert g_turn[kj[1], kj[0]] < g_turn[ij[1], ij[0]]  # the dark pupil went with it
