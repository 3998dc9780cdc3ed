"""The simulator's sentences: an original, Harvard-like corpus rich in /p b m f v/.

The sentences live in ``corpus.txt`` beside this module (package data), one a line, so a
linguist can edit them without touching code. They are weighted towards bilabials and
labiodentals because those are the visemes a talking-face model most visibly gets wrong
(lips that fail to close on /p/ or to tuck on /f/), and the sim's truth tests check them.

Splits are deterministic for a seed: a subject's training and test sentences never depend
on the order files were read or on Python's hash seed.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

import numpy as np

from capture.errors import ConfigError


@lru_cache(maxsize=1)
def sentences() -> tuple[str, ...]:
    """All corpus sentences, in file order (read once, on first use)."""
    text = resources.files("sim").joinpath("corpus.txt").read_text(encoding="utf-8")
    lines = (line.strip() for line in text.splitlines())
    return tuple(line for line in lines if line and not line.startswith("#"))


@dataclass(frozen=True)
class CorpusSplit:
    """Disjoint sentence sets for training, validation and test."""

    train: tuple[str, ...]
    val: tuple[str, ...]
    test: tuple[str, ...]


def split(seed: int, val_fraction: float = 0.1, test_fraction: float = 0.1) -> CorpusSplit:
    """Shuffle the corpus with ``seed`` and cut it into train / val / test.

    Each part of a non-zero fraction gets at least one sentence.

    Raises:
        ConfigError: a fraction is outside [0, 1) or the two leave nothing to train on.
    """
    for name, value in (("val_fraction", val_fraction), ("test_fraction", test_fraction)):
        if not 0.0 <= value < 1.0:
            raise ConfigError(f"{name}={value} is outside [0, 1).", hint="Use e.g. 0.1.")
    all_sentences = sentences()
    n = len(all_sentences)
    n_val = max(1, round(n * val_fraction)) if val_fraction > 0 else 0
    n_test = max(1, round(n * test_fraction)) if test_fraction > 0 else 0
    if n_val + n_test >= n:
        raise ConfigError(
            f"val_fraction + test_fraction leave no training sentences (corpus has {n}).",
            hint="Keep the two fractions below 0.5 together.",
        )
    order = np.random.default_rng(seed).permutation(n)
    picked = [all_sentences[i] for i in order]
    return CorpusSplit(
        train=tuple(picked[n_val + n_test :]),
        val=tuple(picked[:n_val]),
        test=tuple(picked[n_val : n_val + n_test]),
    )


def draw(seed: int, k: int, pool: tuple[str, ...] | None = None) -> tuple[str, ...]:
    """``k`` distinct sentences from ``pool`` (default: the whole corpus), seeded.

    Raises:
        ConfigError: ``k`` is negative or larger than the pool.
    """
    pool = sentences() if pool is None else pool
    if not 0 <= k <= len(pool):
        raise ConfigError(
            f"cannot draw {k} distinct sentences from a pool of {len(pool)}.",
            hint="Ask for fewer, or loop the ones drawn (see sim.performance).",
        )
    order = np.random.default_rng(seed).permutation(len(pool))[:k]
    return tuple(pool[i] for i in order)
