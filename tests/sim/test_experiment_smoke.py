"""``avrig experiment paper --quick`` end to end: a tiny corpus recorded from the sim, the
dataset, three systems trained, evaluated on the held-out subject and reported; a second
call reuses everything and reports the same figures. The figures of a few training steps
mean nothing: this checks the pipeline, the report's structure, and that its measures are
the ones the files it wrote give (recomputed here with plain numpy from ``eval_frames.npz``
and each run's ``predictions.npz``, not with the code that wrote the report)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from avrig.cli import main
from fitting.arkit import INDEX, SPEECH_INDICES

pytestmark = pytest.mark.sim


def test_quick_experiment_reports_and_resumes(tmp_path: Path) -> None:
    out = tmp_path / "exp"
    argv = ["experiment", "paper", "--quick", "--out", str(out), "--no-progress"]
    assert main(argv) == 0
    rep = json.loads((out / "report.json").read_text())
    systems = rep["systems"]
    assert set(systems) == {"video-only", "av", "av-drop0.4"}
    held = json.loads((out / "dataset" / "dataset.json").read_text())["split"]["held_out"]
    assert held == ["sim01"]
    base = json.loads((out / "runs" / "video-only" / "eval.json").read_text())
    assert base["subjects"] == held and set(base["modes"]) == {"av"}
    n_utt = len(base["modes"]["av"]["utterances"])
    assert n_utt >= 2  # a clean and a challenging take of the held-out subject
    for name in ("av", "av-drop0.4"):
        ev = json.loads((out / "runs" / name / "eval.json").read_text())
        assert set(ev["modes"]) == {"av", "audio", "video"}
        vs = systems[name]["vs_video_only"]
        assert vs["all"]["n"] == n_utt
        assert vs["all"]["wins"] + vs["all"]["ties"] + vs["all"]["losses"] == n_utt
        assert {"clean", "challenging"} <= set(vs)
        ratio = systems[name]["jaw_audio_only"]["energy_ratio"]
        assert math.isfinite(ratio) and ratio >= 0
        # The report's figure is the evaluation's, not recomputed differently.
        assert ratio == ev["modes"]["audio"]["jaw"]["energy_ratio"]
    checks = rep["checks"]
    assert set(checks) == {
        "av_beats_video_only",
        "energy_ratio_rises_with_dropout",
        "causal_beats_video_only_and_trails",
        "closure_score",
    }
    for ch in checks.values():
        assert ch["passed"] in (True, False, None) and ch["claim"] and ch["detail"]
    assert checks["causal_beats_video_only_and_trails"]["passed"] is None  # none trained
    _check_recomputed_from_files(out, rep)
    md = (out / "report.md").read_text()
    assert "| av-drop0.4 |" in md and "sim-truth" in md and "four checks" in md
    for png in ("report.png", "curves.png"):
        img = cv2.imread(str(out / png))
        assert img is not None and img.shape[0] > 200 and img.shape[1] > 500
    for name in systems:
        curves = json.loads((out / "runs" / name / "curves.json").read_text())
        assert [r["step"] for r in curves["val"]] == [0, 1, 2, 3, 4]
        assert all(math.isfinite(r["loss"]) and r["loss"] > 0 for r in curves["val"])
        assert curves["train"] and curves["train"][-1]["step"] == 4

    take = out / "takes" / "sim00" / "clean.mcap"
    mtime = take.stat().st_mtime_ns
    assert main(argv) == 0  # resumes: nothing is recorded or trained again
    assert take.stat().st_mtime_ns == mtime
    again = json.loads((out / "report.json").read_text())
    assert json.dumps(again["systems"]) == json.dumps(systems)  # NaN != NaN in a dict


def _same(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or math.isclose(a, b, rel_tol=1e-5, abs_tol=1e-7)


def _check_recomputed_from_files(out: Path, rep: dict) -> None:
    """Wins/ties/losses, audio-only jaw energy ratios and balanced closure scores, from the
    saved truth and predictions, against report.json."""
    f = np.load(out / "eval_frames.npz")
    y, take, utt = f["blendshapes"].astype(np.float64), f["take"], f["utterance"]
    group, bilabial = f["group"], f["bilabial"]
    speech = list(SPEECH_INDICES)
    jaw, close = INDEX["jawOpen"], INDEX["mouthClose"]
    keys = sorted({(int(t), int(u)) for t, u in zip(take, utt, strict=True) if u >= 0})

    def lip_errors(p: np.ndarray) -> dict[tuple[int, int], float]:
        e = np.abs(p[:, speech] - y[:, speech]).mean(axis=1)
        return {k: float(e[(take == k[0]) & (utt == k[1])].mean()) for k in keys}

    def energy(p: np.ndarray) -> float:
        num = den = 0.0
        for t in np.unique(take):
            m = take == t
            num += float(((p[m, jaw] - p[m, jaw].mean()) ** 2).sum())
            den += float(((y[m, jaw] - y[m, jaw].mean()) ** 2).sum())
        return num / den

    def balanced(p: np.ndarray, g: str) -> float:
        m = group == g
        closed_y = (y[:, jaw] - y[:, close]) <= 0.02
        closed_p = (p[:, jaw] - p[:, close]) <= 0.02
        at = m & bilabial & closed_y
        open_ = m & (utt >= 0) & ~closed_y
        hit = (at & closed_p).sum() / at.sum() if at.sum() else math.nan
        false = (open_ & closed_p).sum() / open_.sum() if open_.sum() else math.nan
        return float(hit - false)

    preds = {}
    for name in rep["systems"]:
        z = np.load(out / "runs" / name / "predictions.npz")
        assert np.array_equal(z["rows"], f["rows"])  # row for row the saved frames
        preds[name] = {k: z[k].astype(np.float64) for k in z.files if k != "rows"}
    base = lip_errors(preds["video-only"]["av"])
    group_of = {k: str(group[(take == k[0]) & (utt == k[1])][0]) for k in keys}
    for name, row in rep["systems"].items():
        p = preds[name]
        assert _same(row["closure_balanced"]["challenging"], balanced(p["av"], "challenging"))
        if name == "video-only":
            continue
        assert _same(row["jaw_audio_only"]["energy_ratio"], energy(p["audio"]))
        errs = lip_errors(p["av"])
        tally: dict[str, list[int]] = {}
        for k in keys:
            d, tol = errs[k] - base[k], 0.05 * 0.5 * (errs[k] + base[k])
            i = 1 if abs(d) <= tol else (0 if d < 0 else 2)
            for g in ("all", group_of[k]):
                tally.setdefault(g, [0, 0, 0])[i] += 1
        for g, wtl in tally.items():
            t = row["vs_video_only"][g]
            assert [t["wins"], t["ties"], t["losses"]] == wtl, (name, g)
    # The checks follow from those figures.
    ratios = {n: rep["systems"][n]["jaw_audio_only"]["energy_ratio"] for n in ("av", "av-drop0.4")}
    energy_check = rep["checks"]["energy_ratio_rises_with_dropout"]
    assert energy_check["passed"] is None  # two of the four dropout points: not judged
    assert energy_check["figures"] == ratios
    best = max(rep["systems"][n]["closure_balanced"]["challenging"] for n in ("av", "av-drop0.4"))
    if math.isfinite(best):
        assert rep["checks"]["closure_score"]["passed"] == (best >= 0.8)
