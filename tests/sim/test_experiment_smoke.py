"""``avrig experiment paper --quick`` end to end: a tiny corpus recorded from the sim, the
dataset, three systems trained, evaluated on the held-out subject and reported; a second
call reuses everything and reports the same figures. The figures of a few training steps
mean nothing: this checks the pipeline and the report's consistency, not the paper."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import pytest

from avrig.cli import main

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
    acc = rep["acceptance"]
    assert (
        acc["audio_only_energy_ratio_no_dropout"] == systems["av"]["jaw_audio_only"]["energy_ratio"]
    )
    md = (out / "report.md").read_text()
    assert "| av-drop0.4 |" in md and "sim-truth" in md
    img = cv2.imread(str(out / "report.png"))
    assert img is not None and img.shape[0] > 200 and img.shape[1] > 500

    take = out / "takes" / "sim00" / "clean.mcap"
    mtime = take.stat().st_mtime_ns
    assert main(argv) == 0  # resumes: nothing is recorded or trained again
    assert take.stat().st_mtime_ns == mtime
    again = json.loads((out / "report.json").read_text())
    assert again["systems"] == systems
