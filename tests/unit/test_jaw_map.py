"""The jaw map (personalization step 5): monotone, the identity on the diagonal, stored with
the rig, applied to labels, and a clear error on holds that cannot make one."""

from __future__ import annotations

import numpy as np
import pytest

from fitting.arkit import INDEX
from fitting.jaw_map import JawMapError, apply_jaw_map, fit_jaw_map, map_jaw
from fitting.rig import FaceRig, generic_rig

JAW, CLOSE = INDEX["jawOpen"], INDEX["mouthClose"]


def test_points_on_the_diagonal_make_the_identity() -> None:
    knots = fit_jaw_map([0.0, 0.3, 0.9], [0.0, 0.3, 0.9])
    j = np.linspace(0, 1, 101)
    np.testing.assert_allclose(map_jaw(knots, j), j, atol=1e-12)


def test_the_map_goes_through_the_holds_and_is_monotone() -> None:
    # a hinged jaw read by a linear rig: small openings read high, the rest a little open
    rig_jaw = [0.06, 0.45, 0.9]
    knots = fit_jaw_map(rig_jaw, [0.0, 0.3, 0.9])
    np.testing.assert_allclose(map_jaw(knots, rig_jaw), [0.0, 0.3, 0.9], atol=1e-12)
    j = np.linspace(0, 1, 1001)
    m = map_jaw(knots, j)
    assert (np.diff(m) >= 0).all() and m.min() >= 0 and m.max() <= 1
    assert m[0] == 0.0  # below the rest's reading: closed, not negative
    # between the knots it is linear: the small hold's reading halves the way to it
    assert map_jaw(knots, 0.255) == pytest.approx(0.15)
    # past the wide hold the last segment goes on (slope 0.6 / 0.45), clipped at 1
    assert map_jaw(knots, 0.96) == pytest.approx(0.9 + 0.06 * 0.6 / 0.45)


def test_holds_at_one_opening_are_pooled() -> None:
    knots = fit_jaw_map([0.0, 0.02, 0.8, 0.9], [0.0, 0.0, 0.9, 0.9])
    np.testing.assert_allclose(knots, [[0.01, 0.0], [0.85, 0.9]])


@pytest.mark.parametrize(
    ("rig_jaw", "prompted", "says"),
    [
        ([0.0, 0.7, 0.6], [0.0, 0.3, 0.9], "not be monotone"),  # small reads above wide
        ([0.0, 0.5, 0.51], [0.0, 0.3, 0.9], "not be monotone"),  # too close: a cliff
        ([0.1, 0.1], [0.9, 0.9], "at least 2"),
        ([0.0, float("nan")], [0.0, 0.9], "not finite"),
        ([0.0, 1.3], [0.0, 0.9], "[0, 1]"),
        ([0.0, 0.5], [0.0, 0.3, 0.9], "prompts"),
    ],
)
def test_bad_holds_are_a_clear_error(rig_jaw, prompted, says) -> None:
    with pytest.raises(JawMapError) as e:
        fit_jaw_map(rig_jaw, prompted)
    assert says in str(e.value) and e.value.hint


def test_labels_keep_their_seal_and_other_shapes() -> None:
    knots = fit_jaw_map([0.05, 0.45, 0.9], [0.0, 0.3, 0.9])
    w = np.zeros((3, 52), np.float32)
    w[0, [JAW, CLOSE]] = 0.45  # sealed lips at the small hold's opening
    w[1, JAW], w[1, CLOSE] = 0.9, 0.0  # wide open
    w[2, INDEX["mouthSmileLeft"]] = 0.7  # no jaw: nothing moves
    out = apply_jaw_map(knots, w)
    assert out[0, JAW] == pytest.approx(0.3) and out[0, CLOSE] == pytest.approx(0.3)
    assert out[1, JAW] == pytest.approx(0.9) and out[1, CLOSE] == 0.0
    np.testing.assert_array_equal(out[2], w[2])
    np.testing.assert_array_equal(np.delete(out, [JAW, CLOSE], axis=1),
                                  np.delete(w, [JAW, CLOSE], axis=1))  # fmt: skip
    # no knots (the generic rig, an old rig): the labels as fitted
    np.testing.assert_array_equal(apply_jaw_map(np.zeros((0, 2)), w), w)


def test_the_map_is_saved_with_the_rig_and_old_rig_files_still_load(tmp_path) -> None:
    gen = generic_rig()
    knots = fit_jaw_map([0.05, 0.45, 0.9], [0.0, 0.3, 0.9])
    rig = FaceRig(neutral_mm=gen.neutral_mm, faces=gen.faces, deltas_mm=gen.deltas_mm,
                  landmark_vertices=gen.landmark_vertices, name="s", jaw_map=knots)  # fmt: skip
    rig.save(tmp_path / "rig.npz")
    np.testing.assert_array_equal(FaceRig.load(tmp_path / "rig.npz").jaw_map, knots)
    # a rig file written before the map: no jaw_map array, loads as the identity
    with np.load(tmp_path / "rig.npz") as f:
        old = {k: f[k] for k in f.files if k != "jaw_map"}
    np.savez_compressed(tmp_path / "old.npz", **old)
    assert FaceRig.load(tmp_path / "old.npz").jaw_map.shape == (0, 2)
    assert gen.jaw_map.shape == (0, 2)
    with pytest.raises(JawMapError):
        FaceRig(neutral_mm=gen.neutral_mm, faces=gen.faces, deltas_mm=gen.deltas_mm,
                landmark_vertices=gen.landmark_vertices, jaw_map=knots[::-1])  # fmt: skip


def test_the_labeller_maps_labelled_frames_and_leaves_flagged_ones() -> None:
    from fitting.labeller import LabelState

    knots = fit_jaw_map([0.1, 0.5, 0.9], [0.0, 0.3, 0.9])
    st = LabelState.empty(3)
    st.weights[:, JAW] = 0.5
    st.done[:] = True
    st.sources[:] = ["depth+gaze (d0)", "interp(d0,d1)+gaze", "none"]
    st.map_jaw(knots)
    np.testing.assert_allclose(st.weights[:, JAW], [0.3, 0.3, 0.5], atol=1e-6)
