"""``avrig demo``'s wiring: enroll -> record -> label -> dataset -> train -> replay live, on the simulator.

Everything the rig does, end to end, with no hardware and no network:

1. enroll each training subject (``avrig enroll --backend sim``'s own ``run``: the scripted
   enrollment take, then the personalised rig ``rig.npz``), two subjects at once in separate
   processes; the enrollment take is rendered at a low frame rate (``enroll_fps``: the rig
   uses only a few depth frames per hold), which is what makes it fit the time budget;
2. record speech takes of the same subjects and of a held-out one (the same Recorder as
   ``avrig record --backend sim``, virtual pacing: as fast as the renderer goes), the sim's
   ground truth beside each;
3. label the training takes with the offline labeller (``avrig label``'s own ``run``, the
   ICP + blendshape fit with each subject's rig, ``--workers`` processes) and score the labels
   against the sim's ground truth (MAE over the 52 blendshapes and on jawOpen), so the
   operator sees how good the targets the network learns from are;
4. build the training shards from those labels (``avrig dataset build --targets labels``);
5. train a small causal model with modality dropout and export it to ONNX (``avrig train``'s
   entry functions); reused when the same settings and labels trained it before;
6. replay the held-out subject's take through the live path (``avrig replay``'s path: the
   synchroniser, face tracker, streaming log-mel, ONNX Runtime, smoothing) at real time,
   to the preview page and a Live Link Face CSV.

Everything is kept under ``out_dir`` (``~/.cache/avrig/demo`` by default): a second run reuses
the rigs, the takes, the labels, the dataset and the model, and only replays.

Before step 1 it measures this machine for a few seconds (``avrig.demo_budget``: training
steps with 1 and 2 torch threads, rendered frames, the load), sizes the training to the
budget (``budget_s``, 10 minutes: as many steps as fit, between ``min_steps`` and ``steps``)
and says how long the run will take here; it trains with the thread count that was fastest.
After each step it says how long the run has taken and has left, during training every tenth
of the way; if the steps before training took longer than expected, training stops early
(at ``min_steps`` at the least) when the budget's time for it is up. At the end it scores
the network's live output on the held-out take against the sim's truth (jawOpen's error and
correlation), beside the labels' own accuracy.

What can fail late is checked first: the output folder must be writable and the preview
port is bound (and held) before step 1, so a port in use fails in the first second, not
after the training. No earlier result is destroyed before its successor exists: the
dataset, the training run, the model and the live CSV are written under a temporary name
(``NAME.partial.SUFFIX``) and renamed over the old one only when complete.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from capture.errors import AvrigError, ConfigError


class DemoError(AvrigError):
    """A step of the demo failed in a worker process (its log says more)."""


@dataclass(frozen=True)
class DemoConfig:
    """How big the demo is.

    Attributes:
        out_dir: rigs, takes, labels, dataset, run, model, CSV.
        train_seconds: length of each training take (two per training subject).
        held_out_seconds: length of the held-out take replayed at the end.
        n_train_subjects: simulated training subjects (one held out besides).
        steps: the most training steps; with a budget the calibration sizes the run to fit
            it (at least ``min_steps``), without one it trains exactly ``steps``.
        min_steps: the fewest steps a budgeted run trains (fewer show nothing learnt).
        batch_size, lr: training (clips per step; Adam's learning rate).
        budget_s: the wall seconds the whole cold run should take (the issue's 10 minutes);
            None: no budget, train ``steps``.
        width, height, rgb_fps: the simulated camera (30 fps halves the rendering cost; depth
            at half of it).
        enroll_fps: colour and depth rate of the enrollment take (the rig uses a few depth
            frames per 2-3 s hold, so a low rate loses nothing and renders several times
            faster).
        frames_per_hold: depth frames per expression hold the rig is refined from (``avrig
            enroll --frames-per-hold``, its default 3; the neutral hold always gives 8). One
            costs a third of the personalisation time, but the rig's jaw then rests on one
            frame per hold and the labels' jawOpen is worse (docs/live.md).
        landmarks: the labeller's landmark source (``avrig label --landmarks``); "none"
            labels from depth alone and needs no MediaPipe model.
        workers: processes for the enrollments and the labelling (one per core).
        preview_port: the preview page's port (0: any free one); None: no preview.
        replay_speed: 1.0 replays in real time.
        threads: the most torch threads to train with: the calibration at the start times
            a training step with each count up to this and trains with the fastest.
        progress: progress bars.

    Raises:
        ConfigError: sizes out of range.
    """

    out_dir: Path = field(default_factory=lambda: Path.home() / ".cache" / "avrig" / "demo")
    train_seconds: float = 12.0
    held_out_seconds: float = 10.0
    n_train_subjects: int = 2
    steps: int = 800
    min_steps: int = 150
    batch_size: int = 16
    lr: float = 3e-4
    budget_s: float | None = 600.0
    width: int = 640
    height: int = 400
    rgb_fps: float = 30.0
    enroll_fps: float = 5.0
    frames_per_hold: int = 3
    landmarks: str = "none"
    workers: int = 2
    preview_port: int | None = 8080
    replay_speed: float = 1.0
    threads: int = 2
    progress: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "out_dir", Path(self.out_dir).expanduser())
        if not (2.0 <= self.train_seconds <= 600 and 2.0 <= self.held_out_seconds <= 600):
            raise ConfigError("take lengths must be within 2..600 s", hint="Use the defaults.")
        if not 1 <= self.n_train_subjects <= 6:
            raise ConfigError("n_train_subjects must be 1..6", hint="Use 2.")
        if self.steps < 1 or self.batch_size < 1 or self.threads < 1 or self.workers < 1:
            raise ConfigError(
                "steps, batch_size, threads and workers must be >= 1", hint="Use 800/16/2/2."
            )
        if not 1 <= self.min_steps <= self.steps or not self.lr > 0:
            raise ConfigError("min_steps must be within 1..steps and lr > 0",
                              hint="Use min_steps 150 and lr 3e-4.")  # fmt: skip
        if self.budget_s is not None and not self.budget_s > 0:
            raise ConfigError("budget_s must be > 0 (None: no budget)", hint="Use 600 s.")
        if not self.replay_speed > 0:
            raise ConfigError("replay_speed must be > 0", hint="Use 1.0 (real time).")
        if not 2.0 <= self.enroll_fps <= self.rgb_fps or self.frames_per_hold < 1:
            raise ConfigError(
                "enroll_fps must be within 2..rgb_fps and frames_per_hold >= 1",
                hint="Use enroll_fps 5 and frames_per_hold 3.",
            )
        if self.landmarks not in ("auto", "mediapipe", "none"):
            raise ConfigError("landmarks must be auto, mediapipe or none", hint="Use none.")

    def model_key(self) -> dict[str, Any]:
        """What the trained model depends on (a change retrains)."""
        d = asdict(self)
        # the budget and min_steps only size the run here: a model trained to another
        # machine's budget is reused
        for k in ("out_dir", "preview_port", "replay_speed", "progress", "threads", "workers",
                  "budget_s", "min_steps"):  # fmt: skip
            d.pop(k)
        return d

    def enroll_key(self) -> dict[str, Any]:
        """What a subject's rig depends on (a change enrolls again). ``rig_steps``: the
        personalization steps a rig is built with (6: the label map, 25 Dec); a rig an
        older demo built without them is built again."""
        return {"width": self.width, "height": self.height, "enroll_fps": self.enroll_fps,
                "frames_per_hold": self.frames_per_hold, "rig_steps": 6}  # fmt: skip


# Identities the Haar detector finds (docs: a known bias of that detector).
_SUBJECT_SEEDS = (7, 2, 3, 4, 5, 6, 8)
_VOICES = ("kal", "slt")


def _say(step: str, msg: str) -> None:
    print(f"[demo {step}] {msg}", flush=True)


def _camera_toml(width: int, height: int, rgb_fps: float, depth_fps: float) -> str:
    return (
        f"[camera]\nwidth = {width}\nheight = {height}\nrgb_fps = {rgb_fps}\n"
        f"depth_fps = {depth_fps}\n"
    )


def _sim_toml(seed: int, subject_seed: int, seconds: float, voice: str, cfg: DemoConfig) -> str:
    return (
        f'seed = {seed}\npacing = "virtual"\nduration_s = {seconds}\nkind = "speech"\n\n'
        f'[subject]\nseed = {subject_seed}\n\n[speech]\nvoice = "{voice}"\n\n'
        + _camera_toml(cfg.width, cfg.height, cfg.rgb_fps, cfg.rgb_fps / 2)
    )


def _subject(i: int) -> str:
    return f"sim{i:02d}"


# ---- 1. enroll ---------------------------------------------------------------------------


def _enroll_worker(argv: list[str], log_path: str) -> tuple[bool, str]:
    """``avrig enroll ARGV`` in this (spawned) process, its output to ``log_path``.

    Returns (ok, message): the error's text and hint travel back as a string, since
    AvrigError subclasses with keyword-only hints do not survive pickling."""
    import argparse
    import contextlib

    from avrig.commands import enroll

    parser = argparse.ArgumentParser(prog="avrig enroll")
    enroll.add_arguments(parser)
    args = parser.parse_args(argv)
    with (
        open(log_path, "w", buffering=1) as log,
        contextlib.redirect_stdout(log),
        contextlib.redirect_stderr(log),
    ):
        try:
            enroll.run(args)
        except AvrigError as e:
            hint = f" ({e.hint})" if getattr(e, "hint", None) else ""
            print(f"error: {e}{hint}")
            return False, f"{e}{hint}"
    return True, ""


def _enroll(cfg: DemoConfig) -> set[str]:
    """Enroll the training subjects that have no rig (or one from other settings).

    Returns the subjects enrolled now (their takes' labels are stale).

    Raises:
        DemoError: an enrollment failed (its log is named).
    """
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from fitting.enrollment import enrollment_script

    takes_dir = cfg.out_dir / "takes"
    conf_dir = cfg.out_dir / "sim_configs"
    conf_dir.mkdir(parents=True, exist_ok=True)
    key = json.dumps(cfg.enroll_key(), sort_keys=True)
    jobs: dict[str, tuple[list[str], Path]] = {}
    for i in range(cfg.n_train_subjects):
        s = _subject(i)
        sdir = takes_dir / s
        key_file = sdir / "rig.demo.json"
        if (sdir / "rig.npz").is_file() and key_file.is_file() and key_file.read_text() == key:
            _say("1/6 enroll", f"{s}: enrolled before, rig {sdir / 'rig.npz'} kept")
            continue
        for stale in ("rig.npz", "enroll.mcap", "enroll.truth.npz", "enroll.enroll.json"):
            (sdir / stale).unlink(missing_ok=True)
        sdir.mkdir(parents=True, exist_ok=True)
        conf = conf_dir / f"{s}_enroll.toml"
        conf.write_text(f'seed = {1100 + i}\npacing = "virtual"\n\n[subject]\nseed = '
                        f"{_SUBJECT_SEEDS[i]}\n\n"
                        + _camera_toml(cfg.width, cfg.height, cfg.enroll_fps, cfg.enroll_fps))  # fmt: skip
        argv = ["--backend", "sim", "--subject", s, "--out", str(takes_dir), "--sim-config",
                str(conf), "--cache", str(cfg.out_dir / "cache"), "--frames-per-hold",
                str(cfg.frames_per_hold)]  # fmt: skip
        jobs[s] = (argv, sdir / "enroll.log")
    if not jobs:
        return set()
    n_prompts = len(enrollment_script(0))  # the holds and the spoken calibration
    workers = min(cfg.workers, len(jobs))
    _say("1/6 enroll", f"{', '.join(jobs)}: the scripted enrollment ({n_prompts} held expressions "
         f"while the head turns, rendered at {cfg.enroll_fps:g} fps), then the personalised rig "
         f"(identity, deformation transfer, expressions); {workers} at a time, each one's "
         "output in its enroll.log")  # fmt: skip
    t0 = time.perf_counter()
    # one BLAS thread per process (as `avrig label --workers` does); inherited by the workers
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    os.environ["OMP_NUM_THREADS"] = "1"
    from tqdm import tqdm

    # progress: each prompt of the script, then "rig:" when the rig is written
    total = len(jobs) * (n_prompts + 1)
    bar = tqdm(total=total, desc="enroll", unit="step", file=sys.stderr, disable=not cfg.progress)
    results: dict[str, tuple[bool, str]] = {}
    try:
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
            futs = {
                s: pool.submit(_enroll_worker, argv, str(log)) for s, (argv, log) in jobs.items()
            }
            while True:
                done, last = 0, []
                for s, (_argv, log) in jobs.items():
                    text = log.read_text() if log.is_file() else ""
                    lines = text.splitlines()
                    done += sum(1 for ln in lines if ln.startswith("[") and "/" in ln[:8])
                    done += sum(1 for ln in lines if ln.startswith("rig: "))
                    # the rig's fit has no fixed number of steps: show its latest line
                    fit = [ln.strip() for ln in lines if "round" in ln]
                    if fit:
                        last.append(f"{s}: {fit[-1]}")
                bar.n = min(done, total)
                bar.set_postfix_str("; ".join(last), refresh=False)
                bar.refresh()
                if all(f.done() for f in futs.values()):
                    break
                time.sleep(0.5)
            results = {s: f.result() for s, f in futs.items()}
    finally:
        bar.close()
    for s, (ok, msg) in results.items():
        log = jobs[s][1]
        if not ok:
            raise DemoError(f"enrolling {s} failed: {msg}", hint=f"See {log}.")
        for line in log.read_text().splitlines():
            if line.startswith("neutral fit RMS"):
                _say("1/6 enroll", f"{s}: {line}")
        (takes_dir / s / "rig.demo.json").write_text(key)
    _say("1/6 enroll", f"  {len(jobs)} rig(s) in {time.perf_counter() - t0:.0f} s")
    return set(jobs)


# ---- 2. record ---------------------------------------------------------------------------


def _record(cfg: DemoConfig) -> tuple[list[Path], Path, set[Path]]:
    """Record what is missing; returns (training takes, the held-out take, takes made now)."""
    from avrig.commands.experiment import record_sim_take

    takes_dir = cfg.out_dir / "takes"
    conf_dir = cfg.out_dir / "sim_configs"
    cache = cfg.out_dir / "cache"
    conf_dir.mkdir(parents=True, exist_ok=True)
    plan: list[tuple[str, str, int, int, float, str]] = []
    for i in range(cfg.n_train_subjects):
        for j in range(2):
            plan.append((_subject(i), f"take{j}", 100 + 10 * i + j, _SUBJECT_SEEDS[i],
                         cfg.train_seconds, _VOICES[i % 2]))  # fmt: skip
    held = _subject(cfg.n_train_subjects)
    plan.append((held, "take0", 999, _SUBJECT_SEEDS[cfg.n_train_subjects], cfg.held_out_seconds,
                 _VOICES[cfg.n_train_subjects % 2]))  # fmt: skip
    paths = []
    fresh: set[Path] = set()
    for n, (subject, take, seed, subject_seed, seconds, voice) in enumerate(plan, 1):
        path = takes_dir / subject / f"{take}.mcap"
        truth = path.with_name(f"{take}.truth.npz")
        if path.is_file() and truth.is_file():
            _say("2/6 record", f"take {n}/{len(plan)} {subject}/{take}: recorded before, kept")
        else:
            conf = conf_dir / f"{subject}_{take}.toml"
            conf.write_text(_sim_toml(seed, subject_seed, seconds, voice, cfg))
            _say("2/6 record", f"take {n}/{len(plan)} {subject}/{take}: {seconds:.0f} s of a "
                 f"simulated subject talking ({voice} voice), rendering...")  # fmt: skip
            t0 = time.perf_counter()
            spec = _Spec(subject, take, seconds)
            path = record_sim_take(spec, conf, takes_dir, cache)
            fresh.add(path)
            _say("2/6 record", f"  -> {path} in {time.perf_counter() - t0:.0f} s")
        paths.append(path)
    return paths[:-1], paths[-1], fresh


@dataclass(frozen=True)
class _Spec:
    """What ``record_sim_take`` reads of a take spec."""

    subject: str
    take: str
    seconds: float


# ---- 3. label ----------------------------------------------------------------------------


@dataclass(frozen=True)
class LabelAccuracy:
    """The labels of a take (or of all the training takes) against the sim's ground truth.

    Attributes:
        frames: labelled RGB frames; trusted: those that passed the labeller's quality gate
            (the only ones the network trains on, and the only ones scored here).
        mae: mean absolute error over the 52 blendshapes (weights in [0, 1]).
        jaw_mae: the same on jawOpen alone.
    """

    frames: int
    trusted: int
    mae: float
    jaw_mae: float


def label_accuracy(takes: list[Path]) -> LabelAccuracy:
    """Score ``<take>.labels.mcap`` against ``<take>.truth.npz``, pooled over ``takes``.

    Labels and truth are matched by the frame's (clock segment, sequence number): the
    sequence number alone starts again after a camera reset.

    Raises:
        DatasetError: a truth sidecar is missing.
    """
    import numpy as np

    from fitting.arkit import INDEX
    from fitting.labels import labels_path, read_labels
    from inference.dataset import load_truth, truth_path, truth_rows

    errs, frames, trusted = [], 0, 0
    for take in takes:
        lab = read_labels(labels_path(take))
        truth = load_truth(truth_path(take))
        row = truth_rows(truth)
        keys = list(zip(lab.rgb_segment.tolist(), lab.rgb_seq.tolist(), strict=True))
        frames += len(keys)
        keep = [i for i, k in enumerate(keys) if lab.trusted[i] and k in row]
        trusted += len(keep)
        if keep:
            t_rows = [row[keys[i]] for i in keep]
            errs.append(np.abs(lab.blendshapes[keep] - truth["blendshapes"][t_rows]))
    if not errs:
        return LabelAccuracy(frames, 0, float("nan"), float("nan"))
    e = np.concatenate(errs)
    return LabelAccuracy(frames, trusted, float(e.mean()), float(e[:, INDEX["jawOpen"]].mean()))


@dataclass(frozen=True)
class LiveAccuracy:
    """The network's live output on the held-out take against the sim's ground truth.

    Attributes:
        frames: frames sent by the live path and found in the truth.
        jaw_mae, jaw_r: jawOpen's mean absolute error and Pearson correlation.
        speech_mae: the mean absolute error over the 31 speech controls.
        zero_jaw_mae: jawOpen's error of a still face (all zeros), for scale.
    """

    frames: int
    jaw_mae: float
    jaw_r: float
    speech_mae: float
    zero_jaw_mae: float


def live_accuracy(frames: list[Any], take: Path) -> LiveAccuracy:
    """Score the live path's frames (``LiveFrame``: ``seq``, ``blendshapes``) of ``take``
    against ``<take>.truth.npz``, matched by RGB sequence number (a live frame carries no
    clock segment, so a take with a camera reset cannot be scored this way).

    Raises:
        DatasetError: the truth sidecar is missing, or the take has more than one camera
            session.
    """
    import numpy as np

    from fitting.arkit import INDEX, SPEECH_INDICES
    from inference.dataset import DatasetError, load_truth, truth_path

    truth = load_truth(truth_path(take))
    sessions = set(truth.get("rgb_session", np.zeros(1, np.int64)).tolist()) - {-1}
    if len(sessions) > 1:
        raise DatasetError(
            f"{take} has {len(sessions)} camera sessions: live frames are matched by sequence "
            "number, which starts again after a reset",
            hint="Score a take recorded without a camera reset.",
        )
    row = {int(s): i for i, s in enumerate(truth["rgb_seq"].tolist())}
    kept = [f for f in frames if int(f.seq) in row]
    if len(kept) < 2:
        return LiveAccuracy(len(kept), float("nan"), float("nan"), float("nan"), float("nan"))
    pred = np.stack([np.asarray(f.blendshapes, np.float64) for f in kept])
    true = truth["blendshapes"][[row[int(f.seq)] for f in kept]].astype(np.float64)
    j = INDEX["jawOpen"]
    speech = list(SPEECH_INDICES)
    p, t = pred[:, j] - pred[:, j].mean(), true[:, j] - true[:, j].mean()
    std = float(p.std() * t.std())
    r = float(np.mean(p * t) / std) if std > 0 else float("nan")  # a constant output: none
    return LiveAccuracy(len(kept), float(np.abs(pred[:, j] - true[:, j]).mean()), r,
                        float(np.abs(pred[:, speech] - true[:, speech]).mean()),
                        float(np.abs(true[:, j]).mean()))  # fmt: skip


def _label(cfg: DemoConfig, takes: list[Path], stale: set[Path]) -> tuple[LabelAccuracy, bool]:
    """Label the training takes that have no labels (or stale ones); score all of them.

    Returns (the pooled accuracy, whether any take was labelled now).

    Raises:
        LabelError, ConfigError: from ``avrig label``.
    """
    import argparse

    from avrig.commands import label
    from fitting.labeller import progress_path
    from fitting.labels import labels_path

    todo = []
    for take in takes:
        lp = labels_path(take)
        if take in stale:
            lp.unlink(missing_ok=True)
            progress_path(take).unlink(missing_ok=True)
        if lp.is_file():
            _say("3/6 label", f"{take.parent.name}/{take.stem}: labelled before, kept")
        else:
            todo.append(take)
    if todo:
        workers = min(cfg.workers, len(todo))
        _say("3/6 label", f"the offline labeller (`avrig label`: ICP + blendshape fit with each "
             f"subject's rig, landmarks: {cfg.landmarks}) on {len(todo)} take(s), "
             f"{workers} at a time...")  # fmt: skip
        t0 = time.perf_counter()
        parser = argparse.ArgumentParser(prog="avrig label")
        label.add_arguments(parser)
        label.run(parser.parse_args([*map(str, todo), "--workers", str(workers),
                                     "--landmarks", cfg.landmarks]))  # fmt: skip
        _say("3/6 label", f"  labelled in {time.perf_counter() - t0:.0f} s")
    for take in takes:
        a = label_accuracy([take])
        _say("3/6 label", f"{take.parent.name}/{take.stem}: {a.trusted}/{a.frames} frames "
             f"trusted; against the sim's truth: MAE {a.mae:.3f} over the 52, jawOpen "
             f"{a.jaw_mae:.3f}")  # fmt: skip
    acc = label_accuracy(takes)
    _say("3/6 label", f"labels vs the simulator's ground truth, {acc.trusted} trusted frames of "
         f"{len(takes)} takes: MAE {acc.mae:.3f} over the 52 blendshapes, jawOpen "
         f"{acc.jaw_mae:.3f} (the network learns from these labels, not from the truth)")  # fmt: skip
    return acc, bool(todo)


# ---- 4. dataset --------------------------------------------------------------------------


def _labels_key(takes: list[Path]) -> dict[str, int]:
    from fitting.labels import labels_path

    return {str(labels_path(t)): labels_path(t).stat().st_mtime_ns for t in takes}


def _partial(path: Path) -> Path:
    """The temporary name ``path`` is written under until it is complete (emptied first):
    ``NAME.partial.SUFFIX`` (writers that look at the suffix still see theirs)."""
    tmp = path.with_name(f"{path.stem}.partial{path.suffix}")
    if tmp.is_dir():
        shutil.rmtree(tmp)
    else:
        tmp.unlink(missing_ok=True)
    return tmp


def _replace(tmp: Path, path: Path) -> None:
    """Put the complete ``tmp`` in the place of ``path`` (a file or a folder); the old one
    goes only now that its successor exists."""
    if tmp.is_dir() and path.exists():
        old = path.with_name(path.name + ".old")
        if old.exists():
            shutil.rmtree(old)
        os.replace(path, old)
        os.replace(tmp, path)
        shutil.rmtree(old)
    else:
        os.replace(tmp, path)


def _dataset(cfg: DemoConfig, takes: list[Path]) -> Path:
    """Build the shards from the training takes' labels (kept when built from the same)."""
    from inference.dataset import DatasetConfig, build_dataset

    data = cfg.out_dir / "dataset"
    key = {"config": cfg.model_key(), "labels": _labels_key(takes)}
    if (data / "index.json").is_file() and (data / "demo.json").is_file():
        if json.loads((data / "demo.json").read_text()) == key:
            _say("4/6 dataset", f"{data}: built before from these labels, kept")
            return data
    _say("4/6 dataset", "face crops (the live tracker), log-mel windows and the labeller's "
         "targets per frame (untrusted frames masked)")  # fmt: skip
    tmp = _partial(data)
    s = build_dataset(
        DatasetConfig(
            takes=tuple(takes),
            out_dir=tmp,
            context="causal",
            targets="labels",
            holdout=(),
            holdout_fraction=0.0,
            progress=cfg.progress,
        )
    )
    for t in s.takes:
        _say("4/6 dataset", f"  {t.take}: {t.kept}/{t.rgb_frames} frames, face found "
             f"{100 * t.face_found_frac:.0f}%")  # fmt: skip
    (tmp / "demo.json").write_text(json.dumps(key))
    _replace(tmp, data)
    return data


def _train(cfg: DemoConfig, data: Path, clock: _Clock) -> Path:
    """Train and export (kept when trained before on the same dataset and settings).

    Trains the steps the plan sized to the budget (calibrating now if the start did not:
    a model was there but these labels need a new one), says every tenth of the way how
    long training and the run have left, and stops early, at no fewer than ``min_steps``,
    when the budget's time for training is up (the earlier steps took longer than
    expected)."""
    from inference.export import export_checkpoint
    from inference.train import TrainConfig, Trainer

    run = cfg.out_dir / "run"
    model = cfg.out_dir / "model.onnx"
    key_file = cfg.out_dir / "model.json"
    key = json.loads((data / "demo.json").read_text())
    if model.is_file() and key_file.is_file():
        if json.loads(key_file.read_text()) == key:
            _say("5/6 train", f"{model}: trained before with these settings, reused")
            return model
    if clock.plan is None:
        clock.calibrate(cfg, done=("enroll", "record", "label", "dataset"))
    plan, threads = clock.plan, clock.threads
    assert plan is not None
    run_tmp = _partial(run)
    sized = f" (sized to the budget; at most {cfg.steps})" if plan.steps < cfg.steps else ""
    _say("5/6 train", f"causal audiovisual network, modality dropout (audio 0.25, video 0.25), "
         f"{plan.steps} steps{sized} of {cfg.batch_size} clips, Adam lr {cfg.lr:g}, "
         f"{threads} torch thread(s)")  # fmt: skip
    trainer = Trainer(
        TrainConfig(
            data_dir=data,
            out_dir=run_tmp,
            audio_drop=0.25,
            video_drop=0.25,
            context="causal",
            steps=plan.steps,
            batch_size=cfg.batch_size,
            lr=cfg.lr,
            num_threads=threads,
            checkpoint_every=plan.steps,
            progress=cfg.progress,
        )
    )
    result = trainer.run(on_step=clock.training_step(cfg, plan))
    assert result.checkpoint is not None
    model_tmp = _partial(model)
    export_checkpoint(result.checkpoint, model_tmp)
    _replace(run_tmp, run)
    _replace(model_tmp, model)
    key_file.write_text(json.dumps(key))
    _say("5/6 train", f"  {result.steps} steps, loss {result.final_loss:.4g}; exported {model}")
    return model


@dataclass(frozen=True)
class DemoResult:
    """Where the demo left its results, and how good its labels were."""

    out_dir: Path
    model: Path
    held_out_take: Path
    csv: Path
    preview_url: str | None
    labels: LabelAccuracy
    live: LiveAccuracy
    stats: Any


def run_demo(cfg: DemoConfig) -> DemoResult:
    """Run the whole demo; see the module docstring.

    Raises:
        ConfigError, ModelError, OutputError (preview port in use), DatasetError,
        LabelError, DemoError (an enrollment failed).
    """

    clock = _Clock(time.perf_counter())
    _say("start", f"everything goes to {cfg.out_dir} (a second run reuses it)")
    with ExitStack() as stack:
        preview = _preflight(cfg, stack)
        if (cfg.out_dir / "model.onnx").is_file() and (cfg.out_dir / "model.json").is_file():
            _say("start", f"a model from an earlier run is there: this run may only replay "
                 f"(about {cfg.held_out_seconds / cfg.replay_speed + 15:.0f} s)")  # fmt: skip
        else:
            clock.calibrate(cfg)
        return _run_steps(cfg, clock, preview)


class _Clock:
    """The run's start, its plan (``demo_budget.plan``: training steps sized to the budget,
    the expected seconds of each step) and what it says about the time left."""

    def __init__(self, t0: float) -> None:
        self.t0 = t0
        self.plan: Any = None
        self.threads = 1

    def elapsed_s(self) -> float:
        return time.perf_counter() - self.t0

    def calibrate(self, cfg: DemoConfig, done: tuple[str, ...] = ()) -> None:
        """Measure this machine now, size the training and say how long the run will take
        (``done``: the steps already behind, which the estimate leaves out)."""
        from avrig.demo_budget import calibrate, minutes, plan

        _say("start", "measuring this machine (a few training steps and rendered frames)...")
        cal = calibrate(cfg.width, cfg.height, cfg.batch_size, cfg.threads)
        self.plan, self.threads = plan(cfg, cal, self.elapsed_s(), done), cal.threads
        est = ", ".join(f"{k} {v:.0f} s" for k, v in self.plan.estimate_s.items())
        per_step = ", ".join(f"{s:.2f} s with {t} thread{'s' if t > 1 else ''}"
                             for t, s in cal.step_s.items())  # fmt: skip
        budget = "" if cfg.budget_s is None else f" (budget {minutes(cfg.budget_s)}"
        if budget:
            budget += ")" if self.plan.fits else (
                f": this machine is too slow now to fit it even at the fewest training "
                f"steps, {cfg.min_steps})")  # fmt: skip
        _say("start", f"this will take about {minutes(self.plan.total_s)} on this machine now"
             f"{budget}, if nothing is reused ({est}; training {self.plan.steps} steps): a "
             f"training step takes {per_step} (training with {cal.threads}), a frame renders "
             f"in {cal.frame_wall_s * 1e3:.0f} ms ({cal.frame_cpu_s * 1e3:.0f} ms of CPU), "
             f"load average {cal.load:.1f} on {cal.cores} cores")  # fmt: skip

    def eta(self, step: str, stage: str) -> None:
        """Say how long the run has taken and has left, at the end of ``stage``."""
        from avrig.demo_budget import minutes

        if self.plan is not None:
            _say(step, f"  {minutes(self.elapsed_s())} so far; about "
                 f"{minutes(self.plan.left_after_s(stage))} left")  # fmt: skip

    def training_step(self, cfg: DemoConfig, plan: Any) -> Callable[[int, dict[str, float]], bool]:
        """The trainer's ``on_step``: the time left every tenth of the way, and True (stop)
        once the budget's time for training is up, after ``min_steps`` at least."""
        from avrig.demo_budget import EXPORT_S, minutes

        start = time.perf_counter()
        every = max(1, plan.steps // 10)
        after = plan.estimate_s["replay"] + EXPORT_S  # what follows training
        stop_at = None if cfg.budget_s is None else self.t0 + cfg.budget_s - after

        def on_step(step: int, row: dict[str, float]) -> bool:
            now = time.perf_counter()
            late = stop_at is not None and now > stop_at and step >= cfg.min_steps
            if late:
                _say("5/6 train", f"  stopping at step {step} of {plan.steps}: the budget's "
                     f"time for training is up (the steps before took longer than expected)")  # fmt: skip
            elif step % every == 0 and step < plan.steps:
                step_s = (now - start) / step
                left = (plan.steps - step) * step_s
                _say("5/6 train", f"  step {step}/{plan.steps}, loss {row['loss']:.4g}, "
                     f"{step_s:.2f} s a step: training ends in about {minutes(left)}, the run "
                     f"in about {minutes(left + after)} ({minutes(now - self.t0)} so far)")  # fmt: skip
            return late

        return on_step


def _preflight(cfg: DemoConfig, stack: ExitStack) -> Any:
    """Check what would otherwise fail at the end: the output folder is writable, and the
    preview port is free (it is bound now and held until the replay, so nothing takes it
    meanwhile). Returns the preview server (None without one).

    Raises:
        OutputError: the preview port is in use. OSError: the folder cannot be written.
    """
    cfg.out_dir.mkdir(parents=True, exist_ok=True)
    probe = cfg.out_dir / ".avrig-write-test"
    probe.write_bytes(b"")
    probe.unlink()
    if cfg.preview_port is None:
        return None
    from avrig.commands.live import preview_mesh
    from inference.preview import PreviewServer

    preview = stack.enter_context(PreviewServer("127.0.0.1", cfg.preview_port, mesh=preview_mesh()))
    _say("start", f"preview page {preview.url} (frames arrive at step 6)")
    return preview


def _run_steps(cfg: DemoConfig, clock: _Clock, preview_cm: Any) -> DemoResult:
    from inference.live import LiveConfig, run_live
    from inference.outputs import CsvConfig, CsvWriter, LiveFrame
    from sync.replay import SessionReplay

    enrolled = _enroll(cfg)
    clock.eta("1/6 enroll", "enroll")
    takes, held_out, recorded = _record(cfg)
    clock.eta("2/6 record", "record")
    stale = recorded | {t for t in takes if t.parent.name in enrolled}
    accuracy, _ = _label(cfg, takes, stale)
    clock.eta("3/6 label", "label")
    data = _dataset(cfg, takes)
    clock.eta("4/6 dataset", "dataset")
    model = _train(cfg, data, clock)
    clock.eta("5/6 train", "train")

    csv = cfg.out_dir / "demo_live.csv"
    csv_tmp = _partial(csv)
    cfg_live = LiveConfig(model_path=model, threads=1, read_timeout_s=5.0, replay=True)
    fps = round(cfg.rgb_fps)
    preview_url = None if preview_cm is None else preview_cm.url
    _say("6/6 live", f"replaying the held-out subject's take {held_out} through the live path "
         f"at {cfg.replay_speed:g}x real time")  # fmt: skip
    if preview_url:
        _say("6/6 live", f"open the preview page: {preview_url}")
    frames: list[LiveFrame] = []
    try:
        with CsvWriter(CsvConfig(csv_tmp, fps=fps)) as writer:
            with SessionReplay(held_out, speed=cfg.replay_speed) as replay:
                stats = run_live(
                    cfg_live,
                    replay.camera,
                    replay.microphone,
                    [writer],
                    preview=preview_cm,
                    on_frame=frames.append,
                    status=lambda line: _say("6/6 live", line),
                )
    except BaseException:
        csv_tmp.unlink(missing_ok=True)
        raise
    _replace(csv_tmp, csv)
    for line in stats.summary_lines():
        _say("6/6 live", line)
    live = live_accuracy(frames, held_out)
    _say("6/6 live", f"the network on the held-out subject (never enrolled, labelled or "
         f"trained on), {live.frames} frames against the sim's truth: jawOpen MAE "
         f"{live.jaw_mae:.3f}, correlation {live.jaw_r:.2f}; MAE {live.speech_mae:.3f} over "
         f"the 31 speech controls (all zeros, a still face, would give jawOpen "
         f"{live.zero_jaw_mae:.3f})")  # fmt: skip
    _say("done", f"in {clock.elapsed_s():.0f} s. Where to look:")
    print(f"  rigs:           {cfg.out_dir / 'takes'}/SUBJECT/rig.npz (enroll.log: the fit)")
    print(f"  takes:          {cfg.out_dir / 'takes'} (open a .mcap in Foxglove)")
    print(f"  labels:         TAKE.labels.mcap beside each training take: MAE {accuracy.mae:.3f}"
          f" over the 52, jawOpen {accuracy.jaw_mae:.3f} against the sim's truth")  # fmt: skip
    print(f"  dataset:        {data}")
    print(f"  training run:   {cfg.out_dir / 'run'} (losses.png)")
    print(f"  model:          {model}")
    print(f"  live CSV:       {csv} (Live Link Face layout)")
    if preview_url:
        print(f"  preview page:   {preview_url} (served while the replay ran; run "
              f"`avrig replay {held_out} --model {model} --preview 8080` to see it again)")  # fmt: skip
    sys.stdout.flush()
    return DemoResult(cfg.out_dir, model, held_out, csv, preview_url, accuracy, live, stats)
