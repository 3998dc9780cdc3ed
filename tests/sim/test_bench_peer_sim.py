"""bench/bench_peer.py end to end on one short held-out sim take: it records the take, runs
avrig's live path and MediaPipe on it, and its report's scores are those of the outputs it
saved. Skips without MediaPipe's model (../shared)."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from inference.peer_metrics import TakeTruth, score_take

pytestmark = [pytest.mark.sim, pytest.mark.shared]

ROOT = Path(__file__).resolve().parents[2]


def _bench():
    spec = importlib.util.spec_from_file_location("bench_peer", ROOT / "bench" / "bench_peer.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["bench_peer"] = mod  # its dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def test_bench_records_scores_and_reports_what_it_saved(
    model: Path, face_landmarker_model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "peer"
    argv = ["--out", str(out), "--model", str(model), "--subject-seeds", "4",
            "--conditions", "clean", "--seconds", "3",
            "--mediapipe-model", str(face_landmarker_model)]  # fmt: skip
    assert _bench().main(argv) == 0
    text = capsys.readouterr().out
    assert "peer04/clean" in text and "verdicts, clean:" in text
    assert "- jaw_r:" in text and "- cpu_ms:" in text

    take = out / "takes" / "peer04" / "clean.mcap"
    assert take.is_file() and take.with_name("clean.truth.npz").is_file()
    report = json.loads((out / "peer.json").read_text())
    row = report["takes"]["peer04/clean"]
    with np.load(out / "preds" / "peer04_clean.npz") as z:
        truth = TakeTruth(z["truth"], z["closure"])
        for name in ("avrig", "mediapipe"):
            got = score_take(z[name], truth.subset(z[f"{name}_rows"]))
            assert got.frames == row[name]["frames"] >= 80  # 3 s at 30 fps, nearly all sent
            for metric in ("jaw_r", "jaw_mae", "speech_r", "closure_score"):
                assert got.as_dict()[metric] == pytest.approx(row[name][metric], nan_ok=True)
        assert z["closure"].any(), "a 3 s sentence has /p b m/ closures"
    # MediaPipe sees the clean sim face; the still floor closes every frame: score exactly 0
    assert row["mediapipe"]["jaw_r"] > 0.5
    assert row["zeros"]["closure_score"] == 0.0 and row["zeros"]["jaw_r"] == 0.0
    # CPU counted per frame over the process, both systems (decode included), a few ms or more
    assert row["avrig"]["cpu_ms"] > 0.5 and row["mediapipe"]["cpu_ms"] > 0.5
    img = cv2.imread(str(out / "peer.png"))
    assert img is not None and img.shape[0] > 200 and img.std() > 10

    # a second run reuses the recorded take (cached under --out)
    mtime = take.stat().st_mtime_ns
    assert _bench().main(argv) == 0
    assert take.stat().st_mtime_ns == mtime
