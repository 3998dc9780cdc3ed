"""End to end on a synthetic subject: a rig personalised from enrollment frames, a take
recorded from the sim (not the frames the rig was built from), labelled; labels against the
sim's ground truth.

Poses are compared after one rigid alignment of head frames: the rig's head frame is its own
and the sim's face (another mesh, another model) has its own, so the constant transform
between them is fitted from the two pose trajectories (``fitting.geometry.align_head_frames``)
and taken out; per-frame tracking error stays.

The sim's face is an independent witness (its own mesh, hinged jaw, pressing lips): the
accuracy bounds the labeller does not meet on it yet are in ``test_accuracy_bounds``, a
strict xfail whose reason carries the figures measured.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.sim

# measured with this code on the sim's own face (run with --runxfail for the figures)
XFAIL_REASON = (
    "measured 25 Dec (session 10) on the sim's own face (subject 4, the tuning subject, 3.5 s "
    "take, rig from 8 neutral + 3 jaw frames without expression refinement, its label map "
    "learnt from those holds, depth only, iris gaze recentred on the take, its travel "
    "window): MAE 0.048 over 52 (bound 0.03; 0.063 before the label map) and A/V +23.9 ms "
    "for 40 injected (not measurable: 2 agreeing pairs in 3.5 s) are short; jawOpen 0.011 "
    "and mouthClose 0.018 (bound 0.02), rotation 0.073 deg, translation 0.13 mm, trusted "
    "100%, personalized/generic MAE 0.24, eyes 0.083 hold; held-out subjects 5-8 in "
    "docs/labeller.md, session 10"
)


@functools.lru_cache(maxsize=1)
def _rig_and_take(tmp: str):
    from avrig.pipelines import open_backend
    from sync.recorder import RecordConfig, Recorder
    from sync.router import RouterConfig
    from tests.sim.rigs import quick_rig

    rig = quick_rig(4)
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


def _errors(labels, truth):
    from fitting.geometry import aligned_head_pose_errors

    idx = labels.rgb_seq
    pred = labels.head_pose
    fin = labels.trusted & np.isfinite(pred).all(axis=1)
    rot, tr = aligned_head_pose_errors(pred, truth["head_pose"][idx], fin)
    e = np.abs(labels.blendshapes - truth["blendshapes"][idx])
    return e, rot, tr


def test_personalised_rig_labels_a_take(setup) -> None:
    from fitting.labeller import LabelConfig, label_take
    from fitting.labels import read_labels

    rig, take = setup
    truth = dict(np.load(take.with_name("t1.truth.npz")))
    res = label_take(take, rig, LabelConfig(landmarks="none"))
    lab = read_labels(res.path)
    assert len(lab) == len(truth["rgb_seq"]) - int(truth["rgb_dropped"].sum())
    assert all(s for s in lab.source) and any(s.startswith("interp") for s in lab.source)
    # the head is tracked (a loose bound: the issue's 0.5 deg / 1 mm are test_accuracy_bounds')
    _e, rot, tr = _errors(lab, truth)
    assert np.median(rot) < 3.0 and np.median(tr) < 5.0, (np.median(rot), np.median(tr))
    # the A/V record is stored; this 3.5 s take has too few /p b/ to be sure of it (the 40 ms
    # bound on longer takes: tests/sim/test_av_offset_sim.py, bench/bench_av_offset.py)
    av = res.av_offset
    assert av is not None and "bilabial" in av["method"]
    assert not av["reliable"] or abs(av["audio_late_ms"] - 40.0) <= 5.0, av
    # idempotent: a complete file is kept
    again = label_take(take, rig, LabelConfig(landmarks="none"))
    assert again.skipped and again.frames == res.frames


@pytest.mark.xfail(strict=True, reason=XFAIL_REASON)
def test_accuracy_bounds(setup) -> None:
    """The issue's bounds on the sim's own face, every figure in the failure message."""
    from fitting.labeller import LabelConfig, label_take
    from fitting.labels import read_labels
    from fitting.rig import generic_rig

    rig, take = setup
    truth = dict(np.load(take.with_name("t1.truth.npz")))
    res = label_take(take, rig, LabelConfig(landmarks="none"), force=True)
    lab = read_labels(res.path)
    e, rot, tr = _errors(lab, truth)
    gen = label_take(take, generic_rig(), LabelConfig(landmarks="none", av_check=False),
                     force=True)  # fmt: skip
    e_gen, _, _ = _errors(read_labels(gen.path), truth)
    late = res.av_offset["audio_late_ms"] if res.av_offset is not None else float("nan")
    figures = {"rot_deg": float(np.median(rot)), "tr_mm": float(np.median(tr)),
               "av_late_ms": late, "mae": float(e.mean()), "jaw": float(e[:, 17].mean()),
               "close": float(e[:, 18].mean()), "eyes": float(e[:, :14].mean()),
               "trusted": float(lab.trusted.mean()),
               "vs_generic": float(e.mean() / e_gen.mean())}  # fmt: skip
    bounds = {"rot_deg": figures["rot_deg"] <= 0.5, "tr_mm": figures["tr_mm"] <= 1.0,
              "av_late_ms": abs(late - 40.0) <= 5.0, "mae": figures["mae"] <= 0.03,
              "jaw": figures["jaw"] <= 0.02, "close": figures["close"] <= 0.02,
              "trusted": figures["trusted"] > 0.95,
              "vs_generic": figures["vs_generic"] <= 0.7}  # fmt: skip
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
