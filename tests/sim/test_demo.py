"""``avrig demo --quick``: records, labels, builds, trains, replays; leaves its outputs; reuses
them on a second run."""

from __future__ import annotations

import csv
import time
from pathlib import Path

import pytest

from avrig.cli import main

pytestmark = pytest.mark.sim


def test_quick_demo_completes_and_leaves_its_outputs(tmp_path: Path, capsys) -> None:
    out = tmp_path / "demo"
    t0 = time.perf_counter()
    rc = main(["demo", "--quick", "--no-preview", "--no-progress", "--out", str(out)])
    elapsed = time.perf_counter() - t0
    text = capsys.readouterr().out
    assert rc == 0
    assert elapsed < 180
    for step in ("1/5 record", "2/5 label", "3/5 dataset", "4/5 train", "5/5 live", "done"):
        assert f"[demo {step}]" in text
    assert "ground truth" in text  # the labelling note is printed
    model = out / "model.onnx"
    assert model.is_file() and (out / "run" / "losses.png").is_file()
    with (out / "demo_live.csv").open() as f:
        rows = list(csv.reader(f))
    held = out / "takes" / "sim01" / "take0.mcap"
    assert held.is_file()
    # One CSV row per replayed frame: the 3 s held-out take at 30 fps, every frame sent.
    assert 80 <= len(rows) - 1 <= 91
    assert "frames sent" in text and "dropped by avrig 0" in text
    assert str(out / "demo_live.csv") in text
    # A second run reuses the takes, the dataset and the model.
    t1 = time.perf_counter()
    assert main(["demo", "--quick", "--no-preview", "--no-progress", "--out", str(out)]) == 0
    again = capsys.readouterr().out
    assert "trained before with these settings, reused" in again
    assert time.perf_counter() - t1 < 60
