"""``avrig demo --quick``: enrolls, records, labels with the real labeller, builds, trains,
replays; leaves its outputs; reuses them on a second run."""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path

import numpy as np
import pytest

from avrig.cli import main

pytestmark = pytest.mark.sim

STEPS = ("1/6 enroll", "2/6 record", "3/6 label", "4/6 dataset", "5/6 train", "6/6 live", "done")


def _labels_vs_truth(take: Path) -> tuple[float, float, float, set[str], int]:
    """(MAE over 52, jawOpen MAE, jawOpen correlation, label sources, frames) on trusted frames,
    computed here from the files, independently of the demo's own scoring."""
    from fitting.arkit import INDEX
    from fitting.labels import labels_path, read_labels

    lab = read_labels(labels_path(take))
    with np.load(take.with_name(take.stem + ".truth.npz")) as z:
        seq, bs = z["rgb_seq"], z["blendshapes"]
    row = {int(s): i for i, s in enumerate(seq)}
    ok = [i for i, s in enumerate(lab.rgb_seq) if lab.trusted[i] and int(s) in row]
    pred = lab.blendshapes[ok]
    true = bs[[row[int(lab.rgb_seq[i])] for i in ok]]
    j = INDEX["jawOpen"]
    corr = float(np.corrcoef(pred[:, j], true[:, j])[0, 1])
    return (float(np.abs(pred - true).mean()), float(np.abs(pred[:, j] - true[:, j]).mean()),
            corr, {lab.source[i] for i in ok}, len(ok))  # fmt: skip


def test_quick_demo_completes_and_leaves_its_outputs(tmp_path: Path, capsys) -> None:
    out = tmp_path / "demo"
    # (how long it takes is a benchmark's business, docs/benchmarks.md: not timed here)
    rc = main(["demo", "--quick", "--no-preview", "--no-progress", "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0
    for step in STEPS:
        assert f"[demo {step}]" in text
    assert "ground truth stands in" not in text and "sim-truth" not in text
    # The subject was enrolled: its personalised rig, built from its enrollment take.
    sdir = out / "takes" / "sim00"
    assert (sdir / "rig.npz").is_file() and (sdir / "enroll.mcap").is_file()
    assert "neutral fit RMS" in text
    # The training takes were labelled by the labeller (depth fits and interpolations
    # between them), and the dataset was built from those labels, not from the truth.
    takes = [sdir / "take0.mcap", sdir / "take1.mcap"]
    maes, jaws, counts = [], [], []
    for take in takes:
        mae, jaw, corr, sources, n = _labels_vs_truth(take)
        assert sources and all(s.startswith(("depth", "interp", "hold")) for s in sources)
        assert corr > 0.8  # the labels follow the true jaw
        maes.append(mae)
        jaws.append(jaw)
        counts.append(n)
    meta = json.loads((out / "dataset" / "dataset.json").read_text())
    assert meta["targets"] == "labels"
    assert sorted(t["take"] for t in meta["takes"]) == ["sim00/take0", "sim00/take1"]
    # The reported accuracy is the labels' own against the truth, pooled over the frames.
    m = re.search(r"trusted frames of 2 takes: MAE ([\d.]+) over the 52 blendshapes, "
                  r"jawOpen ([\d.]+)", text)  # fmt: skip
    assert m is not None
    assert float(m.group(1)) == pytest.approx(np.average(maes, weights=counts), abs=6e-4)
    assert float(m.group(2)) == pytest.approx(np.average(jaws, weights=counts), abs=6e-4)
    model = out / "model.onnx"
    assert model.is_file() and (out / "run" / "losses.png").is_file()
    with (out / "demo_live.csv").open() as f:
        rows = list(csv.reader(f))
    held = out / "takes" / "sim01" / "take0.mcap"
    assert held.is_file()
    # One CSV row per frame sent of the 3 s held-out take at 30 fps; a frame the live path
    # shed (stale or late under load, the real-time rule) is accounted, never lost silently.
    sent = re.search(r"(\d+)/(\d+) frames sent", text)
    dropped = re.search(r"dropped by avrig (\d+) \(shed stale (\d+), late (\d+), "
                        r"overtaken (\d+); router queue full (\d+)\)", text)  # fmt: skip
    assert sent is not None and dropped is not None
    n_sent, n_bundles = int(sent.group(1)), int(sent.group(2))
    d, stale, late, overtaken, full = (int(g) for g in dropped.groups())
    assert len(rows) - 1 == n_sent and 80 <= n_bundles <= 91
    assert full == 0 and d == stale + late + overtaken == n_bundles - n_sent
    assert str(out / "demo_live.csv") in text
    # A second run reuses the rig, the takes, the labels, the dataset and the model.
    assert main(["demo", "--quick", "--no-preview", "--no-progress", "--out", str(out)]) == 0
    again = capsys.readouterr().out
    assert "enrolled before" in again and "labelled before, kept" in again
    assert "trained before with these settings, reused" in again
    assert "labelled in" not in again and "neutral fit RMS" not in again
    assert "rendering..." not in again
