"""`avrig record --label`: the finished take is labelled in the background."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from avrig.cli import main
from fitting.labels import labels_path, read_labels

pytestmark = pytest.mark.sim


def test_record_with_label_queues_the_take_and_the_labels_appear(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(
        ["record", "--backend", "sim", "--subject", "s1", "--take", "t1", "--seconds", "1.5",
         "--out", str(tmp_path), "--label", "--cache", str(tmp_path / "cache")]
    )  # fmt: skip
    assert code == 0
    out = capsys.readouterr().out
    take = tmp_path / "s1" / "t1.mcap"
    assert "labelling in the background" in out and "generic rig" in out
    labels = labels_path(take)
    deadline = time.monotonic() + 240
    while not labels.exists() and time.monotonic() < deadline:
        time.sleep(1.0)
    log = take.with_name("t1.label.log").read_text()
    assert labels.exists(), log
    got = read_labels(labels)
    assert len(got) >= 80  # 1.5 s at 60 fps, every frame labelled (some flagged)
