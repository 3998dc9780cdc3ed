"""``ExperimentConfig``'s corpus identities and ``--scale``: what they size, and the one-line
errors for bad values."""

from __future__ import annotations

from pathlib import Path

import pytest

from avrig.cli import main
from capture.errors import ConfigError
from inference.experiment import ExperimentConfig


def test_scale_sizes_takes_and_steps_and_keeps_the_rest(tmp_path: Path) -> None:
    cfg = ExperimentConfig(
        tmp_path, n_train=4, subject_seeds=(9, 8, 7, 6, 5, 4), steps=150, take_seconds=15
    )
    big = cfg.scaled(4)
    assert (big.take_seconds, big.steps) == (60.0, 600)
    assert (big.n_train, big.batch_size, big.lr, big.subject_seeds) == (
        cfg.n_train, cfg.batch_size, cfg.lr, cfg.subject_seeds)  # fmt: skip
    assert (big.lr_schedule, big.warmup_frac, big.grad_clip) == ("cosine", 0.05, 1.0)
    assert cfg.scaled(100).take_seconds == 600.0  # the take length's ceiling
    with pytest.raises(ConfigError, match="scale must be > 0"):
        cfg.scaled(0)


def test_subject_seeds_choose_the_identities_and_must_be_distinct(tmp_path: Path) -> None:
    cfg = ExperimentConfig(tmp_path, n_train=1, n_held_out=1, subject_seeds=[12, 3])
    assert [s.subject_seed for s in cfg.takes()] == [12, 12, 3, 3]
    with pytest.raises(ConfigError, match="distinct"):
        ExperimentConfig(tmp_path, n_train=1, n_held_out=1, subject_seeds=(3, 3))
    with pytest.raises(ConfigError, match="2 subjects but 1 seeds"):
        ExperimentConfig(tmp_path, n_train=1, n_held_out=1, subject_seeds=(3,))


def test_cli_refuses_bad_subject_seeds(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["experiment", "paper", "--out", str(tmp_path / "e"), "--subject-seeds", "7,x"]
    assert main(argv) == 2
    assert "--subject-seeds" in capsys.readouterr().err


def test_training_schedule_reaches_each_system_and_bad_values_are_refused(tmp_path: Path) -> None:
    from inference.experiment import AUDIO_DROP, SYSTEMS

    cfg = ExperimentConfig(tmp_path, steps=200, lr_schedule="constant", lr=3e-4)
    assert cfg.lr_schedule == "constant" and cfg.lr == 3e-4
    # only the audio-alone share changes between the dropout systems
    drops = {s.name: (s.audio_drop, s.video_drop) for s in SYSTEMS}
    assert drops["av"] == (0.0, 0.0)
    assert [drops[f"av-drop{p}"] for p in ("0.25", "0.4", "0.5")] == [
        (AUDIO_DROP, 0.25), (AUDIO_DROP, 0.4), (AUDIO_DROP, 0.5)]  # fmt: skip
    for bad in ({"lr": 0.0}, {"grad_clip": -1.0}, {"warmup_frac": 1.0}):
        with pytest.raises(ConfigError):
            ExperimentConfig(tmp_path, **bad)


def test_closure_weight_reaches_every_system_and_bad_values_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from inference.experiment import SYSTEMS, train_config

    assert ExperimentConfig(tmp_path).closure_weight == 0.0  # off unless asked (the probe)
    cfg = ExperimentConfig(tmp_path, closure_weight=2.5)
    for s in SYSTEMS:
        tc = train_config(cfg, s, tmp_path / "ds", ("sim07",))
        assert tc.closure_weight == 2.5 and tc.out_dir == tmp_path / "runs" / s.name
    with pytest.raises(ConfigError, match="closure_weight"):
        ExperimentConfig(tmp_path, closure_weight=-1.0)
    argv = ["experiment", "paper", "--out", str(tmp_path / "e"), "--closure-weight", "-1"]
    assert main(argv) == 2
    assert "closure_weight" in capsys.readouterr().err
