"""Training throughput from 1 to N processes under torchrun (gloo on the CPU, or GPUs).

    python bench/bench_train_scale.py [--procs 1,2] [--batch 16] [--steps 12] [--threads 1]

Each point is ``torchrun --standalone --nproc-per-node P -m avrig train`` on the same
synthetic shards, ``--batch`` clips per process, ``--threads`` torch threads per process
(1: one core each), ``--loader-workers 1``; the figure is the run's own frames/s (all ranks,
wall clock from its first step, so start-up is left out) and the CPU time the processes used.
On a shared machine the load average decides much: it is printed.
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from inference.shards import make_synthetic_shards

REPO = Path(__file__).resolve().parents[1]


def run(data: Path, out: Path, procs: int, a: argparse.Namespace) -> tuple[float, float, float]:
    """(frames/s, wall s, CPU s of the children) of one torchrun."""
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": str(a.threads),
           "GLOO_SOCKET_IFNAME": "lo", "TORCH_DISABLE_SHARE_RDZV_TCP_STORE": "1"}  # fmt: skip
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node",
           str(procs), "-m", "avrig", "train", "--data", str(data), "--out", str(out),
           "--steps", str(a.steps), "--batch", str(a.batch), "--threads", str(a.threads),
           "--loader-workers", "1", "--checkpoint-every", str(a.steps), "--no-progress",
           "--audio-drop", "0.2", "--video-drop", "0.2"]  # fmt: skip
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run(cmd, env=env, cwd=REPO, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0:
        raise SystemExit(p.stdout[-2000:] + p.stderr[-4000:])
    m = re.search(r"([0-9.]+) frames/s", p.stdout)
    assert m, p.stdout
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return float(m.group(1)), wall, cpu


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--procs", default="1,2")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        data = make_synthetic_shards(Path(tmp) / "data", n_subjects=4, n_frames=240, seed=0)
        base = None
        for procs in (int(x) for x in a.procs.split(",")):
            load = os.getloadavg()[0]
            fps, wall, cpu = run(data, Path(tmp) / f"run{procs}", procs, a)
            base = base or fps
            print(f"{procs} process(es) x batch {a.batch} x {a.threads} thread(s): "
                  f"{fps:.1f} frames/s ({fps / base:.2f}x), run {wall:.0f} s wall, "
                  f"{cpu:.0f} CPU-s; load average before {load:.1f} on {os.cpu_count()} cores",
                  flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
