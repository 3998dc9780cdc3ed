"""Synthetic subjects: the sim's own face (not the labeller's rig), seeded, realistic, and
articulated as faces move (a hinged jaw, lips that meet and never cross, cheeks that fill,
lids that follow the eye)."""

from __future__ import annotations

import numpy as np
import pytest

from capture.errors import ConfigError
from fitting.arkit import INDEX, N_BLENDSHAPES
from sim.config import SubjectSection
from sim.face import eyes
from sim.face.identity import monk_bgr
from sim.face.regions import Region
from sim.subject import make_subject, subject_palette


def w_of(**kw: float) -> np.ndarray:
    w = np.zeros(N_BLENDSHAPES)
    for k, v in kw.items():
        w[INDEX[k]] = v
    return w


def luminance(bgr) -> float:
    b, g, r = bgr
    return 0.0722 * b + 0.7152 * g + 0.2126 * r


@pytest.fixture(scope="module")
def subjects() -> dict:
    return {s: make_subject(s) for s in (1, 2, 3)}


def test_same_seed_gives_the_same_subject(subjects) -> None:
    again = make_subject(1)
    s = subjects[1]
    assert np.array_equal(again.face.neutral_mm, s.face.neutral_mm)
    assert np.array_equal(again.face.faces, s.face.faces)
    assert np.array_equal(again.face.vertex_albedo_bgr, s.face.vertex_albedo_bgr)
    w = w_of(jawOpen=0.4, mouthSmileLeft=0.6, eyeLookUpRight=0.5)
    assert np.array_equal(again.face.shape(w), s.face.shape(w))
    assert again.palette == s.palette and again.name == s.name == "sim-0001"
    a, b = (subjects[k].face for k in (1, 2))
    assert np.abs(a.landmarks(a.neutral_mm) - b.landmarks(b.neutral_mm)).max() > 2.0


def test_the_face_is_not_the_labellers_rig(subjects) -> None:
    from fitting.rig import generic_rig

    gen = generic_rig()
    for s in subjects.values():
        f = s.face
        assert f.neutral_mm.shape[0] != gen.neutral_mm.shape[0]
        assert f.faces.shape[0] != gen.faces.shape[0]
        # separate parts: eyeballs, lids, teeth, tongue and the mouth's cavity
        assert {"eyeball_left", "lid_upper_left", "teeth_lower", "tongue", "cavity"} <= set(
            f.mesh.part_slices
        )


def test_identity_stays_in_realistic_ranges() -> None:
    for seed in range(6):
        f = make_subject(seed).face
        lm = f.landmarks(f.neutral_mm)
        ipd = lm[42:48, 0].mean() - lm[36:42, 0].mean()
        assert 55.0 < ipd < 70.0
        assert 10.0 < lm[33, 2] - lm[30, 2] < 32.0  # nose protrusion
        skin = f.neutral_mm[f.mesh.part_slices["skin"]]
        assert 200.0 < lm[8, 1] - skin[:, 1].min() < 255.0  # menton to crown
        assert 130.0 < np.ptp(skin[np.abs(skin[:, 1] + 40.0) < 10.0, 0]) < 175.0
        # the iBUG layout: image-left eye (36-41) at -x, brows above eyes above the nose tip
        # above the mouth above the chin (y down)
        assert lm[36:42, 0].mean() < 0 < lm[42:48, 0].mean()
        assert (
            lm[17:27, 1].mean() < lm[36:48, 1].mean() < lm[30, 1] < lm[48:68, 1].mean() < lm[8, 1]
        )


def test_lips_meet_at_jaw_open_equals_mouth_close_and_part_when_the_jaw_opens(subjects) -> None:
    for s in subjects.values():
        f = s.face
        lm = f.landmarks(f.shape(w_of(jawOpen=0.8, mouthClose=0.8)))
        assert np.linalg.norm(lm[[61, 62, 63]] - lm[[67, 66, 65]], axis=1).max() < 1.5
        lm_open = f.landmarks(f.shape(w_of(jawOpen=1.0)))
        assert np.linalg.norm(lm_open[62] - lm_open[66]) > 15.0


def test_the_jaw_turns_about_its_hinge_and_slides_forward(subjects) -> None:
    f = subjects[2].face
    hinge = f.articulation._hinge
    chin = [f.landmarks(f.shape(w_of(jawOpen=a)))[8] for a in (0.0, 0.5, 1.0)]
    moved = np.linalg.norm(chin[2] - chin[0])
    # down and back: the menton is below the hinge and in front of it, so it swings on an arc
    assert moved > 20.0 and chin[2][1] > chin[0][1] + 5.0 and chin[2][2] > chin[0][2] + 5.0
    # a rotation keeps the chin's distance to the hinge axis (within the condyle's slide)
    r = [np.hypot(c[1] - hinge[1], c[2] - hinge[2]) for c in chin]
    assert abs(r[2] - r[0]) < 4.0
    # nonlinear: half the weight is not half the way
    assert np.linalg.norm(chin[1] - 0.5 * (chin[0] + chin[2])) > 0.5
    # the condyle slides: the lower teeth move forward against a pure rotation about the hinge
    sl = f.mesh.part_slices["teeth_lower"]
    rest, open_ = f.neutral_mm[sl], f.shape(w_of(jawOpen=1.0))[sl]
    th = np.radians(21.0)
    q = rest - hinge
    pure_z = np.sin(th) * q[:, 1] + np.cos(th) * q[:, 2] + hinge[2]
    assert np.mean(pure_z - open_[:, 2]) > 3.0


def test_lips_never_pass_through_each_other(subjects) -> None:
    rng = np.random.default_rng(4)
    names = ["jawOpen", "mouthClose", "mouthPressLeft", "mouthPressRight", "mouthRollLower",
             "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper", "mouthPucker",
             "mouthFunnel", "mouthSmileLeft", "mouthFrownRight", "cheekPuff"]  # fmt: skip
    for s in subjects.values():
        f = s.face
        up = f.mesh.part_slices["skin"].start + f.mesh.skin.seam_upper
        lo = f.mesh.part_slices["skin"].start + f.mesh.skin.seam_lower
        worst = np.inf
        for _ in range(40):
            w = np.zeros(N_BLENDSHAPES)
            for n in rng.choice(names, 4, replace=False):
                w[INDEX[n]] = rng.uniform(0.0, 1.0)
            if rng.random() < 0.5:
                w[INDEX["mouthClose"]] = w[INDEX["jawOpen"]] * rng.uniform(0.8, 1.2)
            v = f.shape(w)
            worst = min(worst, float((v[lo, 1] - v[up, 1]).min()))
        assert worst > -1e-6, f"the lower lip passed above the upper by {-worst:.3f} mm"


def test_pressed_lips_compress(subjects) -> None:
    f = subjects[1].face
    lm0 = f.landmarks(f.neutral_mm)
    lm = f.landmarks(f.shape(w_of(mouthPressLeft=1.0, mouthPressRight=1.0)))
    # the vermilion gets thinner (outer lip heights) and the lips still meet
    assert (lm[57, 1] - lm[51, 1]) < (lm0[57, 1] - lm0[51, 1]) - 1.0
    assert np.linalg.norm(lm[62] - lm[66]) < 0.5


def test_cheeks_puff_with_growing_volume(subjects) -> None:
    f = subjects[3].face
    skin = f.mesh.part_slices["skin"]
    tri = f.faces[(f.faces >= skin.start).all(axis=1) & (f.faces < skin.stop).all(axis=1)]

    def volume(v: np.ndarray) -> float:
        a, b, c = v[tri[:, 0]], v[tri[:, 1]], v[tri[:, 2]]
        return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)

    v0 = volume(f.neutral_mm)
    dv = [volume(f.shape(w_of(cheekPuff=c))) - v0 for c in (0.25, 0.5, 1.0)]
    assert dv[0] > 0 and dv[0] < dv[1] < dv[2]
    assert dv[2] > 10_000.0  # mm^3: more than 10 ml of air in the two cheeks
    bulge = np.linalg.norm(f.shape(w_of(cheekPuff=1.0)) - f.neutral_mm, axis=1).max()
    assert 6.0 < bulge < 14.0


def test_eyes_turn_and_the_lids_follow_and_close(subjects) -> None:
    f = subjects[2].face
    sl = f.mesh.part_slices["eyeball_left"]
    apex = sl.start + int(np.argmin(f.mesh.eyeball_local.vertices[:, 2]))
    rest = f.neutral_mm[apex]
    out = f.shape(w_of(eyeLookOutLeft=1.0))[apex]
    assert out[0] - rest[0] > 5.0  # looks to the subject's left, +x
    up = f.shape(w_of(eyeLookUpLeft=1.0))[apex]
    assert up[1] < rest[1] - 3.0
    s0 = eyes.lid_state(w_of(), True)
    s_up = eyes.lid_state(w_of(eyeLookUpLeft=1.0), True)
    assert s_up.upper > s0.upper + np.radians(10.0)  # the upper lid rides up with the eye
    closed = eyes.lid_state(w_of(eyeBlinkLeft=1.0), True)
    assert closed.upper < closed.lower  # the margins overlap: the eye is shut
    half = eyes.lid_state(w_of(eyeBlinkLeft=0.5), True)
    assert closed.upper < half.upper < s0.upper


def test_palette_spans_the_whole_monk_range_and_keeps_features_visible() -> None:
    palettes = [subject_palette(seed) for seed in range(200)]
    assert make_subject(4).palette == palettes[4]
    skins = [luminance(p[Region.SKIN]) for p in palettes]
    assert min(skins) < luminance(monk_bgr(9.5)) and max(skins) > luminance(monk_bgr(1.5))
    assert np.ptp(np.percentile(skins, [25, 75])) > 50.0  # the middle of the range too
    for p in palettes:
        skin, lips = p[Region.SKIN], p[Region.LIPS]
        assert luminance(lips) < luminance(skin)
        assert lips[2] / (sum(lips) + 1e-9) > skin[2] / (sum(skin) + 1e-9)  # redder (BGR)
        assert min(p[Region.SCLERA]) > 190
        assert luminance(p[Region.BROW]) < luminance(skin)
        assert luminance(p[Region.PUPIL]) < 30.0


def test_facial_hair_glasses_and_asymmetry_follow_the_config() -> None:
    idns = [make_subject(s).identity for s in range(40)]
    assert {"none", "stubble", "beard"} <= {i.facial_hair for i in idns}
    assert 0 < sum(i.glasses for i in idns) < 20
    plain = make_subject(5, SubjectSection(seed=5, facial_hair_p=0.0, glasses_p=0.0, asymmetry=0.0))
    assert plain.identity.facial_hair == "none" and not plain.identity.glasses
    assert "glasses" not in plain.face.mesh.part_slices

    def mirror_error(face) -> float:
        lm = face.landmarks(face.neutral_mm)
        pairs = [(36, 45), (39, 42), (48, 54), (31, 35), (17, 26), (0, 16)]
        return max(abs(lm[a, 0] + lm[b, 0]) + abs(lm[a, 1] - lm[b, 1]) for a, b in pairs)

    assert mirror_error(plain.face) < 0.3
    assert mirror_error(make_subject(5).face) > 0.3
    beard = next(s for s in range(40) if idns[s].facial_hair == "beard")
    f = make_subject(beard).face
    assert (f.vertex_regions == Region.BEARD).sum() > 200


def test_config_is_checked() -> None:
    with pytest.raises(ConfigError):
        SubjectSection(glasses_p=1.5)
    with pytest.raises(ConfigError):
        SubjectSection(monk_min=6.0, monk_max=3.0)
    with pytest.raises(ConfigError):
        make_subject(2, SubjectSection(seed=1))
    with pytest.raises(ConfigError):
        make_subject(1).face.shape(np.zeros(51))


def test_combinations_keep_their_meaning_with_the_jaw_open(subjects) -> None:
    """The correctives: a pucker or funnel on an open jaw still purses the lips forward and
    in; a smile on an open jaw still lifts and widens the corners (less lift, more width)."""
    f = subjects[2].face

    def lm(**kw: float) -> np.ndarray:
        return f.landmarks(f.shape(w_of(**kw)))

    def width(p: np.ndarray) -> float:
        return float(p[54, 0] - p[48, 0])

    jaw = lm(jawOpen=0.5)
    for shape in ("mouthPucker", "mouthFunnel"):
        both = lm(jawOpen=0.5, **{shape: 1.0})
        assert both[[51, 57], 2].mean() < jaw[[51, 57], 2].mean() - 5.0  # forward (-z)
        assert width(both) < 0.8 * width(jaw)
    smile = lm(jawOpen=0.5, mouthSmileLeft=1.0, mouthSmileRight=1.0)
    assert width(smile) > width(jaw) + 6.0
    assert smile[[48, 54], 1].mean() < jaw[[48, 54], 1].mean() - 2.0  # corners up (-y)
    lift_closed = (
        lm()[[48, 54], 1].mean() - lm(mouthSmileLeft=1.0, mouthSmileRight=1.0)[[48, 54], 1].mean()
    )
    assert jaw[[48, 54], 1].mean() - smile[[48, 54], 1].mean() < lift_closed
