"""The label map (personalization step 6): learnt from hold readings against prompts, it
takes a rig's false readings out of new frames, leaves the jaw, the seal, gaze and blinks
alone, is saved with the rig, and refuses what cannot make one."""

from __future__ import annotations

import numpy as np
import pytest

from fitting.arkit import BLINK_SHAPES, GAZE_SHAPES, INDEX, N_BLENDSHAPES
from fitting.label_map import (
    OUTPUTS,
    LabelMapError,
    apply_label_map,
    check_label_map,
    fit_label_map,
    identity_map,
)
from fitting.rig import FaceRig, generic_rig

JAW, CLOSE = INDEX["jawOpen"], INDEX["mouthClose"]
FWD, SHRUG = INDEX["jawForward"], INDEX["mouthShrugLower"]
SMILE = INDEX["mouthSmileLeft"]


def _rig_reads(true: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """How a linear rig reads a face whose jaw is hinged (invented numbers): jawForward rises
    with the jaw, mouthShrugLower sits at 0.2 at rest, smiles read 20 % low, plus noise."""
    r = true.copy()
    r[:, FWD] += 0.35 * true[:, JAW]
    r[:, SHRUG] += 0.2
    r[:, SMILE] *= 0.8
    return np.clip(r + rng.normal(0, 0.01, r.shape), 0, 1)


def _holds(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Prompts of a small enrollment: neutral, jaw at two openings, smile, jaw forward, a
    shrug, five frames each; every shape but gaze and blinks known."""
    prompts = []
    for hold in ({}, {JAW: 0.9}, {JAW: 0.3}, {SMILE: 0.9}, {FWD: 0.8}, {SHRUG: 0.6}):
        w = np.zeros(N_BLENDSHAPES)
        for k, v in hold.items():
            w[k] = v
        prompts += [w] * 5
    p = np.array(prompts)
    known = np.ones_like(p, dtype=bool)
    known[:, list(GAZE_SHAPES) + list(BLINK_SHAPES)] = False
    return p, known


def test_a_map_from_the_holds_takes_the_rigs_false_readings_out_of_speech() -> None:
    rng = np.random.default_rng(0)
    p, known = _holds(rng)
    m = fit_label_map(_rig_reads(p, rng), p, known, ridge=1.0)
    # "speech": the jaw moving, now and then a smile, never a forward jaw or a shrug
    speech = np.zeros((200, N_BLENDSHAPES))
    speech[:, JAW] = rng.uniform(0, 0.5, 200)
    speech[::4, SMILE] = rng.uniform(0.2, 0.8, 50)
    read = _rig_reads(speech, rng)
    out = apply_label_map(m, read)
    raw_err, map_err = np.abs(read - speech).mean(axis=0), np.abs(out - speech).mean(axis=0)
    assert raw_err[FWD] > 0.05 and map_err[FWD] < 0.03, (raw_err[FWD], map_err[FWD])
    assert raw_err[SHRUG] > 0.15 and map_err[SHRUG] < 0.03, (raw_err[SHRUG], map_err[SHRUG])
    assert map_err[SMILE] < 0.8 * raw_err[SMILE]  # the gain (noise 0.01 on every frame)
    assert map_err.mean() < 0.5 * raw_err.mean()
    # the jaw and the seal are the jaw map's and the lips', gaze and blinks the image's
    for s in (JAW, CLOSE, *GAZE_SHAPES, *BLINK_SHAPES):
        np.testing.assert_array_equal(out[:, s], read[:, s].astype(np.float32))
    assert out.min() >= 0.0 and out.max() <= 1.0


def test_readings_that_match_their_prompts_make_the_identity() -> None:
    p, known = _holds(np.random.default_rng(1))
    m = fit_label_map(p, p, known, ridge=1.0)
    w = np.random.default_rng(2).uniform(0, 1, (20, N_BLENDSHAPES))
    np.testing.assert_allclose(apply_label_map(m, w), w, atol=0.02)
    # an empty map (the generic rig, an old rig): the labels as fitted
    np.testing.assert_array_equal(apply_label_map(np.zeros((0, 53)), w), w.astype(np.float32))


def test_a_shape_the_holds_barely_know_stays_as_read() -> None:
    rng = np.random.default_rng(3)
    p, known = _holds(rng)
    known[5:, SMILE] = False  # only 5 frames speak for the smile
    m = fit_label_map(_rig_reads(p, rng), p, known)
    np.testing.assert_array_equal(m[SMILE], identity_map()[SMILE])
    assert not np.array_equal(m[FWD], identity_map()[FWD])
    assert JAW not in OUTPUTS and CLOSE not in OUTPUTS


def test_bad_readings_are_refused_with_what_to_do() -> None:
    p, known = _holds(np.random.default_rng(4))
    with pytest.raises(LabelMapError, match="N x 52"):
        fit_label_map(p[:, :50], p, known)
    bad = p.copy()
    bad[3, 7] = np.nan
    with pytest.raises(LabelMapError, match="not finite"):
        fit_label_map(bad, p, known)
    with pytest.raises(LabelMapError, match="ridge"):
        fit_label_map(p, p, known, ridge=0.0)
    with pytest.raises(LabelMapError, match="52 x 53"):
        check_label_map(np.zeros((52, 52)))


def test_the_map_is_saved_with_the_rig_and_old_rig_files_still_load(tmp_path) -> None:
    gen = generic_rig()
    rng = np.random.default_rng(5)
    p, known = _holds(rng)
    m = fit_label_map(_rig_reads(p, rng), p, known)
    rig = FaceRig(neutral_mm=gen.neutral_mm, faces=gen.faces, deltas_mm=gen.deltas_mm,
                  landmark_vertices=gen.landmark_vertices, name="s", label_map=m)  # fmt: skip
    rig.save(tmp_path / "rig.npz")
    np.testing.assert_array_equal(FaceRig.load(tmp_path / "rig.npz").label_map, m)
    with np.load(tmp_path / "rig.npz") as f:
        old = {k: f[k] for k in f.files if k != "label_map"}
    np.savez_compressed(tmp_path / "old.npz", **old)
    assert FaceRig.load(tmp_path / "old.npz").label_map.shape == (0, 53)
    assert gen.label_map.shape == (0, 53)
    with pytest.raises(LabelMapError):
        FaceRig(neutral_mm=gen.neutral_mm, faces=gen.faces, deltas_mm=gen.deltas_mm,
                landmark_vertices=gen.landmark_vertices, label_map=m[:, :52])  # fmt: skip


def test_the_labeller_maps_labelled_frames_and_leaves_flagged_ones() -> None:
    from fitting.labeller import LabelState

    m = identity_map()
    m[SHRUG, N_BLENDSHAPES] = -0.2  # the rig reads 0.2 of shrug at rest
    st = LabelState.empty(3)
    st.weights[:, SHRUG] = 0.5
    st.done[:] = True
    st.sources[:] = ["depth+gaze (d0)", "interp(d0,d1)+gaze", "none"]
    st.map_labels(m)
    np.testing.assert_allclose(st.weights[:, SHRUG], [0.3, 0.3, 0.5], atol=1e-6)
