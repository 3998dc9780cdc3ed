"""Batch-1 latency of the network: torch eager vs ONNX Runtime fp32 vs static int8, one run.

    python bench/bench_onnx.py [--threads 2] [--runs 300] [--context noncausal] [--checkpoint CKPT]

Without a checkpoint it uses a randomly initialised network (latency does not depend on the
weights; the int8 accuracy figure then only says how far quantisation moves the outputs).
Calibration: 64 synthetic frames. Prints p50/p99 in ms and the int8-vs-fp32 output error.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from inference.export import export_onnx, quantize_int8
from inference.features import NormStats
from inference.model import AVNet, NetConfig
from inference.runtime import OnnxModel
from inference.shards import ShardSet, make_synthetic_shards
from inference.train import load_model


def timed(fn, runs: int, warmup: int = 20) -> tuple[float, float]:
    for _ in range(warmup):
        fn()
    t = np.empty(runs)
    for i in range(runs):
        t0 = time.perf_counter()
        fn()
        t[i] = time.perf_counter() - t0
    return float(np.percentile(t, 50) * 1e3), float(np.percentile(t, 99) * 1e3)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--runs", type=int, default=300)
    p.add_argument("--context", default="noncausal")
    p.add_argument("--checkpoint", type=Path)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    with tempfile.TemporaryDirectory() as tmp:
        data = ShardSet(
            make_synthetic_shards(Path(tmp) / "data", n_subjects=2, n_frames=64, seed=0)
        )
        if a.checkpoint:
            net, norm, _ = load_model(a.checkpoint)
        else:
            torch.manual_seed(0)
            net = AVNet(NetConfig(a.context)).eval()
            norm = NormStats.from_frames(
                data.gather("logmel", np.arange(data.n_frames)).astype(np.float32)
            )
        t = net.cfg.audio_frames
        rows = np.arange(data.n_frames)
        crops = data.gather("crop", rows)
        mels = data.gather("logmel", rows).astype(np.float32)[:, :t]
        fp32_path = export_onnx(net, norm, Path(tmp) / "m.onnx")
        int8_path = quantize_int8(
            fp32_path, Path(tmp) / "m.int8.onnx", zip(crops, mels, strict=True)
        )
        fp32, int8 = (
            OnnxModel(fp32_path, threads=a.threads),
            OnnxModel(int8_path, threads=a.threads),
        )
        feeds = fp32.feeds(crops[:1], mels[:1])
        tc, tm = torch.from_numpy(feeds["crop"]), torch.from_numpy(feeds["logmel"])

        def eager() -> None:
            with torch.no_grad():
                net(tc, tm)

        rows_out = [(f"torch eager ({a.threads} thr)", timed(eager, a.runs))]
        # OpenMP's spinning threads suffer most when the cores are shared: one thread too.
        torch.set_num_threads(1)
        rows_out.append(("torch eager (1 thr)", timed(eager, a.runs)))
        torch.set_num_threads(a.threads)
        rows_out += [
            ("onnxruntime fp32", timed(lambda: fp32.run_feeds(feeds), a.runs)),
            ("onnxruntime int8", timed(lambda: int8.run_feeds(feeds), a.runs)),
        ]
        print(f"batch 1, {a.context}, {a.threads} threads, load average {os.getloadavg()[0]:.1f} "
              f"on {os.cpu_count()} cores")  # fmt: skip
        print(f"{'runtime':<20}{'p50 ms':>9}{'p99 ms':>9}")
        for name, (p50, p99) in rows_out:
            print(f"{name:<20}{p50:>9.2f}{p99:>9.2f}")
        a32 = fp32.predict(crops, mels)
        a8 = int8.predict(crops, mels)
        for k in ("blendshapes", "head_pose", "landmarks"):
            err = np.abs(a32[k] - a8[k])
            print(f"int8 vs fp32 {k:<12} mean |d| {err.mean():.2e}  max |d| {err.max():.2e}")


if __name__ == "__main__":
    main()
