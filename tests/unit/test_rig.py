"""The generic ARKit-52 rig: mesh, shapes where their names say, landmarks, paint, files."""

from __future__ import annotations

import numpy as np
import pytest

from capture.errors import ConfigError
from fitting.arkit import BLENDSHAPE_NAMES, INDEX, N_BLENDSHAPES
from fitting.rig import FaceRig, Region, generic_rig
from fitting.rig_mesh import EYE_X_MM, EYE_Y_MM, eye_lid_curves


@pytest.fixture(scope="module")
def rig() -> FaceRig:
    return generic_rig()


def w_of(**kw: float) -> np.ndarray:
    w = np.zeros(N_BLENDSHAPES)
    for k, v in kw.items():
        w[INDEX[k]] = v
    return w


def skin_ids(rig: FaceRig) -> np.ndarray:
    from fitting.rig import generic_mesh_build

    return np.nonzero(~generic_mesh_build().is_pocket)[0]


def surface_samples(
    rig: FaceRig, centre_xy: tuple[float, float], radius_mm: float, n_per_tri: int = 12
) -> np.ndarray:
    """Random points on the neutral skin (barycentric) whose x, y lie near ``centre_xy``."""
    rng = np.random.default_rng(7)
    v = rig.neutral_mm
    tri = v[rig.faces]
    c = tri.mean(axis=1)
    near = (np.hypot(c[:, 0] - centre_xy[0], c[:, 1] - centre_xy[1]) < radius_mm) & (
        c[:, 2] < -60.0
    )
    t = tri[near]
    b = rng.dirichlet((1.0, 1.0, 1.0), size=(t.shape[0], n_per_tri))
    return np.einsum("tnk,tkj->tnj", b, t).reshape(-1, 3)


# ---- mesh -----------------------------------------------------------------------------------
def test_arrays_have_the_documented_shapes_and_types(rig: FaceRig) -> None:
    v = rig.neutral_mm
    assert v.dtype == np.float64 and v.ndim == 2 and v.shape[1] == 3
    assert 5_000 <= v.shape[0] <= 15_000
    assert (
        rig.faces.dtype == np.int32
        and rig.faces.shape[1] == 3
        and 10_000 <= rig.faces.shape[0] <= 30_000
    )
    assert rig.deltas_mm.dtype == np.float32 and rig.deltas_mm.shape == (52, v.shape[0], 3)
    assert rig.landmark_vertices.shape == (68,)
    assert rig.faces.min() >= 0 and rig.faces.max() < v.shape[0]
    assert generic_rig() is rig  # built once per process


def test_head_has_adult_proportions(rig: FaceRig) -> None:
    v = rig.neutral_mm
    lm = rig.landmarks(v)
    cranium = v[(np.abs(v[:, 1] + 40.0) < 10.0)]
    assert 140.0 < np.ptp(cranium[:, 0]) < 165.0  # width above the ears
    assert 215.0 < lm[8, 1] - v[:, 1].min() < 245.0  # menton to crown
    pupils = lm[36:42].mean(axis=0), lm[42:48].mean(axis=0)
    assert 58.0 < pupils[1][0] - pupils[0][0] < 68.0
    protrusion = lm[33, 2] - lm[30, 2]  # subnasale behind the tip
    assert 18.0 < protrusion < 28.0


def test_normals_point_out_of_the_skin_and_into_the_mouth(rig: FaceRig) -> None:
    from fitting.rig import generic_mesh_build

    b = generic_mesh_build()
    n = rig.vertex_normals()
    v = rig.neutral_mm
    skin = ~b.is_pocket
    outward = np.einsum("ij,ij->i", n[skin], v[skin] - np.array([0.0, 20.0, 0.0])) > 0.0
    assert outward.mean() > 0.97
    face = skin & (v[:, 2] < -90.0) & (np.abs(v[:, 0]) < 30.0)
    assert n[face, 2].mean() < -0.7  # the face looks to -z
    tri = v[rig.faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    in_pocket = b.is_pocket[rig.faces].all(axis=1)
    cavity = b.seam_mm[len(b.seam_mm) // 2] + np.array([0.0, 0.0, 20.0])
    into = np.einsum("ij,ij->i", fn[in_pocket], cavity - tri[in_pocket].mean(axis=1)) > 0.0
    assert into.mean() > 0.8


def test_open_mouth_shows_the_cavity_not_a_hole(rig: FaceRig) -> None:
    o3d = pytest.importorskip("open3d")
    from fitting.rig import generic_mesh_build

    b = generic_mesh_build()
    verts = rig.shape(w_of(jawOpen=1.0))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(verts.astype(np.float32), rig.faces.astype(np.uint32))
    lm = rig.landmarks(verts)
    ys = np.linspace(lm[62, 1] + 2.0, lm[66, 1] - 2.0, 9)
    rays = np.array(
        [[x, y, -300.0, 0.0, 0.0, 1.0] for x in (-8.0, 0.0, 8.0) for y in ys], dtype=np.float32
    )
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    prim = hit["primitive_ids"].numpy().astype(np.int64)
    assert np.all(prim != np.iinfo(np.uint32).max)
    tris = rig.faces[prim]
    assert b.is_pocket[tris].any(axis=1).all()  # every ray between the lips meets the pocket
    uv = hit["primitive_uvs"].numpy()
    bary = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)
    pts = np.einsum("nk,nkj->nj", bary, rig.neutral_mm[tris])
    labels = rig.paint(pts, w_of(jawOpen=1.0))
    inner = {Region.MOUTH_INTERIOR, Region.TEETH, Region.TONGUE, Region.LIPS}
    assert set(labels.tolist()) <= inner
    assert np.mean(labels == Region.MOUTH_INTERIOR) > 0.3


# ---- shapes ---------------------------------------------------------------------------------
# Where each shape must act: (x range, y range) of its displacement-weighted centroid.
EYE_L, EYE_R = ((15.0, 50.0), (-35.0, -5.0)), ((-50.0, -15.0), (-35.0, -5.0))
MOUTH = ((-30.0, 30.0), (35.0, 100.0))
EXPECTED_CENTROID = {
    **{
        f"eye{s}Left": EYE_L
        for s in ("Blink", "LookDown", "LookIn", "LookOut", "LookUp", "Squint", "Wide")
    },
    **{
        f"eye{s}Right": EYE_R
        for s in ("Blink", "LookDown", "LookIn", "LookOut", "LookUp", "Squint", "Wide")
    },
    **{n: ((-20.0, 20.0), (40.0, 110.0)) for n in ("jawForward", "jawLeft", "jawRight", "jawOpen")},
    **{n: MOUTH for n in ("mouthClose", "mouthFunnel", "mouthPucker", "mouthLeft", "mouthRight")},
    **{
        n: MOUTH
        for n in (
            "mouthRollLower",
            "mouthRollUpper",
            "mouthShrugLower",
            "mouthShrugUpper",
            "tongueOut",
        )
    },
    **{
        f"mouth{s}Left": ((5.0, 45.0), (20.0, 80.0))
        for s in ("Smile", "Frown", "Dimple", "Stretch", "Press", "LowerDown", "UpperUp")
    },
    **{
        f"mouth{s}Right": ((-45.0, -5.0), (20.0, 80.0))
        for s in ("Smile", "Frown", "Dimple", "Stretch", "Press", "LowerDown", "UpperUp")
    },
    "browDownLeft": ((10.0, 55.0), (-55.0, -20.0)),
    "browDownRight": ((-55.0, -10.0), (-55.0, -20.0)),
    "browInnerUp": ((-10.0, 10.0), (-55.0, -25.0)),
    "browOuterUpLeft": ((30.0, 60.0), (-55.0, -20.0)),
    "browOuterUpRight": ((-60.0, -30.0), (-55.0, -20.0)),
    "cheekPuff": ((-10.0, 10.0), (20.0, 65.0)),
    "cheekSquintLeft": ((15.0, 55.0), (-15.0, 20.0)),
    "cheekSquintRight": ((-55.0, -15.0), (-15.0, 20.0)),
    "noseSneerLeft": ((3.0, 25.0), (0.0, 50.0)),
    "noseSneerRight": ((-25.0, -3.0), (0.0, 50.0)),
}


def test_every_shape_acts_where_its_name_says(rig: FaceRig) -> None:
    assert set(EXPECTED_CENTROID) == set(BLENDSHAPE_NAMES)
    v = rig.neutral_mm
    for name in BLENDSHAPE_NAMES:
        d = np.linalg.norm(rig.deltas_mm[INDEX[name]], axis=1)
        assert 1.0 < d.max() < 60.0, f"{name}: largest displacement {d.max():.2f} mm"
        c = (v[:, :2] * d[:, None]).sum(axis=0) / d.sum()
        (x0, x1), (y0, y1) = EXPECTED_CENTROID[name]
        assert x0 <= c[0] <= x1 and y0 <= c[1] <= y1, f"{name}: centroid {c.round(1)}"


def mirror_index(rig: FaceRig) -> np.ndarray:
    """For each vertex, its mirror twin through x = 0 (same side of the lip seam)."""
    from scipy.spatial import cKDTree

    from fitting.rig import generic_mesh_build

    b = generic_mesh_build()
    key = np.column_stack([rig.neutral_mm, 100.0 * b.upper, 1000.0 * b.is_pocket])
    mirrored = key * np.array([-1.0, 1.0, 1.0, 1.0, 1.0])
    dist, j = cKDTree(key).query(mirrored)
    assert dist.max() < 1e-6  # the mesh is symmetric
    return j


# Which way a shape moves its strongest region, as a unit vector in the head frame
# (x = subject's left, y down, z away from the camera).
EXPECTED_DIRECTION = {
    "jawForward": (0.0, 0.0, -1.0),
    "jawLeft": (1.0, 0.0, 0.0),
    "jawRight": (-1.0, 0.0, 0.0),
    "mouthPucker": (0.0, 0.0, -1.0),
    "mouthFunnel": (0.0, 0.0, -1.0),
    "mouthLeft": (1.0, 0.0, 0.0),
    "mouthRight": (-1.0, 0.0, 0.0),
    "mouthFrownLeft": (0.0, 1.0, 0.0),
    "mouthDimpleLeft": (0.0, 0.0, 1.0),
    "mouthRollLower": (0.0, 0.0, 1.0),
    "mouthRollUpper": (0.0, 0.0, 1.0),
    "mouthShrugLower": (0.0, -1.0, 0.0),
    "mouthShrugUpper": (0.0, -1.0, 0.0),
    "mouthLowerDownLeft": (0.0, 1.0, 0.0),
    "mouthUpperUpLeft": (0.0, -1.0, 0.0),
    "browDownLeft": (0.0, 1.0, 0.0),
    "browInnerUp": (0.0, -1.0, 0.0),
    "browOuterUpLeft": (0.0, -1.0, 0.0),
    "cheekSquintLeft": (0.0, -1.0, 0.0),
    "noseSneerLeft": (0.0, -1.0, 0.0),
    "eyeWideLeft": (0.0, -1.0, 0.0),
    "eyeLookDownLeft": (0.0, 1.0, 0.0),
    "eyeLookUpLeft": (0.0, -1.0, 0.0),
    "tongueOut": (0.0, 0.0, -1.0),
}


def test_shapes_move_the_way_their_names_say(rig: FaceRig) -> None:
    for name, direction in EXPECTED_DIRECTION.items():
        d = rig.deltas_mm[INDEX[name]].astype(np.float64)
        mag = np.linalg.norm(d, axis=1)
        strong = mag > 0.7 * mag.max()
        mean_dir = d[strong].sum(axis=0)
        mean_dir /= np.linalg.norm(mean_dir)
        assert mean_dir @ np.array(direction) > 0.7, f"{name}: moves along {mean_dir.round(2)}"


def test_cheek_puff_inflates_the_cheeks(rig: FaceRig) -> None:
    d = rig.deltas_mm[INDEX["cheekPuff"]]
    n = rig.vertex_normals()
    mag = np.linalg.norm(d, axis=1)
    strong = mag > 0.5 * mag.max()
    outward = np.einsum("ij,ij->i", d[strong], n[strong]) / mag[strong]
    assert np.median(outward) > 0.7 and mag.max() > 5.0
    assert np.all(np.abs(rig.neutral_mm[strong, 0]) > 25.0)  # both cheeks, not the lips


def test_left_and_right_twins_mirror_each_other(rig: FaceRig) -> None:
    mirror = mirror_index(rig)
    for name in BLENDSHAPE_NAMES:
        if not name.endswith("Left"):
            continue
        dl = rig.deltas_mm[INDEX[name]]
        dr = rig.deltas_mm[INDEX[name.replace("Left", "Right")]]
        # The left field at +x equals the right field at -x, with dx negated.
        assert np.abs(dr[mirror] - dl * np.array([-1.0, 1.0, 1.0])).max() < 1e-3, name


def test_jaw_open_drops_the_chin_and_leaves_the_forehead(rig: FaceRig) -> None:
    d = rig.deltas_mm[INDEX["jawOpen"]]
    lm = rig.landmark_vertices
    v = rig.neutral_mm
    assert d[lm[8], 1] > 10.0  # menton moves down
    forehead = (v[:, 1] < -50.0) & (v[:, 2] < -40.0)
    assert np.abs(d[forehead]).max() < 1e-3
    assert np.abs(d[lm[27:31]]).max() < 1e-3  # nose
    # About a 22 degree rotation: the chin moves along its chord about the hinge.
    chord = np.linalg.norm(d[lm[8]])
    assert 30.0 < chord < 60.0


def test_lip_gap_opens_with_the_jaw_and_mouth_close_shuts_it(rig: FaceRig) -> None:
    def gap(w: np.ndarray) -> float:
        lm = rig.landmarks(rig.shape(w))
        return float(np.max(np.linalg.norm(lm[[61, 62, 63]] - lm[[67, 66, 65]], axis=1)))

    assert gap(w_of()) < 1e-6  # lips closed at neutral, seam copies coincide
    assert (
        np.linalg.norm(
            rig.landmarks(rig.shape(w_of(jawOpen=1.0)))[62]
            - rig.landmarks(rig.shape(w_of(jawOpen=1.0)))[66]
        )
        > 10.0
    )
    assert gap(w_of(jawOpen=1.0, mouthClose=1.0)) < 1.5
    assert gap(w_of(jawOpen=0.5, mouthClose=0.5)) < 1.5
    assert gap(w_of(mouthFunnel=1.0)) > 2.0  # a funnel opens the lips' middle


def test_blink_left_closes_the_left_upper_lid_only(rig: FaceRig) -> None:
    d = rig.deltas_mm[INDEX["eyeBlinkLeft"]]
    lm = rig.landmark_vertices
    assert np.all(d[lm[[43, 44]], 1] > 6.0)  # left (+x) upper lid comes down
    assert np.abs(d[lm[[37, 38]]]).max() < 1e-3  # the right eye's lid stays
    closed = rig.landmarks(rig.shape(w_of(eyeBlinkLeft=1.0)))
    assert np.all(np.abs(closed[[43, 44], 1] - closed[[47, 46], 1]) < 0.5)  # lids meet


def test_a_blink_covers_the_eye_with_the_lid_geometry(rig: FaceRig) -> None:
    """Not only paint: rays at the closed eye meet lid skin, not the eye's own surface."""
    o3d = pytest.importorskip("open3d")

    def seen_opening(blink: float, wide: float = 0.0, squint: float = 0.0) -> float:
        w = w_of(eyeBlinkLeft=blink, eyeWideLeft=wide, eyeSquintLeft=squint)
        verts = rig.shape(w)
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(verts.astype(np.float32), rig.faces.astype(np.uint32))
        xs, ys = np.meshgrid(
            np.linspace(-13.0, 13.0, 40) + EYE_X_MM, np.linspace(-5.0, 4.0, 20) + EYE_Y_MM
        )
        rays = np.zeros((xs.size, 6), dtype=np.float32)
        rays[:, 0], rays[:, 1], rays[:, 2], rays[:, 5] = xs.ravel(), ys.ravel(), -300.0, 1.0
        hit = scene.cast_rays(o3d.core.Tensor(rays))
        tri = rig.faces[hit["primitive_ids"].numpy().astype(np.int64)]
        uv = hit["primitive_uvs"].numpy()
        bary = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)
        p = np.einsum("nk,nkj->nj", bary, rig.neutral_mm[tri])
        u, top, bot = eye_lid_curves(p[:, 0], EYE_X_MM)
        eye = np.isin(rig.paint(p, w), [Region.SCLERA, Region.IRIS, Region.PUPIL])
        return float(np.mean((np.abs(u) < 1.0) & (p[:, 1] > top) & (p[:, 1] < bot) & eye))

    open_, half, closed = seen_opening(0.0), seen_opening(0.5), seen_opening(1.0)
    assert open_ > 0.6 and 0.3 * open_ < half < 0.8 * open_ and closed < 0.03
    wide, squint = seen_opening(0.0, wide=1.0), seen_opening(0.0, squint=1.0)
    assert wide > 1.1 * open_ and squint < 0.9 * open_


def test_smile_left_raises_the_left_corner(rig: FaceRig) -> None:
    d = rig.deltas_mm[INDEX["mouthSmileLeft"]]
    lm = rig.landmark_vertices
    assert d[lm[54], 1] < -3.0 and d[lm[54], 0] > 1.0  # +x corner up and out
    assert np.linalg.norm(d[lm[48]]) < 0.2 * np.linalg.norm(d[lm[54]])


def test_shape_is_linear_in_the_weights(rig: FaceRig) -> None:
    rng = np.random.default_rng(3)
    a, b = rng.uniform(0, 1, 52), rng.uniform(0, 1, 52)
    n = rig.neutral_mm
    lhs = rig.shape(0.3 * a + 0.7 * b) - n
    rhs = 0.3 * (rig.shape(a) - n) + 0.7 * (rig.shape(b) - n)
    assert np.abs(lhs - rhs).max() < 1e-3
    with pytest.raises(ConfigError):
        rig.shape(np.zeros(51))


# ---- landmarks ------------------------------------------------------------------------------
def test_landmarks_follow_the_ibug_layout(rig: FaceRig) -> None:
    lm = rig.landmarks(rig.neutral_mm)
    x, y, z = lm.T
    assert np.argmin(z) == 30  # the nose tip is the most forward landmark
    assert np.all(x[36:42] < 0.0) and np.all(
        x[42:48] > 0.0
    )  # 36-41: image-left = subject's right eye
    assert x[36] < x[39] and x[42] < x[45]  # outer then inner corner / inner then outer
    assert np.all(y[[37, 38]] < y[[41, 40]]) and np.all(
        y[[43, 44]] < y[[47, 46]]
    )  # upper lids above lower
    assert np.all(x[17:22] < 0.0) and np.all(x[22:27] > 0.0) and np.all(np.diff(x[17:27]) > 0.0)
    assert y[17:27].max() < y[36:48].min()  # brows above the eyes
    assert np.all(np.diff(y[27:31]) > 0.0)  # the bridge runs down to the tip
    assert np.all(np.diff(x[31:36]) > 0.0)
    assert x[0] < -55.0 and x[16] > 55.0 and np.argmax(y[:17]) == 8 and abs(x[8]) < 1.0
    assert np.all(np.diff(x[:17]) > -0.5) and np.all(
        np.diff(y[:9]) > 0.0
    )  # down one side, up the other
    assert y[0] < y[36] + 10.0  # the outline starts near the eyes' height, as in iBUG
    assert x[48] < x[60] < 0.0 < x[64] < x[54]
    assert y[51] < y[62] <= y[66] < y[57]  # outer upper, inner upper, inner lower, outer lower
    assert y[33] < y[51]
    assert np.allclose(lm[:, 0], -lm[[*range(16, -1, -1), *range(26, 16, -1), 27, 28, 29, 30, 35, 34, 33, 32, 31, 45, 44, 43, 42, 47, 46, 39, 38, 37, 36, 41, 40, 54, 53, 52, 51, 50, 49, 48, 59, 58, 57, 56, 55, 64, 63, 62, 61, 60, 67, 66, 65], 0], atol=1e-6)  # fmt: skip


def test_inner_lip_landmarks_are_on_the_seam(rig: FaceRig) -> None:
    from fitting.rig import generic_mesh_build

    b = generic_mesh_build()
    ids = rig.landmark_vertices
    assert set(ids[[60, 61, 62, 63, 64]]) <= set(b.seam_upper.tolist())
    assert set(ids[[65, 66, 67]]) <= set(b.seam_lower.tolist())


# ---- paint ----------------------------------------------------------------------------------
def test_paint_at_neutral_puts_features_where_they_belong(rig: FaceRig) -> None:
    w = w_of()
    lm = rig.landmarks(rig.neutral_mm)
    for sx in (-1.0, 1.0):
        pts = surface_samples(rig, (sx * EYE_X_MM, EYE_Y_MM), 16.0)
        u, top, bot = eye_lid_curves(pts[:, 0], sx * EYE_X_MM)
        inside = (np.abs(u) < 0.95) & (pts[:, 1] > top + 0.3) & (pts[:, 1] < bot - 0.3)
        lab = rig.paint(pts, w)
        assert set(lab[inside].tolist()) <= {Region.SCLERA, Region.IRIS, Region.PUPIL}
        assert {Region.SCLERA, Region.IRIS, Region.PUPIL} <= set(lab[inside].tolist())
        r = np.hypot(pts[:, 0] - sx * EYE_X_MM, pts[:, 1] - EYE_Y_MM)
        assert np.all(lab[inside & (r < 1.5)] == Region.PUPIL)
        assert np.all(lab[inside & (np.abs(pts[:, 0] - sx * EYE_X_MM) > 9.0)] == Region.SCLERA)
        outside = (pts[:, 1] < top - 3.0) | (pts[:, 1] > bot + 1.0) | (np.abs(u) > 1.1)
        assert not np.isin(lab[outside], [Region.SCLERA, Region.IRIS, Region.PUPIL]).any()
    v = rig.neutral_mm
    ids = rig.landmark_vertices
    labels = rig.paint(v, w)
    assert np.all(labels[ids[[19, 20, 23, 24]]] == Region.BROW)
    upper_lip = 0.5 * (lm[51] + lm[62])
    lower_lip = 0.5 * (lm[57] + lm[66])
    near = lambda p: np.argmin(np.linalg.norm(v - p, axis=1))  # noqa: E731
    assert labels[near(upper_lip)] == Region.LIPS and labels[near(lower_lip)] == Region.LIPS
    for p in (
        lm[30],
        lm[8],
        lm[0],
        lm[16],
        (lm[19] + lm[24]) / 2 - np.array([0.0, 25.0, 0.0]),
        lm[2] * 0.6 + lm[31] * 0.4,
    ):
        assert labels[near(p)] == Region.SKIN
    back = v[:, 2] > 0.0
    assert np.all(labels[back] == Region.SKIN)
    assert Region.NOSTRIL in set(labels.tolist())


def test_blink_hides_that_eye_only(rig: FaceRig) -> None:
    eye_regions = [Region.SCLERA, Region.IRIS, Region.PUPIL]
    left = surface_samples(rig, (EYE_X_MM, EYE_Y_MM), 16.0)
    right = surface_samples(rig, (-EYE_X_MM, EYE_Y_MM), 16.0)
    w = w_of(eyeBlinkLeft=1.0)
    assert not np.isin(rig.paint(left, w), eye_regions).any()
    assert np.isin(rig.paint(right, w), eye_regions).sum() > 100
    half = w_of(eyeBlinkLeft=0.5)
    n_open = np.isin(rig.paint(left, w_of()), eye_regions).sum()
    n_half = np.isin(rig.paint(left, half), eye_regions).sum()
    n_squint = np.isin(rig.paint(left, w_of(eyeSquintLeft=1.0)), eye_regions).sum()
    assert n_half < 0.75 * n_open and n_squint < 0.9 * n_open


def test_gaze_moves_the_iris(rig: FaceRig) -> None:
    pts = surface_samples(rig, (EYE_X_MM, EYE_Y_MM), 16.0)

    def iris_centre(w: np.ndarray) -> np.ndarray:
        lab = rig.paint(pts, w)
        return pts[lab == Region.PUPIL, :2].mean(axis=0)  # the pupil is never cut by a lid

    c0 = iris_centre(w_of())
    assert abs(c0[0] - EYE_X_MM) < 1.0
    assert iris_centre(w_of(eyeLookOutLeft=1.0))[0] - c0[0] > 3.0  # left eye out = +x
    assert iris_centre(w_of(eyeLookInLeft=1.0))[0] - c0[0] < -3.0
    assert iris_centre(w_of(eyeLookUpLeft=0.5))[1] - c0[1] < -1.5
    assert iris_centre(w_of(eyeLookDownLeft=0.5))[1] - c0[1] > 1.5


def test_open_mouth_paints_teeth_and_interior(rig: FaceRig) -> None:
    from fitting.rig import generic_mesh_build

    b = generic_mesh_build()
    lab = rig.paint(rig.neutral_mm[b.is_pocket], w_of(jawOpen=1.0))
    got = set(lab.tolist())
    assert {Region.TEETH, Region.TONGUE, Region.MOUTH_INTERIOR, Region.LIPS} <= got
    assert Region.SKIN not in got


def test_paint_rejects_bad_input(rig: FaceRig) -> None:
    with pytest.raises(ConfigError):
        rig.paint(np.zeros((4, 2)), w_of())
    with pytest.raises(ConfigError):
        rig.paint(np.zeros((4, 3)), np.zeros(3))


# ---- files ----------------------------------------------------------------------------------
def test_save_load_round_trip(rig: FaceRig, tmp_path) -> None:
    path = tmp_path / "generic.npz"
    rig.save(path)
    back = FaceRig.load(path)
    for name in ("neutral_mm", "faces", "deltas_mm", "landmark_vertices", "seam_mm", "nostril_mm"):
        assert np.array_equal(getattr(back, name), getattr(rig, name)), name
    assert back.name == rig.name and back.provenance_dict == rig.provenance_dict
    pts = rig.neutral_mm[::7]
    w = w_of(jawOpen=0.4, eyeLookUpLeft=0.5)
    assert np.array_equal(back.paint(pts, w), rig.paint(pts, w))
    with np.load(path, allow_pickle=False) as f:  # plain arrays, no pickled objects
        assert all(f[k].dtype != object for k in f.files)


def test_load_rejects_other_files(tmp_path) -> None:
    path = tmp_path / "x.npz"
    np.savez(path, a=np.zeros(3))
    with pytest.raises(ConfigError):
        FaceRig.load(path)
