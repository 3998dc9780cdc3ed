"""``ExperimentConfig``'s corpus identities and ``--scale``: what they size, and the one-line
errors for bad values."""

from __future__ import annotations

from pathlib import Path

import pytest

from avrig.cli import main
from capture.errors import ConfigError
from inference.experiment import ExperimentConfig


def test_scale_sizes_takes_and_steps_and_keeps_the_rest(tmp_path: Path) -> None:
    cfg = ExperimentConfig(tmp_path, subject_seeds=(9, 8, 7, 6, 5, 4), steps=150)
    big = cfg.scaled(4)
    assert (big.take_seconds, big.steps) == (60.0, 600)
    assert (big.n_train, big.batch_size, big.lr, big.subject_seeds) == (
        cfg.n_train, cfg.batch_size, cfg.lr, cfg.subject_seeds)  # fmt: skip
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
