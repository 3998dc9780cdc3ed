"""Dataset shards: bytes per frame, write and read throughput, and build scaling on Ray.

    python bench/bench_dataset.py [--frames 2000] [--takes DIR] [--ray-nodes 1,2]

1. **Bytes per frame** of the tar shards (PNG crops, ``inference.shards``) against the old
   uncompressed ``.npy`` layout (the sum of the fields' sizes) and against JPEG crops at
   quality 95 (size and pixel error: what a lossy crop would cost), on synthetic crops (drawn
   faces plus sensor noise: noise is what PNG compresses worst) and, with ``--takes``, on the
   live tracker's crops of real sim takes.
2. **Write throughput**: frames/s of ``PartWriter`` (PNG encoding, tar) on one core.
3. **Read throughput**: training batches (32 clips of 2 frames) per second by random access,
   in this process and through a DataLoader with 2 workers.
4. With ``--takes DIR`` (sim takes with truth): ``avrig dataset build --targets truth`` of
   those takes here (one process), then on a local Ray cluster of 1 and of 2 nodes (one CPU
   each), frames/s each: the scaling from 1 to 2 workers.

Then the projection for the paper's corpus (19 million colour frames). Figures depend on how
busy the machine is: it prints the load average.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from inference.shards import (
    FIELDS,
    ClipDataset,
    PartWriter,
    ShardSet,
    make_synthetic_shards,
    merge_parts,
)

PAPER_FRAMES = 19_000_000


def _raw_bytes_per_frame() -> int:
    keep = ("crop", "logmel", "blendshapes", "head_pose", "landmarks", "valid", "subject",
            "take", "utterance", "frame", "clip")  # the v1 layout's fields  # fmt: skip
    return sum(FIELDS[k][0].itemsize * int(np.prod(FIELDS[k][1], dtype=np.int64)) for k in keep)


def _dir_bytes(d: Path, pattern: str) -> int:
    return sum(p.stat().st_size for p in d.rglob(pattern))


def format_sizes(data: Path, label: str) -> dict[str, float]:
    import cv2

    s = ShardSet(data)
    n = s.n_frames
    tar = _dir_bytes(data, "*.tar")
    index = _dir_bytes(data / "index", "*.npy")
    crops = s.gather("crop", np.arange(min(n, 500)))
    png = np.mean(
        [len(cv2.imencode(".png", c, [cv2.IMWRITE_PNG_COMPRESSION, 3])[1]) for c in crops]
    )
    jpg_sizes, jpg_err = [], []
    for c in crops:
        buf = cv2.imencode(".jpg", c, [cv2.IMWRITE_JPEG_QUALITY, 95])[1]
        jpg_sizes.append(len(buf))
        back = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
        jpg_err.append(np.abs(back.astype(np.float64) - c).mean())
    raw = _raw_bytes_per_frame()
    print(f"[{label}] {n} frames: tar {tar / n:.0f} B/frame + index {index / n:.0f} B/frame "
          f"= {(tar + index) / n:.0f} B/frame vs {raw} B/frame raw .npy "
          f"({raw / ((tar + index) / n):.2f}x smaller)")  # fmt: skip
    print(f"[{label}] crop alone: raw {128 * 128} B, PNG {png:.0f} B (lossless), JPEG q95 "
          f"{np.mean(jpg_sizes):.0f} B with mean |error| {np.mean(jpg_err):.2f} grey levels")  # fmt: skip
    per = (tar + index) / n
    print(f"[{label}] projection for {PAPER_FRAMES / 1e6:.0f} M frames: {per * PAPER_FRAMES / 1e9:.0f} GB "
          f"(raw .npy: {raw * PAPER_FRAMES / 1e9:.0f} GB)")  # fmt: skip
    return {"bytes_per_frame": per, "png": float(png), "jpeg95": float(np.mean(jpg_sizes))}


def write_throughput(data: Path, out: Path) -> float:
    s = ShardSet(data)
    n = s.n_frames
    rows = np.arange(n)
    fields = s.read(
        ["crop", "logmel", "blendshapes", "head_pose", "landmarks", "valid", "frame"], rows
    )
    t0 = time.perf_counter()
    with PartWriter(out / "parts", "bench", "bench/take", 4096) as w:
        for a in range(0, n, 60):
            sl = slice(a, min(a + 60, n))
            clip = {k: v[sl] for k, v in fields.items()}
            clip["frame"] = np.arange(sl.start, sl.stop)
            w.append_clip(**clip)
    dt = time.perf_counter() - t0
    merge_parts(out, [w.name])
    print(f"write: {n / dt:.0f} frames/s on one process (PNG level 3 + tar)")
    return n / dt


def read_throughput(data: Path, batches: int = 20) -> dict[str, float]:
    from torch.utils.data import DataLoader, DistributedSampler

    from inference.train import StepBatches, _as_is

    ds = ClipDataset(ShardSet(data))
    sampler = DistributedSampler(range(len(ds)), num_replicas=1, rank=0, shuffle=True, seed=0)
    steps = StepBatches(ds, sampler, 32)
    out = {}
    for workers in (0, 2):
        loader = DataLoader(steps, batch_size=None, sampler=range(batches), num_workers=workers,
                            prefetch_factor=4 if workers else None, collate_fn=_as_is)  # fmt: skip
        it = iter(loader)
        next(it)  # workers started
        t0 = time.perf_counter()
        k = sum(1 for _ in it)
        dt = time.perf_counter() - t0
        out[f"workers_{workers}"] = k * 32 / dt
        print(
            f"read: {k * 32 / dt:.0f} clips/s ({k * 64 / dt:.0f} frames/s) with {workers} loader workers"
        )
    return out


def build_scaling(takes: Path, nodes: list[int], tmp: Path) -> None:
    from avrig.cli import main
    from tests.cluster import local_ray_cluster

    files = sorted(q for q in takes.rglob("*.mcap") if not q.name.endswith(".labels.mcap"))
    args = ["dataset", "build", *map(str, files), "--targets", "truth", "--no-progress"]
    t0 = time.perf_counter()
    assert main([*args, "--out", str(tmp / "local")]) == 0
    dt = time.perf_counter() - t0
    n = ShardSet(tmp / "local").n_frames
    print(
        f"build here (one process): {len(files)} takes, {n} frames in {dt:.1f} s = {n / dt:.1f} frames/s"
    )
    data = tmp / "local"
    format_sizes(data, "sim takes")
    for k in nodes:
        with local_ray_cluster(k) as address:
            t0 = time.perf_counter()
            assert main([*args, "--out", str(tmp / f"ray{k}"), "--ray", address]) == 0
            dt = time.perf_counter() - t0
        print(
            f"build on Ray, {k} node(s) x 1 CPU: {n / dt:.1f} frames/s ({dt:.1f} s, incl. task start)"
        )


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--frames", type=int, default=2000, help="synthetic frames")
    p.add_argument("--takes", type=Path, default=None, help="a folder of sim takes (with truth)")
    p.add_argument("--ray-nodes", default="1,2")
    a = p.parse_args()
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    tmp = Path(tempfile.mkdtemp(prefix="bench_ds_"))
    try:
        n_subj = 4
        data = make_synthetic_shards(tmp / "synth", n_subjects=n_subj, n_frames=a.frames // n_subj)
        format_sizes(data, "synthetic")
        write_throughput(data, tmp / "rewrite")
        read_throughput(data)
        if a.takes is not None:
            build_scaling(a.takes, [int(x) for x in a.ray_nodes.split(",")], tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
