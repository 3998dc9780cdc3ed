"""Training throughput of the paper's network on the CPU (samples/s), variants side by side.

    python bench/bench_train.py [--threads 2] [--batch 32] [--steps 6] [--profile] [--compile] [--learn 0]

A sample is one clip of 2 consecutive frames (the network runs on both), so frames/s is twice
clips/s. Variants: eager NCHW with the for-loop Adam, channels_last, fused Adam, both (the default),
``torch.set_float32_matmul_precision("medium")`` and, with ``--compile``, torch.compile
(inductor works offline here but compiles for minutes). ``--profile`` prints the top operators of
one eager step (torch.profiler). ``--learn N`` also trains N steps on synthetic subjects and
prints the held-out subject's jawOpen error with audio only, video only and both, against
predicting the mean. Figures depend on how busy the machine's cores are: it prints the load.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from fitting.arkit import INDEX
from inference.shards import ClipDataset, ShardSet, make_synthetic_shards
from inference.train import TrainConfig, Trainer, evaluate, load_model, train


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--steps", type=int, default=6)
    p.add_argument("--profile", action="store_true")
    p.add_argument("--compile", action="store_true", help="also torch.compile (minutes to compile)")
    p.add_argument("--learn", type=int, default=0, help="also train this many steps and evaluate")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    print(f"torch {torch.__version__}, {a.threads} threads, batch {a.batch} clips x 2 frames, "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        data = make_synthetic_shards(Path(tmp) / "data", n_subjects=4, n_frames=300, seed=0)

        def trainer(name: str, **kw) -> Trainer:
            cfg = TrainConfig(data, Path(tmp) / name, batch_size=a.batch, num_threads=a.threads,
                              audio_drop=0.2, video_drop=0.2, progress=False, **kw)  # fmt: skip
            return Trainer(cfg)

        # Variants step in turn (round robin) and the median step time counts, so a change
        # in the machine's load hits them all alike.
        variants: dict[str, Trainer] = {
            "eager (NCHW, Adam for-loop)": trainer("eager", channels_last=False, fused_adam=False),
            "channels_last": trainer("cl", channels_last=True, fused_adam=False),
            "fused Adam": trainer("fused", channels_last=False, fused_adam=True),
            "channels_last + fused (default)": trainer("default"),
        }
        if a.compile:
            tr = trainer("compiled")
            try:
                t0 = time.perf_counter()
                tr.model = torch.compile(tr.net)
                tr.train_step()
                print(f"torch.compile: first step (compiling) {time.perf_counter() - t0:.0f} s")
                variants["default + torch.compile"] = tr
            except Exception as e:  # inductor needs a working C++ toolchain
                print(f"torch.compile failed: {type(e).__name__}: {str(e).splitlines()[0][:200]}")
        times: dict[str, list[float]] = {k: [] for k in variants}
        cpu: dict[str, list[float]] = {k: [] for k in variants}
        for tr in variants.values():
            tr.train_step()  # warm-up
        for _ in range(a.steps):
            for name, tr in variants.items():
                t0, c0 = time.perf_counter(), time.process_time()
                tr.train_step()
                times[name].append(time.perf_counter() - t0)
                cpu[name].append(time.process_time() - c0)
        torch.set_float32_matmul_precision("medium")
        tr = variants["channels_last + fused (default)"]
        name = "default + matmul precision medium"
        times[name], cpu[name] = [], []
        for _ in range(a.steps):
            t0, c0 = time.perf_counter(), time.process_time()
            tr.train_step()
            times[name].append(time.perf_counter() - t0)
            cpu[name].append(time.process_time() - c0)
        torch.set_float32_matmul_precision("highest")
        # CPU time (all threads of this process) is less sensitive to other processes sharing
        # the cores than wall time; clips per CPU-second x threads is what dedicated cores
        # would give with perfect scaling (OpenMP spin-waits count as CPU time: conservative).
        print(
            f"\n{'variant':<36}{'s/step':>8}{'clips/s':>9}{'frames/s':>10}{'clips/s, dedicated':>20}"
        )
        for name, ts in times.items():
            step_s, cpu_s = float(np.median(ts)), float(np.median(cpu[name]))
            dedicated = a.batch / cpu_s * a.threads
            print(
                f"{name:<36}{step_s:>8.3f}{a.batch / step_s:>9.1f}{2 * a.batch / step_s:>10.1f}{dedicated:>20.1f}"
            )
        print(f"load average after: {os.getloadavg()[0]:.1f}")

        if a.profile:
            from torch.profiler import ProfilerActivity, profile

            tr = trainer("profile")
            tr.train_step()
            with profile(activities=[ProfilerActivity.CPU]) as prof:
                tr.train_step()
            print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=12))

        if a.learn:
            cfg = TrainConfig(data, Path(tmp) / "learn", audio_drop=0.2, video_drop=0.2, steps=a.learn,
                              batch_size=a.batch, num_threads=a.threads, log_every=max(1, a.learn // 20),
                              checkpoint_every=a.learn, held_out_subjects=("synth-03",))  # fmt: skip
            t0 = time.perf_counter()
            r = train(cfg)
            print(f"\ntrained {a.learn} steps in {time.perf_counter() - t0:.0f} s; loss "
                  f"{r.history[0]['loss']:.4f} -> {r.history[-1]['loss']:.4f}")  # fmt: skip
            net, norm, _ = load_model(r.checkpoint)
            test = ClipDataset(ShardSet(data), subjects=["synth-03"])
            jaw = test.batch(np.arange(len(test))).blendshapes[:, 0, INDEX["jawOpen"]]
            print(f"held-out jawOpen MAE: mean predictor {np.abs(jaw - jaw.mean()).mean():.3f}")
            for label, au, vi in (
                ("audio+video", True, True),
                ("audio only", True, False),
                ("video only", False, True),
            ):
                e = evaluate(net, norm, test, audio=au, video=vi)
                print(f"  {label:<12} jawOpen {e['per_blendshape_mae'][INDEX['jawOpen']]:.3f}  "
                      f"all 52 {e['blendshapes_mae']:.3f}  landmarks {e['landmarks_mae']:.4f}")  # fmt: skip


if __name__ == "__main__":
    main()
