"""The paper's experiment on a simulated corpus: record, build, train the systems, compare.

Abdelaziz, Theobald et al. (ICMI 2020) compare a video-only baseline with audiovisual models
trained with and without modality dropout, by subjective preference (their Figures 3 and 4:
51 % vs 18 % preference for the audiovisual model before dropout, better with it) and show
that without dropout the audio-only output barely moves the jaw (their Figure 2). Here the
objective counterparts, on held-out synthetic subjects whose ground truth is known:

1. **Corpus.** ``n_train + n_held_out`` simulated subjects (their own face, voice and
   sentences), each with one clean take and one challenging take (``video.condition`` noisy,
   dark, blur or occluded, in turn), ``take_seconds`` long, recorded with virtual pacing.
   Recording is injected (``record_take``): production code does not import ``sim/``; the
   CLI (``avrig experiment paper``) wires the simulator in. With ``ray`` set, each take is a
   Ray task (``fitting.cluster``) recorded into a temporary folder and moved into place when
   complete, so a task retried after a lost worker never leaves half a take.
2. **Dataset** (``inference.dataset``) with ``targets="truth"``: the targets are the sim's
   ground truth turned into a labels file (source "sim-truth"), so the experiment does not
   depend on the labeller's accuracy; the held-out subjects are named explicitly.
3. **Systems** (:data:`SYSTEMS`): video-only; audiovisual without dropout; audiovisual with
   modality dropout ``P`` = 0.25, 0.4, 0.5 (``av-dropP``): a fraction ``P`` of the clips
   train from the audio alone (the video dropped: the dropout that makes the audio count,
   whose effect the paper's Figure 2 shows on the audio-only output) and a fixed
   :data:`AUDIO_DROP` of them from the video alone (the audio dropped, so the video still
   learns the whole face); causal audiovisual with ``P`` 0.4 / 0.5. Between the dropout
   systems only ``P`` changes. Same steps, batch, learning-rate schedule and seed.
4. **Evaluation** (``inference.evaluate``) of each on the held-out subjects, and per held-out
   utterance the comparison of each audiovisual system against the video-only one on the lip
   error (wins, ties within ``tie_rel``, losses), clean and challenging video apart.
5. **Report** (``inference.experiment_report``): ``OUT/report.md``, ``report.json`` (the
   issue's four checks as measured yes / no), ``report.png`` and ``curves.png`` (OpenCV
   drawings: per system the training loss and a held-out validation loss, ``RUN/curves.json``,
   drawn while training through ``Trainer.run(on_step=)``; a curve, never a choice of
   setting). ``OUT/eval_frames.npz`` and ``RUN/predictions.npz`` keep what the measures
   were computed from.

Everything is resumable: recorded takes, the dataset and trained runs found in ``OUT`` are
reused (a run resumes from its newest checkpoint).
"""

from __future__ import annotations

import functools
import json
import os
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from capture.errors import ConfigError

CHALLENGING = ("noisy", "dark", "blur", "occluded")
VOICES = ("kal", "slt", "ked")


@dataclass(frozen=True)
class System:
    """One trained system of the experiment."""

    name: str
    video_only: bool = False
    audio_drop: float = 0.0
    video_drop: float = 0.0
    context: str = "noncausal"


# The share of clips that train from the video alone in every dropout system (the audio
# dropped); the systems differ in the share that trains from the audio alone (``P``).
AUDIO_DROP = 0.25


def _dropout(name: str, p: float, context: str = "noncausal") -> System:
    return System(name, audio_drop=AUDIO_DROP, video_drop=p, context=context)


SYSTEMS: tuple[System, ...] = (
    System("video-only", video_only=True),
    System("av"),
    _dropout("av-drop0.25", 0.25),
    _dropout("av-drop0.4", 0.4),
    _dropout("av-drop0.5", 0.5),
    _dropout("av-causal-drop0.4", 0.4, "causal"),
    _dropout("av-causal-drop0.5", 0.5, "causal"),
)
BASELINE = "video-only"


@dataclass(frozen=True)
class TakeSpec:
    """One simulated take: who, which condition, how long, which seeds and voice."""

    subject: str
    take: str
    subject_seed: int
    seed: int
    condition: str
    voice: str
    seconds: float
    rgb_fps: float
    depth_fps: float

    def sim_config_toml(self) -> str:
        """The sim config of this take (the keys ``sim/config.py`` documents)."""
        return (
            f'seed = {self.seed}\npacing = "virtual"\nduration_s = {self.seconds}\n'
            f'kind = "speech"\n\n[subject]\nseed = {self.subject_seed}\n\n'
            f'[speech]\nvoice = "{self.voice}"\n\n'
            f"[camera]\nrgb_fps = {self.rgb_fps}\ndepth_fps = {self.depth_fps}\n\n"
            f'[video]\ncondition = "{self.condition}"\n'
        )


# Subject identities the live Haar detector finds (it is biased against dark skin and side
# light; the sim draws all kinds of subjects, the experiment needs the tracker to work).
DEFAULT_SUBJECT_SEEDS = (7, 2, 3, 4, 5, 6, 8, 10, 11)


@dataclass(frozen=True)
class ExperimentConfig:
    """The experiment's size and settings.

    Attributes:
        out_dir: everything goes here (takes, dataset, runs, report).
        n_train, n_held_out: subjects.
        take_seconds: length of each take (two per subject: clean, challenging).
        steps: optimiser steps per system; batch_size clips per step.
        lr: Adam's peak learning rate; lr_schedule, warmup_frac (of the steps) and
            grad_clip as ``inference.train.TrainConfig`` has them. The paper's constant 1e-4
            barely moves the networks in the steps two cores afford (the default run of
            22 Dec: flat validation curves, every check no), a constant 5e-4 saturated the
            speech head; a short warm-up to 1e-3, cosine decay and clipping at norm 1 train
            in a few hundred steps (docs/experiments.md, "22 Dec, session 6").
        closure_weight: the training's lip-closure hinge (``inference.losses.closure_term``,
            on the labels' lips only); 0 (the default) trains without it. Off by default
            because a probe on training subjects only (docs/experiments.md, "22 Dec,
            session 7", the probe) found that at 1.0 it buys closures with the jaw: speech
            MAE 0.0382 -> 0.0399, jaw r 0.81 -> 0.74, audio-only jaw energy 0.31 -> 0.13.
        rgb_fps, depth_fps: the simulated camera (30 fps halves the rendering cost).
        systems: which systems to train (names from :data:`SYSTEMS`).
        subject_seeds: sim identities, in order (train subjects first).
        tie_rel: utterance errors within this fraction of their mean are a tie.
        threads: torch / ONNX Runtime threads.
        seed: the training seed (same for every system).
        cache_dir: festival speech cache (None: ``out_dir/cache``).
        progress: progress bars.
        ray: None records and builds here; else the Ray cluster address for the corpus
            recording and the dataset build (one task per take; ``out_dir`` shared by all
            nodes).

    Raises:
        ConfigError: for sizes out of range or unknown systems.
    """

    out_dir: Path
    n_train: int = 7
    n_held_out: int = 2
    take_seconds: float = 20.0
    steps: int = 450
    batch_size: int = 32
    lr: float = 1e-3
    lr_schedule: str = "cosine"
    warmup_frac: float = 0.05
    grad_clip: float = 1.0
    closure_weight: float = 0.0
    rgb_fps: float = 30.0
    depth_fps: float = 15.0
    systems: tuple[str, ...] = tuple(s.name for s in SYSTEMS)
    subject_seeds: tuple[int, ...] = DEFAULT_SUBJECT_SEEDS
    tie_rel: float = 0.05
    threads: int = 2
    seed: int = 0
    cache_dir: Path | None = None
    progress: bool = True
    ray: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "out_dir", Path(self.out_dir))
        object.__setattr__(self, "systems", tuple(self.systems))
        object.__setattr__(self, "subject_seeds", tuple(self.subject_seeds))
        known = {s.name for s in SYSTEMS}
        unknown = [s for s in self.systems if s not in known]
        if unknown:
            raise ConfigError(f"unknown systems {unknown}", hint=f"Known: {sorted(known)}.")
        if BASELINE not in self.systems:
            raise ConfigError(f"the systems must include the baseline {BASELINE!r}")
        if self.n_train < 1 or self.n_held_out < 1:
            raise ConfigError("need at least one training and one held-out subject")
        if self.n_train + self.n_held_out > len(self.subject_seeds):
            raise ConfigError(
                f"{self.n_train + self.n_held_out} subjects but {len(self.subject_seeds)} seeds",
                hint="Give more subject_seeds.",
            )
        seeds = self.subject_seeds
        if len(set(seeds)) != len(seeds) or any(not isinstance(v, int) or v < 0 for v in seeds):
            raise ConfigError(
                f"subject_seeds must be distinct non-negative integers, got {list(seeds)}",
                hint="e.g. --subject-seeds 7,2,3,4,5,6 (DEFAULT_SUBJECT_SEEDS: ones the tracker finds).",
            )
        if not 2.0 <= self.take_seconds <= 600.0:
            raise ConfigError(f"take_seconds must be within 2..600, got {self.take_seconds}")
        if self.steps < 1 or self.batch_size < 1 or self.threads < 1:
            raise ConfigError("steps, batch_size and threads must be >= 1")
        if not (self.lr > 0 and self.grad_clip >= 0 and 0.0 <= self.warmup_frac < 1.0):
            raise ConfigError(
                f"need lr > 0, grad_clip >= 0 and warmup_frac in [0, 1), got {self.lr}, "
                f"{self.grad_clip}, {self.warmup_frac}"
            )
        if not 0.0 <= self.closure_weight <= 1e3:
            raise ConfigError(
                f"closure_weight must be in [0, 1000] (0: off), got {self.closure_weight}",
                hint="e.g. --closure-weight 0 for the paper's loss alone.",
            )
        if not 0.0 <= self.tie_rel < 1.0:
            raise ConfigError(f"tie_rel must be in [0, 1), got {self.tie_rel}")

    def scaled(self, factor: float) -> ExperimentConfig:
        """The same experiment sized up (or down) by ``factor``: takes ``factor`` times as long
        (at most 600 s) and ``factor`` times the steps; subjects, batch and lr stay (the
        training path of docs/cluster.md runs the larger size on a GPU or a cluster).

        Raises:
            ConfigError: for a factor that is not positive or sizes out of range.
        """
        if not factor > 0:
            raise ConfigError(f"scale must be > 0, got {factor}", hint="e.g. --scale 4 for a GPU.")
        return replace(
            self,
            take_seconds=min(round(self.take_seconds * factor, 1), 600.0),
            steps=max(round(self.steps * factor), 1),
        )

    @property
    def subjects(self) -> tuple[list[str], list[str]]:
        """(train, held-out) subject names."""
        names = [f"sim{i:02d}" for i in range(self.n_train + self.n_held_out)]
        return names[: self.n_train], names[self.n_train :]

    def takes(self) -> list[TakeSpec]:
        """Two takes per subject: clean, then a challenging condition (cycling)."""
        out = []
        train, held = self.subjects
        for i, subject in enumerate(train + held):
            for j, condition in enumerate(("clean", CHALLENGING[i % len(CHALLENGING)])):
                out.append(
                    TakeSpec(
                        subject=subject,
                        take=f"{condition}",
                        subject_seed=self.subject_seeds[i],
                        seed=1000 + 10 * i + j,
                        condition=condition,
                        voice=VOICES[i % len(VOICES)],
                        seconds=self.take_seconds,
                        rgb_fps=self.rgb_fps,
                        depth_fps=self.depth_fps,
                    )
                )
        return out


RecordTake = Callable[[TakeSpec, Path, Path, Path], Path]
"""``record_take(spec, sim_config_path, takes_dir, cache_dir) -> DIR/SUBJECT/TAKE.mcap``
(the truth sidecar beside it)."""


def _log(msg: str) -> None:
    print(f"[experiment] {msg}", flush=True)


# What recording one take holds in memory besides the frames it streams to disk (the scene,
# the speech, the truth arrays per frame).
RECORD_BASE_BYTES = 1_000_000_000
RECORD_BYTES_PER_S = 20_000_000


def record_corpus(cfg: ExperimentConfig, record_take: RecordTake) -> list[Path]:
    """Record the takes that are not in ``OUT/takes`` yet; returns every take's path.

    ``record_take`` must be a module-level function when ``cfg.ray`` is set (Ray ships it to
    the workers by reference).
    """
    from fitting.cluster import ClusterConfig, Task, run_tasks

    takes_dir = cfg.out_dir / "takes"
    conf_dir = cfg.out_dir / "sim_configs"
    cache = cfg.cache_dir or cfg.out_dir / "cache"
    conf_dir.mkdir(parents=True, exist_ok=True)
    paths, missing = [], []
    for spec in cfg.takes():
        path = takes_dir / spec.subject / f"{spec.take}.mcap"
        truth = path.with_name(f"{spec.take}.truth.npz")
        if not (path.is_file() and truth.is_file()):
            conf = conf_dir / f"{spec.subject}_{spec.take}.toml"
            conf.write_text(spec.sim_config_toml())
            missing.append(
                Task((spec, conf.resolve()), num_cpus=1.0,
                     memory_bytes=int(RECORD_BASE_BYTES + RECORD_BYTES_PER_S * spec.seconds))
            )  # fmt: skip
        paths.append(path)
    if missing:
        fn = functools.partial(_record_one, record_take=record_take,
                               takes_dir=takes_dir.resolve(), cache=Path(cache).resolve())  # fmt: skip
        cluster = ClusterConfig(address=cfg.ray, desc="corpus", unit="take", progress=cfg.progress)
        run_tasks(fn, missing, cluster)
    return paths


def _record_one(
    item: tuple[TakeSpec, Path],
    progress: Callable[[int, int], None],
    *,
    record_take: RecordTake,
    takes_dir: Path,
    cache: Path,
) -> Path:
    """Record one take into a fresh temporary folder, then move truth and take into place."""
    import uuid

    spec, conf = item
    progress(0, 1)
    tmp = takes_dir / f".tmp-{spec.subject}-{spec.take}-{uuid.uuid4().hex[:8]}"
    t0 = time.perf_counter()
    try:
        made = record_take(spec, conf, tmp, cache)
        final = takes_dir / spec.subject / f"{spec.take}.mcap"
        final.parent.mkdir(parents=True, exist_ok=True)
        # the truth first: a take counts as recorded when both are there
        os.replace(
            made.with_name(f"{spec.take}.truth.npz"), final.with_name(f"{spec.take}.truth.npz")
        )
        os.replace(made, final)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    _log(f"recorded {final} in {time.perf_counter() - t0:.0f} s")
    progress(1, 1)
    return final


def _system(name: str) -> System:
    return next(s for s in SYSTEMS if s.name == name)


# Held-out clips scored for the validation curve (first frame pair of evenly spaced clips;
# the curve shows convergence, it never chooses a setting).
VAL_CLIPS = 96
VAL_POINTS = 10


def validation_clips(data_dir: Path, held_out: Sequence[str], context: str) -> Any:
    """A fixed batch of up to :data:`VAL_CLIPS` held-out clips (``shards.ClipBatch``)."""
    from inference.shards import ClipDataset, ShardSet

    ds = ClipDataset(ShardSet(data_dir), subjects=list(held_out), clip_len=2, context=context)
    ids = np.unique(np.linspace(0, len(ds) - 1, min(VAL_CLIPS, len(ds))).astype(np.int64))
    return ds.batch(ids)


def validation_row(trainer: Any, batch: Any) -> dict[str, float]:
    """The paper's training loss (both inputs, no dropout, no jitter; without the closure hinge,
    so that curves compare across closure weights) on held-out clips, and the speech
    MAE with both inputs, audio only and video only (the zero inputs of modality dropout)."""
    import torch

    from fitting.arkit import SPEECH_INDICES
    from inference.losses import loss_terms, total_loss

    net, dev = trainer.net, trainer.device
    b, t = batch.crop.shape[:2]
    crop = torch.from_numpy(batch.crop.astype(np.float32) / 255.0).reshape(b * t, 1, 128, 128)
    logmel = torch.from_numpy(trainer.norm.apply(batch.logmel)).reshape(b * t, 1, -1, 40)
    target = {k: torch.from_numpy(getattr(batch, k)).to(dev)
              for k in ("blendshapes", "head_pose", "landmarks")}  # fmt: skip
    valid = torch.from_numpy(batch.valid).to(dev)
    speech = list(SPEECH_INDICES)
    m = ((batch.valid & 1) > 0)[..., None]
    row: dict[str, float] = {"step": float(trainer.step)}
    net.eval()
    try:
        with torch.no_grad():
            for mode, a, v in (("av", 1.0, 1.0), ("audio", 1.0, 0.0), ("video", 0.0, 1.0)):
                if mode != "av" and net.audio is None:
                    continue
                out = net((crop * v).to(dev), (logmel * a).to(dev))
                pred = {k: x.float().reshape(b, t, *x.shape[1:]) for k, x in out.items()}
                if mode == "av":
                    ones = torch.ones(b, dtype=torch.bool, device=dev)
                    row["loss"] = float(total_loss(loss_terms(pred, target, valid, ones)))
                err = np.abs(pred["blendshapes"].cpu().numpy() - batch.blendshapes)[..., speech]
                row[f"speech_mae_{mode}"] = float((err * m).sum() / max(m.sum() * len(speech), 1))
    finally:
        net.train()
    return row


def train_config(
    cfg: ExperimentConfig, system: System, data_dir: Path, held_out: Sequence[str]
) -> Any:
    """The ``inference.train.TrainConfig`` of one system, into ``OUT/runs/NAME``."""
    from inference.train import TrainConfig

    return TrainConfig(
        data_dir=data_dir,
        out_dir=cfg.out_dir / "runs" / system.name,
        audio_drop=system.audio_drop,
        video_drop=system.video_drop,
        context=system.context,
        video_only=system.video_only,
        steps=cfg.steps,
        batch_size=cfg.batch_size,
        lr=cfg.lr,
        lr_schedule=cfg.lr_schedule,
        warmup_steps=int(cfg.steps * cfg.warmup_frac),
        grad_clip=cfg.grad_clip,
        closure_weight=cfg.closure_weight,
        seed=cfg.seed,
        num_threads=cfg.threads,
        log_every=max(min(10, cfg.steps // 20), 1),
        checkpoint_every=max(cfg.steps // 4, 1),
        held_out_subjects=tuple(held_out),
        progress=cfg.progress,
    )


def train_system(
    cfg: ExperimentConfig, system: System, data_dir: Path, held_out: Sequence[str]
) -> Path:
    """Train (or resume) one system into ``OUT/runs/NAME`` and export its model.

    Writes ``RUN/curves.json``: ``train`` (the trainer's log rows: step, mean loss since the
    last row) and ``val`` (:func:`validation_row` every ``steps // VAL_POINTS`` steps on the
    held-out subjects). A resumed run keeps the rows up to its checkpoint's step.
    """
    from inference.export import export_checkpoint
    from inference.train import Trainer

    tc = train_config(cfg, system, data_dir, held_out)
    run = tc.out_dir
    t0 = time.perf_counter()
    trainer = Trainer(tc)
    curves_path = run / "curves.json"
    old = json.loads(curves_path.read_text()) if curves_path.is_file() else {"val": []}
    val = [r for r in old["val"] if r["step"] <= trainer.step]
    every = max(cfg.steps // VAL_POINTS, 1)
    batch = validation_clips(data_dir, held_out, system.context)
    if not val:
        val.append(validation_row(trainer, batch))

    def on_step(step: int, _row: dict[str, float]) -> bool:
        if step % every == 0 or step == cfg.steps:
            val.append(validation_row(trainer, batch))
        return False

    result = trainer.run(on_step=on_step)
    assert result.checkpoint is not None
    curves = {"val_every": every, "val_clips": int(batch.crop.shape[0]),
              "train": [{"step": r["step"], "loss": r["loss"]} for r in result.history],
              "val": val}  # fmt: skip
    curves_path.write_text(json.dumps(curves, indent=1))
    export_checkpoint(result.checkpoint, run / "model.onnx")
    _log(
        f"trained {system.name}: {result.steps} steps, loss {result.final_loss:.4g}, "
        f"val {val[-1]['loss']:.4g}, {result.frames_per_s:.0f} frames/s, "
        f"{time.perf_counter() - t0:.0f} s"
    )
    return run


EVAL_FRAMES = "eval_frames.npz"


def run_experiment(
    cfg: ExperimentConfig, record_take: RecordTake, *, command: str = "avrig experiment paper"
) -> dict[str, Any]:
    """Record, build, train, evaluate, report; returns the report's dict.

    Besides the report, ``OUT/eval_frames.npz`` holds the evaluated frames' truth (52
    blendshapes), take, utterance, condition group and ``bilabial`` flag, and each
    ``RUN/predictions.npz`` the predictions per input mode, so every measure of the report
    can be recomputed from the files.

    Raises:
        inference.dataset.DatasetError: a recorded take the dataset cannot use (e.g. no face).
        ConfigError: see :class:`ExperimentConfig`.
    """
    from inference.dataset import DatasetConfig, build_dataset
    from inference.evaluate import evaluate_run, load_eval_data, save_eval_frames
    from inference.experiment_report import draw_curves, draw_report, format_report, summarise

    out = cfg.out_dir
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    takes = record_corpus(cfg, record_take)
    timings["record"] = time.perf_counter() - t0
    _train, held = cfg.subjects
    data_dir = out / "dataset"
    t0 = time.perf_counter()
    if not (data_dir / "dataset.json").is_file():
        if data_dir.exists():
            shutil.rmtree(data_dir)  # a half-built dataset from an interrupted run
        summary = build_dataset(
            DatasetConfig(
                takes=tuple(takes),
                out_dir=data_dir,
                targets="truth",
                holdout=tuple(held),
                progress=cfg.progress,
                ray=cfg.ray,
            )
        )
        _log(f"dataset: {summary.n_frames} frames, held out {', '.join(held)}")
    timings["dataset"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    runs = {name: train_system(cfg, _system(name), data_dir, held) for name in cfg.systems}
    timings["train"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    data = load_eval_data(data_dir, held)
    save_eval_frames(data, out / EVAL_FRAMES)
    evals = {
        name: evaluate_run(run, data_dir, subjects=held, threads=cfg.threads, data=data)
        for name, run in runs.items()
    }
    timings["eval"] = time.perf_counter() - t0
    # Time spent on each stage over every invocation (a resumed run adds its share).
    tfile = out / "timings.json"
    before = json.loads(tfile.read_text()) if tfile.is_file() else {}
    timings = {k: v + float(before.get(k, 0.0)) for k, v in timings.items()}
    tfile.write_text(json.dumps(timings))
    curves = {n: json.loads((run / "curves.json").read_text()) for n, run in runs.items()}
    rep = summarise(cfg, evals, timings, curves)
    rep["load_average_1min"] = os.getloadavg()[0]
    (out / "report.json").write_text(json.dumps(rep, indent=1))
    draw_report(rep, out / "report.png")
    draw_curves(curves, out / "curves.png")
    (out / "report.md").write_text(format_report(rep, command))
    return rep


# A few-minute smoke version (tests/sim/test_experiment_smoke.py, `--quick`): it runs the
# whole pipeline; its figures mean nothing (a few steps of training).
QUICK: dict[str, Any] = dict(
    n_train=1, n_held_out=1, take_seconds=4.0, steps=4, batch_size=8,
    systems=("video-only", "av", "av-drop0.4"),
)  # fmt: skip
