"""Synthetic subjects: seeded, realistic, and different from the generic rig where it counts."""

from __future__ import annotations

import numpy as np
import pytest

from capture.errors import ConfigError
from fitting.arkit import INDEX, N_BLENDSHAPES
from fitting.rig import FaceRig, Region, generic_rig
from sim.subject import SubjectConfig, make_subject, subject_palette


def w_of(**kw: float) -> np.ndarray:
    w = np.zeros(N_BLENDSHAPES)
    for k, v in kw.items():
        w[INDEX[k]] = v
    return w


def luminance(bgr: tuple[int, int, int]) -> float:
    b, g, r = bgr
    return 0.0722 * b + 0.7152 * g + 0.2126 * r


@pytest.fixture(scope="module")
def subjects() -> dict[int, object]:
    return {s: make_subject(s) for s in (1, 2, 3)}


def rel_diff(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def test_same_seed_gives_the_same_subject(subjects) -> None:
    again = make_subject(1)
    s = subjects[1]
    assert np.array_equal(again.rig.neutral_mm, s.rig.neutral_mm)
    assert np.array_equal(again.rig.deltas_mm, s.rig.deltas_mm)
    assert again.palette == s.palette and again.name == s.name and again.seed == 1


def test_subjects_differ_from_each_other_and_from_the_generic_rig(subjects) -> None:
    gen = generic_rig()
    for s in subjects.values():
        moved = np.linalg.norm(s.rig.neutral_mm - gen.neutral_mm, axis=1)
        assert moved.max() > 2.0  # a different face
        assert moved.max() < 15.0  # but still a face of the same kind
        total = rel_diff(s.rig.deltas_mm.astype(np.float64), gen.deltas_mm.astype(np.float64))
        assert 0.10 <= total <= 0.25, total
        per_shape = [rel_diff(s.rig.deltas_mm[i], gen.deltas_mm[i]) for i in range(N_BLENDSHAPES)]
        assert min(per_shape) > 0.05 and max(per_shape) < 0.40
    a, b = subjects[1].rig, subjects[2].rig
    assert np.abs(a.neutral_mm - b.neutral_mm).max() > 2.0
    assert rel_diff(a.deltas_mm, b.deltas_mm) > 0.10


def test_deltas_are_asymmetric(subjects) -> None:
    rig = subjects[2].rig
    left = np.linalg.norm(rig.deltas_mm[INDEX["mouthSmileLeft"]], axis=1).max()
    right = np.linalg.norm(rig.deltas_mm[INDEX["mouthSmileRight"]], axis=1).max()
    ratios = []
    for name in ("mouthSmile", "eyeBlink", "browOuterUp", "mouthFrown", "cheekSquint"):
        ln = np.linalg.norm(rig.deltas_mm[INDEX[name + "Left"]])
        rn = np.linalg.norm(rig.deltas_mm[INDEX[name + "Right"]])
        ratios.append(abs(ln / rn - 1.0))
    assert left > 0 and right > 0
    assert max(ratios) > 0.03  # the twins are no longer equal


def test_identity_stays_in_realistic_ranges() -> None:
    for seed in range(6):
        rig = make_subject(seed).rig
        lm = rig.landmarks(rig.neutral_mm)
        ipd = lm[42:48, 0].mean() - lm[36:42, 0].mean()
        assert 56.0 < ipd < 70.0
        assert 15.0 < lm[33, 2] - lm[30, 2] < 32.0  # nose protrusion
        v = rig.neutral_mm
        assert 205.0 < lm[8, 1] - v[:, 1].min() < 255.0  # menton to crown
        assert 130.0 < np.ptp(v[np.abs(v[:, 1] + 40.0) < 10.0, 0]) < 175.0


def test_the_subjects_lips_still_meet_at_jaw_open_equals_mouth_close(subjects) -> None:
    for s in subjects.values():
        lm = s.rig.landmarks(s.rig.shape(w_of(jawOpen=1.0, mouthClose=1.0)))
        assert np.linalg.norm(lm[[61, 62, 63]] - lm[[67, 66, 65]], axis=1).max() < 1.5
        lm_open = s.rig.landmarks(s.rig.shape(w_of(jawOpen=1.0)))
        assert np.linalg.norm(lm_open[62] - lm_open[66]) > 10.0


def test_paint_follows_the_subjects_face(subjects) -> None:
    """The same surface point paints the same on the subject as on the generic rig."""
    gen = generic_rig()
    w = w_of(eyeLookUpLeft=0.3, jawOpen=0.5)
    ref = gen.paint(gen.neutral_mm, w)
    for s in subjects.values():
        got = s.rig.paint(s.rig.neutral_mm, w)
        assert np.mean(got == ref) > 0.999
        # ...while painting the subject's points as if they were generic ones would not.
        wrong = gen.paint(s.rig.neutral_mm, w)
        features = ref != Region.SKIN
        assert np.mean(wrong[features] == ref[features]) < np.mean(got[features] == ref[features])


def test_palette_spans_light_to_dark_skin_and_keeps_features_visible() -> None:
    palettes = [subject_palette(seed) for seed in range(200)]
    assert make_subject(4).palette == palettes[4]
    skins = [luminance(p[Region.SKIN]) for p in palettes]
    assert min(skins) < 60.0 and max(skins) > 200.0
    assert np.ptp(np.percentile(skins, [25, 75])) > 40.0  # the middle of the range too
    for p in palettes:
        assert set(p) == set(Region)
        skin, lips = p[Region.SKIN], p[Region.LIPS]
        assert luminance(lips) < luminance(skin)
        assert lips[2] / (sum(lips) + 1e-9) > skin[2] / (sum(skin) + 1e-9)  # redder (BGR)
        assert min(p[Region.SCLERA]) > 190
        assert luminance(p[Region.BROW]) < luminance(skin)
        assert luminance(p[Region.PUPIL]) < 30.0
        assert all(0 <= c <= 255 for col in p.values() for c in col)


def test_subject_rig_round_trips_through_a_file(subjects, tmp_path) -> None:
    rig = subjects[3].rig
    rig.save(tmp_path / "s3.npz")
    back = FaceRig.load(tmp_path / "s3.npz")
    assert np.array_equal(back.neutral_mm, rig.neutral_mm) and np.array_equal(
        back.deltas_mm, rig.deltas_mm
    )
    assert back.provenance_dict["seed"] == 3
    pts = rig.neutral_mm[::5]
    assert np.array_equal(back.paint(pts, w_of()), rig.paint(pts, w_of()))


def test_config_is_checked() -> None:
    with pytest.raises(ConfigError):
        SubjectConfig(seed=1, nose_size=-0.1)
    with pytest.raises(ConfigError):
        SubjectConfig(seed=1, delta_scale=(0.3, 0.1))
    with pytest.raises(ConfigError):
        make_subject(2, SubjectConfig(seed=1))
