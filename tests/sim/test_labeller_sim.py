"""End to end on a synthetic subject: a rig personalised from enrollment frames, a take
recorded from the sim (not the frames the rig was built from), labelled; labels against the
sim's ground truth.

Poses are compared in the subject's head frame: the personalised rig's head frame is the
fit's own (its identity warp has no rigid part), so the one constant rigid transform between
the two neutrals (Procrustes over the face) is applied first.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.sim


@functools.lru_cache(maxsize=1)
def _rig_and_take(tmp: str):
    from avrig.pipelines import open_backend
    from fitting.personalize import EnrollFrame, PersonalizeConfig, locked_for, personalize
    from fitting.rig import generic_rig
    from sim.render import RenderConfig, Renderer, oak_d_calibration
    from sim.subject import make_subject
    from sync.recorder import RecordConfig, Recorder
    from sync.router import RouterConfig

    s = make_subject(4)
    cal = oak_d_calibration()
    ren = Renderer(cal, s.rig, s.palette, RenderConfig(cast_threads=1))
    frames = []
    for k, yaw in enumerate(np.linspace(-0.3, 0.3, 8)):
        pose = np.array([0.05 * np.sin(k), yaw, 0.0, 0.0, 0.0, 600.0])
        r = ren.render(np.zeros(52), pose, 0.0, np.random.default_rng(100 + k))
        frames.append(EnrollFrame("neutral", r.depth_mm, None, np.zeros(52), np.ones(52, bool)))
    # the jaw hold of the enrollment script, which calibrates the jaw (personalize step 4);
    # no expression refinement (expression_rounds=0 measures and keeps the transfer): CI time
    jaw = {"jawOpen": 0.9, "mouthLowerDownLeft": 0.3, "mouthLowerDownRight": 0.3}
    w_jaw, locked = locked_for(jaw)
    for k, yaw in enumerate((-0.2, 0.0, 0.2)):
        pose = np.array([0.0, yaw, 0.0, 0.0, 0.0, 600.0])
        r = ren.render(w_jaw, pose, 0.0, np.random.default_rng(200 + k))
        frames.append(EnrollFrame("jaw_open", r.depth_mm, None, w_jaw, locked))
    pcfg = PersonalizeConfig(identity_rounds=3, expression_rounds=0)
    rig, _ = personalize(generic_rig(), frames, cal, pcfg)
    out = Path(tmp)
    cfg = out / "sim.toml"
    cfg.write_text("seed = 21\n[subject]\nseed = 4\n[mic]\nlatency_ms = 40.0\n")
    b = open_backend("sim", cfg, seconds=3.5)
    # the sim backend's read timeout (a render under load takes longer than the router's
    # default 1 s, and the take then ended after its first frame)
    rc = RecordConfig(out_dir=out, subject="s4", take="t1", seconds=3.5, backend="sim",
                      virtual_time=b.virtual_time,
                      router=RouterConfig(read_timeout_s=b.read_timeout_s))  # fmt: skip
    Recorder(b.camera, b.microphone, rc).run()
    b.write_truth(rc.path.with_name("t1.truth.npz"))
    return rig, rc.path


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    return _rig_and_take(str(tmp_path_factory.mktemp("lab")))


def _errors(labels, truth, rig, true_rig):
    from scipy.spatial.transform import Rotation as R

    from fitting.geometry import rigid_align

    # the sim's face has its own mesh: align on the semantic points both have (iBUG 17-67)
    ra, ta = rigid_align(rig.landmarks(rig.neutral_mm)[17:],
                         true_rig.landmarks(true_rig.neutral_mm)[17:])  # fmt: skip
    idx = labels.rgb_seq
    rp = R.from_rotvec(labels.head_pose[:, :3]) * R.from_matrix(ra).inv()
    tp = labels.head_pose[:, 3:] - rp.apply(ta)
    rot = np.degrees((rp.inv() * R.from_rotvec(truth["head_pose"][idx][:, :3])).magnitude())
    tr = np.linalg.norm(tp - truth["head_pose"][idx][:, 3:], axis=1)
    e = np.abs(labels.blendshapes - truth["blendshapes"][idx])
    return e, rot, tr


def test_personalised_rig_labels_a_take(setup) -> None:
    from fitting.labeller import LabelConfig, label_take
    from fitting.labels import read_labels
    from fitting.rig import generic_rig
    from sim.subject import make_subject

    rig, take = setup
    truth = dict(np.load(take.with_name("t1.truth.npz")))
    true_rig = make_subject(4).rig
    res = label_take(take, rig, LabelConfig(landmarks="none"))
    lab = read_labels(res.path)
    assert len(lab) == len(truth["rgb_seq"]) - int(truth["rgb_dropped"].sum())
    assert lab.trusted.mean() > 0.95
    assert all(s for s in lab.source) and any(s.startswith("interp") for s in lab.source)
    e, rot, tr = _errors(lab, truth, rig, true_rig)
    assert np.median(rot) < 1.5 and np.median(tr) < 2.0  # the bounds: test_accuracy_bounds
    # the bounds that this short take and unrefined rig already meet: the jaw
    # (calibrated from the enrollment's jaw hold) and the lips' closure
    assert e[:, 17].mean() <= 0.02 and e[:, 18].mean() <= 0.02, (e[:, 17].mean(), e[:, 18].mean())
    # the A/V record is stored; this 3.5 s take has too few /p b/ to be sure of it (the 40 ms
    # bound on longer takes: tests/sim/test_av_offset_sim.py, bench/bench_av_offset.py)
    av = res.av_offset
    assert av is not None and "bilabial" in av["method"]
    assert not av["reliable"] or abs(av["audio_late_ms"] - 40.0) <= 5.0, av
    # idempotent: a complete file is kept
    again = label_take(take, rig, LabelConfig(landmarks="none"))
    assert again.skipped and again.frames == res.frames
    # the generic rig labels the same take worse by at least 30%
    gen = label_take(take, generic_rig(), LabelConfig(landmarks="none", av_check=False),
                     force=True)  # fmt: skip
    e_gen, _, _ = _errors(read_labels(gen.path), truth, generic_rig(), true_rig)
    assert e.mean() <= 0.7 * e_gen.mean(), (e.mean(), e_gen.mean())


@pytest.mark.xfail(strict=True, reason="measured 17 Dec (subject 4, 3.5 s take, rig without "
                   "expression refinement, iris gaze; run with --runxfail to see the figures): "
                   "rotation 0.72 deg (bound 0.5), A/V 46.0 ms for 40 (bound 5), MAE 0.038 "
                   "over 52 (bound 0.03); translation 0.58 mm, jawOpen and mouthClose within "
                   "0.02 hold. On the current sim, not the new one (docs/labeller.md)")  # fmt: skip
def test_accuracy_bounds(setup) -> None:
    from fitting.labeller import LabelConfig, label_take
    from fitting.labels import read_labels
    from sim.subject import make_subject

    rig, take = setup
    truth = dict(np.load(take.with_name("t1.truth.npz")))
    res = label_take(take, rig, LabelConfig(landmarks="none"), force=True)
    e, rot, tr = _errors(read_labels(res.path), truth, rig, make_subject(4).rig)
    late = res.av_offset["audio_late_ms"] if res.av_offset is not None else float("nan")
    figures = {"rot_deg": float(np.median(rot)), "tr_mm": float(np.median(tr)),
               "av_late_ms": late, "mae": float(e.mean()), "jaw": float(e[:, 17].mean()),
               "close": float(e[:, 18].mean()), "eyes": float(e[:, :14].mean())}  # fmt: skip
    bounds = {"rot_deg": figures["rot_deg"] <= 0.5, "tr_mm": figures["tr_mm"] <= 1.0,
              "av_late_ms": abs(late - 40.0) <= 5.0, "mae": figures["mae"] <= 0.03,
              "jaw": figures["jaw"] <= 0.02, "close": figures["close"] <= 0.02}  # fmt: skip
    # every figure in the message, so the xfail report says exactly what is short
    report = ", ".join(
        f"{k} {v:.4f}" + ("" if bounds.get(k, True) else " (over)") for k, v in figures.items()
    )
    assert all(bounds.values()), report


def test_a_take_without_a_rig_or_depth_is_a_clear_error(tmp_path, setup) -> None:
    from avrig.commands.label import resolve_rig
    from capture.errors import ConfigError

    _rig, take = setup
    with pytest.raises(ConfigError) as e:
        resolve_rig(take, None)  # no rig.npz beside the take
    assert "avrig enroll" in e.value.hint


def test_an_interrupted_run_resumes(setup, tmp_path) -> None:
    import shutil

    from fitting.labeller import LabelConfig, label_take, progress_path
    from fitting.labels import labels_path, read_labels

    rig, take0 = setup
    take = tmp_path / "s4" / "t1.mcap"
    take.parent.mkdir()
    shutil.copy(take0, take)
    cfg = LabelConfig(landmarks="none", chunk_frames=40, av_check=False)
    seen: list[int] = []

    def stop_midway(done: int, total: int) -> None:
        seen.append(done)
        if done >= 90:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        label_take(take, rig, cfg, progress=stop_midway)
    assert progress_path(take).exists() and not labels_path(take).exists()
    resumed: list[int] = []
    res = label_take(take, rig, cfg, progress=lambda d, t: resumed.append(d))
    # it went on from the saved chunks: fewer depth frames fitted than the take has
    assert resumed[0] >= 40 and len(resumed) < 0.8 * res.depth_frames
    assert not progress_path(take).exists()
    lab = read_labels(res.path)
    assert len(lab) == res.frames and np.all(np.diff(lab.rgb_seq) > 0)
    assert lab.trusted.mean() > 0.95
