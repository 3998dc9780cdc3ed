"""What the paper experiment costs per stage on this machine, and the default run it implies.

    python bench/bench_experiment.py [--seconds 4] [--steps 6] [--batch 32] [--threads 2]
    python bench/bench_experiment.py --probe DS

``--probe DS`` (no training): how much of the jaw the audio windows of a built dataset carry,
by ridge regression (the best linear read-out, fitted on the training subjects, scored on the
held-out ones): the non-causal window (rows 0..20), the causal one (rows 0..10), the causal
one moved ``k`` frames later (rows k..10+k, the sound of a mouth shape that leads it by
``k`` x 10 ms), and jawOpen's own autocorrelation at the sim's lip lead. A causal window that
reads the jaw far worse than the non-causal one is the lead, not a broken network.

``--inspect RUN --probe DS``: a trained run on the held-out frames of DS: per branch the
embedding's mean, max and dead units (zero on every frame), and the spread of each branch's
share of the jawOpen logit (``W_video . v`` and ``W_audio . a`` of the speech head), so a
branch that learnt nothing shows as a flat share.

Measures, each on a small piece of the real pipeline: recording a sim take (virtual pacing,
the experiment's 30 fps camera), wall and CPU seconds per second of take; building the
dataset (face tracking, log-mel windows), ms per frame; training (``inference.train``, batch
``--batch``), clips/s; evaluation (three input modes), frames/s. Then projects the default
``avrig experiment paper`` (``ExperimentConfig()``) from them. Figures depend on how busy the
cores are: the load average is printed with them.
"""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from avrig.commands.experiment import record_sim_take
from inference.dataset import DatasetConfig, build_dataset
from inference.evaluate import evaluate_run, load_eval_data
from inference.experiment import (
    SYSTEMS,
    VAL_POINTS,
    ExperimentConfig,
    train_system,
    validation_clips,
    validation_row,
)
from inference.train import TrainConfig, Trainer


def cfg_train(cfg: ExperimentConfig, run: Path) -> TrainConfig:
    """A trainer config on the run just trained (it resumes there: the validation pass then
    runs on the trained weights)."""
    return TrainConfig(data_dir=run.parent.parent / "ds", out_dir=run, steps=cfg.steps,
                       batch_size=cfg.batch_size, lr=cfg.lr, seed=cfg.seed,
                       num_threads=cfg.threads, held_out_subjects=(cfg.subjects[1][0],),
                       progress=False)  # fmt: skip


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _ridge_probe(x_tr, y_tr, x_te, y_te, take_te, lam: float = 10.0) -> tuple[float, float]:
    """(r, energy ratio) on the held-out rows of a ridge read-out, each take's mean removed."""
    import numpy as np

    from inference.evaluate import jaw_stats

    mu, sd = x_tr.mean(0), x_tr.std(0) + 1e-6
    a, b = (x_tr - mu) / sd, (x_te - mu) / sd
    a1 = np.hstack([a, np.ones((a.shape[0], 1))])
    w = np.linalg.solve(a1.T @ a1 + lam * np.eye(a1.shape[1]), a1.T @ y_tr)
    pred = np.hstack([b, np.ones((b.shape[0], 1))]) @ w
    s = jaw_stats(pred, y_te, take_te)
    return s["corr"], s["energy_ratio"]


def probe(data_dir: Path) -> None:
    import json

    import numpy as np

    from fitting.arkit import INDEX
    from inference.shards import ShardSet

    shards = ShardSet(data_dir)
    held = json.loads((data_dir / "dataset.json").read_text())["split"]["held_out"]
    subj = shards.column("subject")
    ok = (shards.column("valid") & 1) > 0
    held_ids = [shards.subjects.index(h) for h in held]
    tr = np.flatnonzero(ok & ~np.isin(subj, held_ids))
    te = np.flatnonzero(ok & np.isin(subj, held_ids))
    mel_tr = shards.gather("logmel", tr).astype(np.float64)
    mel_te = shards.gather("logmel", te).astype(np.float64)
    jaw = INDEX["jawOpen"]
    y_tr = shards.gather("blendshapes", tr)[:, jaw].astype(np.float64)
    y_te = shards.gather("blendshapes", te)[:, jaw].astype(np.float64)
    take_te = shards.column("take")[te]
    print(f"probe {data_dir}: {tr.size} training rows, {te.size} held-out rows ({', '.join(held)})")
    windows = {"non-causal rows 0..20": (0, 21), "causal rows 0..10": (0, 11)}
    for k in (4, 8, 10):
        windows[f"causal moved {k} frames, rows {k}..{10 + k}"] = (k, 11 + k)
    for name, (a, b) in windows.items():
        r, e = _ridge_probe(mel_tr[:, a:b].reshape(tr.size, -1), y_tr,
                            mel_te[:, a:b].reshape(te.size, -1), y_te, take_te)  # fmt: skip
        print(f"  jawOpen from {name:<34} r {r:6.3f}  energy ratio {e:5.3f}")
    # consecutive rows of a take are consecutive video frames (the shard order)
    t_all = shards.column("take")[te]
    for lag in (1, 3, 8):
        same = (t_all[lag:] == t_all[:-lag]) & (te[lag:] - te[:-lag] == lag)
        r = np.corrcoef(y_te[lag:][same], y_te[:-lag][same])[0, 1]
        print(
            f"  jawOpen autocorrelation at {lag} video frames ({lag} x 33 ms at 30 fps): r {r:.3f}"
        )


def inspect_run(run: Path, data_dir: Path) -> None:
    import json

    import numpy as np
    import torch

    from fitting.arkit import INDEX, SPEECH_INDICES
    from inference.evaluate import TorchModel, load_eval_data
    from inference.train import latest_checkpoint

    held = json.loads((data_dir / "dataset.json").read_text())["split"]["held_out"]
    data = load_eval_data(data_dir, held)
    ckpt = latest_checkpoint(run)
    assert ckpt is not None, f"no checkpoint in {run}"
    model = TorchModel(ckpt)
    net, t = model.net, model.audio_frames
    crop = torch.from_numpy(data.crop.astype(np.float32) / 255.0)[:, None]
    mel = torch.from_numpy(model.norm.apply(data.logmel[:, :t]))[:, None]
    with torch.no_grad():
        v = net.video((crop - net.crop_mean) / net.crop_std)
        a = net.audio(mel) if net.audio is not None else None
        w = net.speech_head.weight
        k = list(SPEECH_INDICES).index(INDEX["jawOpen"])
        share_v = v @ w[k, :256]
        print(f"inspect {run} ({ckpt.name}) on {data.rows.size} held-out frames")
        for name, e in (("video", v), ("audio", a)):
            if e is None:
                continue
            dead = int((e.amax(0) <= 0).sum())
            print(f"  {name} embedding: mean {float(e.mean()):.3f} max {float(e.max()):.3f} "
                  f"dead units {dead}/{e.shape[1]}")  # fmt: skip
        print(f"  jawOpen logit: bias {float(net.speech_head.bias[k]):.3f}, "
              f"video share std {float(share_v.std()):.4f}", end="")  # fmt: skip
        if a is not None:
            share_a = a @ w[k, 256:]
            print(f", audio share std {float(share_a.std()):.4f}", end="")
        print()


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--probe", type=Path, default=None, help="a built dataset: linear audio probes")
    p.add_argument("--inspect", type=Path, default=None, help="a trained run (with --probe DS)")
    p.add_argument("--seconds", type=float, default=4.0, help="length of each benchmark take")
    p.add_argument("--steps", type=int, default=6)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args()
    if a.inspect is not None:
        if a.probe is None:
            p.error("--inspect RUN needs --probe DS (the dataset it was trained on)")
        inspect_run(a.inspect, a.probe)
        return
    if a.probe is not None:
        probe(a.probe)
        return
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        cfg = ExperimentConfig(
            out_dir=root, n_train=1, n_held_out=1, take_seconds=a.seconds, steps=a.steps,
            batch_size=a.batch, threads=a.threads, progress=False,
        )  # fmt: skip
        takes = []
        rec_wall = rec_cpu = 0.0
        for spec in cfg.takes()[::2][:2]:  # a clean take of each subject
            conf = root / f"{spec.subject}.toml"
            conf.write_text(spec.sim_config_toml())
            t0, c0 = time.perf_counter(), _cpu_s()
            takes.append(record_sim_take(spec, conf, root / "takes", root / "cache"))
            rec_wall += time.perf_counter() - t0
            rec_cpu += _cpu_s() - c0
        take_s = 2 * a.seconds
        print(f"record: {rec_wall / take_s:.2f} s wall, {rec_cpu / take_s:.2f} s CPU per take-second "
              f"({cfg.rgb_fps:.0f} fps, incl. speech synthesis)")  # fmt: skip
        t0 = time.perf_counter()
        s = build_dataset(
            DatasetConfig(
                takes=tuple(takes),
                out_dir=root / "ds",
                targets="truth",
                holdout=(cfg.subjects[1][0],),
                progress=False,
            )
        )
        ds_ms = 1000 * (time.perf_counter() - t0) / max(s.n_frames, 1)
        print(f"dataset: {ds_ms:.1f} ms per frame ({s.n_frames} frames)")
        t0 = time.perf_counter()
        run = train_system(cfg, SYSTEMS[1], root / "ds", s.held_out_subjects)
        train_s = time.perf_counter() - t0
        # The validation curve's passes (VAL_POINTS + 1 per system, whatever the steps) are
        # timed apart so the projection does not scale them with the steps.
        trainer = Trainer(replace(cfg_train(cfg, run), steps=a.steps))
        batch = validation_clips(root / "ds", s.held_out_subjects, "noncausal")
        t1 = time.perf_counter()
        validation_row(trainer, batch)
        val_s = time.perf_counter() - t1
        n_val = min(VAL_POINTS, a.steps) + 1
        clips_per_s = a.steps * a.batch / max(train_s - n_val * val_s, 1e-9)
        print(f"train: {clips_per_s:.1f} clips/s ({2 * clips_per_s:.1f} frames/s), batch {a.batch}, "
              f"including the start-up and the export; validation pass {val_s:.1f} s "
              f"({batch.crop.shape[0]} clips, three input modes)")  # fmt: skip
        data = load_eval_data(root / "ds", s.held_out_subjects)
        t0 = time.perf_counter()
        evaluate_run(run, root / "ds", data=data, threads=a.threads)
        ev_fps = 3 * data.rows.size / (time.perf_counter() - t0)
        print(f"eval: {ev_fps:.0f} frames/s (three input modes)")
    d = ExperimentConfig(out_dir=Path("."))
    n_take_s = 2 * (d.n_train + d.n_held_out) * d.take_seconds
    frames = n_take_s * d.rgb_fps
    held_frames = frames * d.n_held_out / (d.n_train + d.n_held_out)
    parts = {
        "record": n_take_s * rec_wall / take_s,
        "dataset": frames * ds_ms / 1000,
        "train": len(d.systems) * (d.steps * d.batch_size / clips_per_s + (VAL_POINTS + 1) * val_s),
        "eval": len(d.systems) * 3 * held_frames / ev_fps,
    }
    print(
        f"default experiment ({d.n_train}+{d.n_held_out} subjects, {n_take_s:.0f} s of takes, "
        f"{len(d.systems)} systems x {d.steps} steps x {d.batch_size}): projected "
        + ", ".join(f"{k} {v / 60:.1f} min" for k, v in parts.items())
        + f"; total {sum(parts.values()) / 60:.1f} min at this load "
        f"(load average now {os.getloadavg()[0]:.1f})"
    )


if __name__ == "__main__":
    main()
