"""What the paper experiment costs per stage on this machine, and the default run it implies.

    python bench/bench_experiment.py [--seconds 4] [--steps 6] [--batch 32] [--threads 2]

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
from pathlib import Path

from avrig.commands.experiment import record_sim_take
from inference.dataset import DatasetConfig, build_dataset
from inference.evaluate import evaluate_run, load_eval_data
from inference.experiment import SYSTEMS, ExperimentConfig, train_system


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--seconds", type=float, default=4.0, help="length of each benchmark take")
    p.add_argument("--steps", type=int, default=6)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args()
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
        clips_per_s = a.steps * a.batch / train_s
        print(f"train: {clips_per_s:.1f} clips/s ({2 * clips_per_s:.1f} frames/s), batch {a.batch}, "
              f"including the start-up and the export")  # fmt: skip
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
        "train": len(d.systems) * d.steps * d.batch_size / clips_per_s,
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
