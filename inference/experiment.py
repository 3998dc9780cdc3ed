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
   audio dropout 0.25, 0.4, 0.5 (video dropout 0.5 wherever audio is dropped; with 0.5 + 0.5
   every clip loses one input); causal audiovisual with 0.4 / 0.5. Same steps, batch, lr and
   seed.
4. **Evaluation** (``inference.evaluate``) of each on the held-out subjects, and per held-out
   utterance the comparison of each audiovisual system against the video-only one on the lip
   error (wins, ties within ``tie_rel``, losses), clean and challenging video apart.
5. **Report**: ``OUT/report.md``, ``OUT/report.json`` and ``OUT/report.png`` (OpenCV drawing).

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
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from capture.errors import ConfigError

CHALLENGING = ("noisy", "dark", "blur", "occluded")
VOICES = ("kal", "slt")


@dataclass(frozen=True)
class System:
    """One trained system of the experiment."""

    name: str
    video_only: bool = False
    audio_drop: float = 0.0
    video_drop: float = 0.0
    context: str = "noncausal"


SYSTEMS: tuple[System, ...] = (
    System("video-only", video_only=True),
    System("av"),
    System("av-drop0.25", audio_drop=0.25, video_drop=0.5),
    System("av-drop0.4", audio_drop=0.4, video_drop=0.5),
    System("av-drop0.5", audio_drop=0.5, video_drop=0.5),
    System("av-causal-drop0.4", audio_drop=0.4, video_drop=0.5, context="causal"),
    System("av-causal-drop0.5", audio_drop=0.5, video_drop=0.5, context="causal"),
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
        lr: Adam's learning rate, the paper's 1e-4 (5e-4 made every audiovisual model's
            speech head saturate within 120 steps, see docs/experiments.md).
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
    n_train: int = 4
    n_held_out: int = 2
    take_seconds: float = 15.0
    steps: int = 150
    batch_size: int = 32
    lr: float = 1e-4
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
        if not 2.0 <= self.take_seconds <= 600.0:
            raise ConfigError(f"take_seconds must be within 2..600, got {self.take_seconds}")
        if self.steps < 1 or self.batch_size < 1 or self.threads < 1:
            raise ConfigError("steps, batch_size and threads must be >= 1")
        if not 0.0 <= self.tie_rel < 1.0:
            raise ConfigError(f"tie_rel must be in [0, 1), got {self.tie_rel}")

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


def train_system(
    cfg: ExperimentConfig, system: System, data_dir: Path, held_out: Sequence[str]
) -> Path:
    """Train (or resume) one system into ``OUT/runs/NAME`` and export its model."""
    from inference.export import export_checkpoint
    from inference.train import TrainConfig, train

    run = cfg.out_dir / "runs" / system.name
    tc = TrainConfig(
        data_dir=data_dir,
        out_dir=run,
        audio_drop=system.audio_drop,
        video_drop=system.video_drop,
        context=system.context,
        video_only=system.video_only,
        steps=cfg.steps,
        batch_size=cfg.batch_size,
        lr=cfg.lr,
        seed=cfg.seed,
        num_threads=cfg.threads,
        checkpoint_every=max(cfg.steps // 4, 1),
        held_out_subjects=tuple(held_out),
        progress=cfg.progress,
    )
    t0 = time.perf_counter()
    result = train(tc)
    assert result.checkpoint is not None
    export_checkpoint(result.checkpoint, run / "model.onnx")
    _log(
        f"trained {system.name}: {result.steps} steps, loss {result.final_loss:.4g}, "
        f"{result.frames_per_s:.0f} frames/s, {time.perf_counter() - t0:.0f} s"
    )
    return run


def summarise(
    cfg: ExperimentConfig, evals: dict[str, dict[str, Any]], timings: dict[str, float]
) -> dict[str, Any]:
    """The report's numbers from the evaluations of every system."""
    from inference.evaluate import compare_utterances

    base = evals[BASELINE]["modes"]["av"]
    out: dict[str, Any] = {
        "config": {k: str(v) if isinstance(v, Path) else v for k, v in asdict(cfg).items()},
        "timings_s": timings,
        "systems": {},
    }
    for name, ev in evals.items():
        av = ev["modes"]["av"]
        row: dict[str, Any] = {
            "speech_mae": av["speech_mae"],
            "other_mae": av["other_mae"],
            "closure_hit_rate": {g: av["lip_closure"][g]["hit_rate"] for g in av["lip_closure"]},
            "closure_mean_gap": {g: av["lip_closure"][g]["mean_gap"] for g in av["lip_closure"]},
            "false_closure_rate": {
                g: av["lip_closure"][g]["false_closure_rate"] for g in av["lip_closure"]
            },
            "jaw_av": av["jaw"],
        }
        if "audio" in ev["modes"]:
            row["jaw_audio_only"] = ev["modes"]["audio"]["jaw"]
            row["jaw_video_only_input"] = ev["modes"]["video"]["jaw"]
            row["speech_mae_audio_only"] = ev["modes"]["audio"]["speech_mae"]
            row["speech_mae_video_only_input"] = ev["modes"]["video"]["speech_mae"]
        if name != BASELINE:
            row["vs_video_only"] = compare_utterances(
                av["utterances"], base["utterances"], tie_rel=cfg.tie_rel
            )
        out["systems"][name] = row
    sys_ = out["systems"]
    acc: dict[str, Any] = {}
    if "av" in sys_ and "jaw_audio_only" in sys_["av"]:
        e0 = sys_["av"]["jaw_audio_only"]["energy_ratio"]
        drops = {n: r["jaw_audio_only"]["energy_ratio"] for n, r in sys_.items()
                 if n.startswith("av-drop")}  # fmt: skip
        acc["audio_only_energy_ratio_no_dropout"] = e0
        acc["audio_only_energy_ratio_dropout"] = drops
        acc["energy_ratio_rises_with_dropout"] = bool(drops) and all(v > e0 for v in drops.values())
    ch_base = sys_[BASELINE]["closure_hit_rate"].get("challenging")
    best = {n: r["closure_hit_rate"].get("challenging") for n, r in sys_.items() if n != BASELINE}
    if ch_base is not None and best:
        acc["challenging_closure_hit_rate_video_only"] = ch_base
        acc["challenging_closure_hit_rate"] = best
        acc["av_beats_video_only_on_challenging_closures"] = {
            n: bool(v is not None and v > ch_base) for n, v in best.items()
        }
        # A model that closes the lips everywhere hits every closure: the balanced score
        # (hit rate minus false-closure rate, Youden's J) is the one that cannot be gamed.
        j = {n: r["closure_hit_rate"].get("challenging", float("nan"))
             - r["false_closure_rate"].get("challenging", float("nan"))
             for n, r in sys_.items()}  # fmt: skip
        acc["challenging_closure_balanced"] = j
        acc["av_beats_video_only_on_challenging_closures_balanced"] = {
            n: bool(np.isfinite(v) and v > j[BASELINE]) for n, v in j.items() if n != BASELINE
        }
    out["acceptance"] = acc
    return out


def _fmt(v: Any, p: int = 3) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-"
    return f"{v:.{p}f}" if isinstance(v, float) else str(v)


def format_report(rep: dict[str, Any], command: str) -> str:
    """``report.md``: the setting, the comparison table, Figure 2's measure, acceptance."""
    c = rep["config"]
    lines = [
        "# The paper's experiment on simulated subjects",
        "",
        f"Command: `{command}`",
        "",
        f"{c['n_train']} training + {c['n_held_out']} held-out simulated subjects, a clean and a "
        f"challenging take each ({c['take_seconds']} s, {c['rgb_fps']} fps), targets = the "
        f"simulator's ground truth (labels source `sim-truth`, not the labeller); "
        f"{c['steps']} steps of {c['batch_size']} clips per system, Adam lr {c['lr']}, "
        f"seed {c['seed']}. "
        f"Held-out subjects only. Time spent (all invocations): "
        + ", ".join(f"{k} {v:.0f} s" for k, v in rep["timings_s"].items())
        + ".",
        "",
        "## Per held-out utterance: audiovisual system vs video-only (lower lip error wins)",
        "",
        f"Lip error = MAE over the 31 speech controls; ties within {100 * c['tie_rel']:.0f} % "
        "of the two errors' mean. Counterpart of the paper's Figures 3 and 4 (51 % vs 18 % "
        "preference for audiovisual before dropout).",
        "",
        "| system | clean: wins / ties / losses | challenging: wins / ties / losses | all |",
        "|---|---|---|---|",
    ]
    for name, r in rep["systems"].items():
        if "vs_video_only" not in r:
            continue
        cells = []
        for g in ("clean", "challenging", "all"):
            t = r["vs_video_only"].get(g)
            cells.append(
                "-" if t is None else
                f"{100 * t['wins_frac']:.0f} % / {100 * t['ties_frac']:.0f} % / "
                f"{100 * t['losses_frac']:.0f} % (n={t['n']})"
            )  # fmt: skip
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "## Errors, lip closures and the jaw (held-out subjects)",
        "",
        "Closure hit = predicted lips closed (`jawOpen - mouthClose <= 0.02`) on frames of a "
        "/p b m/ (shifted by the lead) where the truth's lips are closed. Jaw: jawOpen against "
        "the truth, each take's mean removed; energy ratio = var(pred) / var(truth) (the "
        "paper's Figure 2: audio-only output of a model trained without dropout is flat).",
        "",
        "| system | speech MAE | other MAE | closure hit clean | closure hit challenging "
        "| false closures challenging "
        "| jaw r (av) | jaw r (audio only) | jaw energy ratio (audio only) "
        "| jaw energy ratio (video only) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in rep["systems"].items():
        hr = r["closure_hit_rate"]
        ja = r.get("jaw_audio_only", {})
        jv = r.get("jaw_video_only_input", {})
        lines.append(
            f"| {name} | {_fmt(r['speech_mae'], 4)} | {_fmt(r['other_mae'], 4)} | "
            f"{_fmt(hr.get('clean'))} | {_fmt(hr.get('challenging'))} | "
            f"{_fmt(r['false_closure_rate'].get('challenging'))} | "
            f"{_fmt(r['jaw_av']['corr'])} | {_fmt(ja.get('corr'))} | "
            f"{_fmt(ja.get('energy_ratio'))} | {_fmt(jv.get('energy_ratio'))} |"
        )
    acc = rep["acceptance"]
    lines += ["", "## The issue's acceptance, as measured", ""]
    if "energy_ratio_rises_with_dropout" in acc:
        lines.append(
            f"- Audio-only jawOpen energy ratio: {_fmt(acc['audio_only_energy_ratio_no_dropout'])} "
            "without dropout; with dropout "
            + ", ".join(f"{k} {_fmt(v)}" for k, v in acc["audio_only_energy_ratio_dropout"].items())
            + f". Rises with dropout: **{acc['energy_ratio_rises_with_dropout']}**."
        )
    if "av_beats_video_only_on_challenging_closures" in acc:
        lines.append(
            f"- Lip-closure hit rate under challenging video: video-only "
            f"{_fmt(acc['challenging_closure_hit_rate_video_only'])}; "
            + ", ".join(
                f"{k} {_fmt(v)} ({'beats' if acc['av_beats_video_only_on_challenging_closures'][k] else 'does not beat'})"
                for k, v in acc["challenging_closure_hit_rate"].items()
            )
            + "."
        )
    if "challenging_closure_balanced" in acc:
        jb = acc["challenging_closure_balanced"]
        lines.append(
            "- The same, balanced (hit rate minus false-closure rate, which a model closing the "
            f"lips everywhere cannot game): video-only {_fmt(jb[BASELINE])}; "
            + ", ".join(
                f"{k} {_fmt(v)} ({'beats' if acc['av_beats_video_only_on_challenging_closures_balanced'][k] else 'does not beat'})"
                for k, v in jb.items()
                if k != BASELINE
            )
            + "."
        )
    lines += ["", "![report](report.png)", ""]
    return "\n".join(lines)


def draw_report(rep: dict[str, Any], path: Path) -> Path:
    """Two panels drawn with OpenCV: audio-only jaw energy ratio per system (Figure 2's
    measure) and wins/ties/losses against video-only on challenging video (Figures 3-4)."""
    import cv2

    names = [n for n in rep["systems"] if n != BASELINE]
    w, h = 1080, 420
    img = np.full((h, w, 3), 255, np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    black = (0, 0, 0)

    def panel(x0: int, title: str) -> tuple[int, int, int, int]:
        left, top, pw, ph = x0 + 50, 40, 420, 260
        cv2.putText(img, title, (x0 + 10, 22), font, 0.5, black, 1, cv2.LINE_AA)
        cv2.rectangle(img, (left, top), (left + pw, top + ph), black, 1)
        return left, top, pw, ph

    # Panel 1: energy ratio (0 .. max(1.2, data)).
    left, top, pw, ph = panel(0, "audio-only jawOpen energy ratio var(pred)/var(truth)")
    vals = [
        rep["systems"][n].get("jaw_audio_only", {}).get("energy_ratio", float("nan")) for n in names
    ]
    finite = [v for v in vals if np.isfinite(v)]
    vmax = max([1.2, *finite]) if finite else 1.2
    for v in (0.0, 0.5, 1.0):
        y = int(top + ph - v / vmax * ph)
        cv2.line(img, (left, y), (left + pw, y), (220, 220, 220), 1)
        cv2.putText(img, f"{v:.1f}", (left - 35, y + 4), font, 0.4, black, 1, cv2.LINE_AA)
    bw = pw // max(len(names), 1)
    for i, (n, v) in enumerate(zip(names, vals, strict=True)):
        x = left + i * bw + 6
        if np.isfinite(v):
            y = int(top + ph - min(v, vmax) / vmax * ph)
            cv2.rectangle(img, (x, y), (x + bw - 12, top + ph), (200, 120, 40), -1)
        _vertical_label(img, n, x + 2, top + ph + 8)
    # Panel 2: stacked wins/ties/losses on challenging video.
    left, top, pw, ph = panel(500, "vs video-only, challenging video: win / tie / loss")
    colours = ((60, 170, 60), (180, 180, 180), (60, 60, 210))
    for i, n in enumerate(names):
        t = rep["systems"][n].get("vs_video_only", {}).get("challenging")
        x = left + i * bw + 6
        if t is not None:
            y = top + ph
            for k, col in zip(("wins_frac", "ties_frac", "losses_frac"), colours, strict=True):
                hh = round(t[k] * ph)
                cv2.rectangle(img, (x, y - hh), (x + bw - 12, y), col, -1)
                y -= hh
        _vertical_label(img, n, x + 2, top + ph + 8)
    for j, (lab, col) in enumerate(zip(("win", "tie", "loss"), colours, strict=True)):
        cv2.rectangle(
            img, (left + pw + 10, top + 20 * j), (left + pw + 22, top + 20 * j + 12), col, -1
        )
        cv2.putText(img, lab, (left + pw + 26, top + 20 * j + 11), font, 0.4, black, 1, cv2.LINE_AA)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img)
    return path


def _vertical_label(img: Any, text: str, x: int, y: int) -> None:
    import cv2

    tw = 8 * len(text) + 4
    patch = np.full((14, tw, 3), 255, np.uint8)
    cv2.putText(patch, text, (1, 11), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
    rot = np.ascontiguousarray(np.rot90(patch, -1))
    hh, ww = rot.shape[:2]
    hh = min(hh, img.shape[0] - y)
    ww = min(ww, img.shape[1] - x)
    if hh > 0 and ww > 0:
        img[y : y + hh, x : x + ww] = np.minimum(img[y : y + hh, x : x + ww], rot[:hh, :ww])


def run_experiment(
    cfg: ExperimentConfig, record_take: RecordTake, *, command: str = "avrig experiment paper"
) -> dict[str, Any]:
    """Record, build, train, evaluate, report; returns the report's dict.

    Raises:
        inference.dataset.DatasetError: a recorded take the dataset cannot use (e.g. no face).
        ConfigError: see :class:`ExperimentConfig`.
    """
    from inference.dataset import DatasetConfig, build_dataset
    from inference.evaluate import evaluate_run, load_eval_data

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
    rep = summarise(cfg, evals, timings)
    rep["load_average_1min"] = os.getloadavg()[0]
    (out / "report.json").write_text(json.dumps(rep, indent=1))
    draw_report(rep, out / "report.png")
    (out / "report.md").write_text(format_report(rep, command))
    return rep


# A few-minute smoke version (tests/sim/test_experiment_smoke.py, `--quick`): it runs the
# whole pipeline; its figures mean nothing (a few steps of training).
QUICK: dict[str, Any] = dict(
    n_train=1, n_held_out=1, take_seconds=4.0, steps=4, batch_size=8,
    systems=("video-only", "av", "av-drop0.4"),
)  # fmt: skip
