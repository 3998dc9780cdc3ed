"""Training throughput of the paper's network on one GPU: samples/s at batch 32-512, fp32 and bf16.

    python bench/bench_train_gpu.py [--device cuda] [--batches 32,64,128,256,512] [--steps 20]
                                    [--loop-steps 60] [--out DIR]
    python bench/bench_train_gpu.py --device cpu --batches 8 --steps 2 --loop-steps 4   # a check here

Made for a machine with a CUDA build of PyTorch and no network: it needs torch and numpy,
plus ``onnx`` for the export (and ``opencv-python-headless`` for part 2, ``onnxruntime`` for
the export check), which ``bench/collect_gpu_wheels.sh`` downloads here as wheels to carry
along and install there with ``pip install --no-index --find-links WHEELS ...``. Three parts,
under 5 minutes on one H100-class GPU:

1. **Step throughput.** One optimiser step exactly as ``inference.train.Trainer.train_step``
   takes it (modality dropout, framing jitter, the network on both frames of each clip, the
   seven losses, fused Adam, channels_last), on a batch already on the device, for each batch
   size in fp32 and under bf16 autocast. A sample is one clip of 2 frames. Median of
   ``--steps`` timed steps after 3 warm-up steps (CUDA synchronised).
2. **The real loop** (when OpenCV imports): ``inference.train.train`` on synthetic tar shards
   with 2 DataLoader workers, ``device="auto"`` (so ``cuda:LOCAL_RANK``), bf16 autocast: the
   samples/s the loop reaches with its data loading, and its loss falling.
3. **ONNX export** of the trained network (``inference.export.export_onnx``), checked
   against torch with ONNX Runtime when it is installed.

It prints one table and writes ``OUT/bench_train_gpu.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a bare checkout

from inference.losses import loss_terms, total_loss
from inference.model import AVNet, NetConfig
from inference.train import draw_dropout, draw_jitter, jitter_crops

CLIP_LEN = 2


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _batch(b: int, gen: torch.Generator) -> dict[str, torch.Tensor]:
    """A synthetic batch of ``b`` clips in the shapes and ranges the loader gives."""
    t = CLIP_LEN
    return {
        "crop": torch.randint(0, 256, (b, t, 128, 128), generator=gen, dtype=torch.uint8),
        "logmel": torch.randn(b, t, 21, 40, generator=gen),
        "blendshapes": torch.rand(b, t, 52, generator=gen),
        "head_pose": torch.randn(b, t, 6, generator=gen),
        "landmarks": torch.rand(b, t, 68, 2, generator=gen),
        "valid": torch.full((b, t), 7, dtype=torch.uint8),
    }


def step_throughput(b: int, bf16: bool, device: torch.device, steps: int) -> tuple[float, float]:
    """(clips/s, peak GPU memory in GiB) of ``steps`` training steps at batch ``b``."""
    torch.manual_seed(0)
    net = AVNet(NetConfig()).to(device).to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    opt = torch.optim.Adam(net.parameters(), lr=1e-4, fused=True)
    cpu = _batch(b, torch.Generator().manual_seed(b))
    batch = {k: v.to(device) for k, v in cpu.items()}
    ids = np.arange(b, dtype=np.int64)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    times = []
    for i in range(3 + steps):
        _sync(device)
        t0 = time.perf_counter()
        audio, video = draw_dropout(0, i, ids, 0.25, 0.25)
        shifts, factors = draw_jitter(0, i, ids, 0.05, 0.05)
        crop = batch["crop"].to(torch.float32).mul_(1.0 / 255.0)
        crop, lm = jitter_crops(crop, batch["landmarks"], shifts, factors)
        crop = crop * torch.from_numpy(video.astype(np.float32)).to(device).view(b, 1, 1, 1)
        mel = batch["logmel"] * torch.from_numpy(audio.astype(np.float32)).to(device).view(
            b, 1, 1, 1
        )
        crop = crop.reshape(b * CLIP_LEN, 1, 128, 128).contiguous(memory_format=torch.channels_last)
        mel = mel.reshape(b * CLIP_LEN, 1, 21, 40).contiguous(memory_format=torch.channels_last)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            out = net(crop, mel)
            pred = {k: v.float().reshape(b, CLIP_LEN, *v.shape[1:]) for k, v in out.items()}
            target = {"blendshapes": batch["blendshapes"], "head_pose": batch["head_pose"],
                      "landmarks": lm}  # fmt: skip
            loss = total_loss(loss_terms(pred, target, batch["valid"],
                                         torch.from_numpy(video).to(device)))  # fmt: skip
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        _sync(device)
        if i >= 3:
            times.append(time.perf_counter() - t0)
    mem = torch.cuda.max_memory_allocated(device) / 2**30 if device.type == "cuda" else float("nan")
    return b / statistics.median(times), mem


def real_loop(out: Path, device: str, steps: int, batch: int) -> dict[str, float] | None:
    """``inference.train.train`` on synthetic shards (needs OpenCV); None without it."""
    try:
        import cv2  # noqa: F401
    except ImportError:
        print("part 2 skipped: OpenCV is not installed (pip install --no-index --find-links "
              "WHEELS opencv-python-headless)")  # fmt: skip
        return None
    from inference.shards import make_synthetic_shards
    from inference.train import TrainConfig, train

    data = make_synthetic_shards(out / "data", n_subjects=4, n_frames=240, seed=0)
    cfg = TrainConfig(data, out / "run", steps=steps, batch_size=batch, audio_drop=0.25,
                      video_drop=0.25, device=device, amp="auto", loader_workers=2, prefetch=4,
                      checkpoint_every=steps, log_every=max(1, steps // 4), progress=False,
                      num_threads=4)  # fmt: skip
    r = train(cfg)
    return {"clips_per_s": r.frames_per_s / CLIP_LEN, "first_loss": r.history[0]["loss"],
            "final_loss": r.final_loss, "checkpoint": str(r.checkpoint)}  # type: ignore[dict-item]  # fmt: skip


def export(checkpoint: Path | None, out: Path) -> dict[str, object]:
    """The trained net to ONNX (the loop's checkpoint, else a fresh net), checked when possible."""
    try:
        import onnx  # noqa: F401
    except ImportError:
        return {"onnx": "skipped: pip install --no-index --find-links WHEELS onnx"}
    from inference.export import export_checkpoint, export_onnx
    from inference.features import NormStats

    path = out / "model.onnx"
    if checkpoint is not None:
        export_checkpoint(checkpoint, path)
        from inference.train import load_model

        net, norm, _ = load_model(checkpoint)
    else:
        net = AVNet(NetConfig()).eval()
        norm = NormStats(mean=(0.0,) * 40, std=(1.0,) * 40)
        export_onnx(net, norm, path)
    res: dict[str, object] = {"onnx": str(path), "bytes": path.stat().st_size}
    try:
        import onnxruntime as ort
    except ImportError:
        res["check"] = "skipped: onnxruntime not installed"
        return res
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    crop = np.random.default_rng(0).random((4, 1, 128, 128), dtype=np.float32)
    mel = np.random.default_rng(1).normal(size=(4, 1, 21, 40)).astype(np.float32)
    names = [i.name for i in sess.get_inputs()]
    got = sess.run(None, dict(zip(names, (crop, mel), strict=True)))
    with torch.no_grad():
        want = net.cpu().eval()(torch.from_numpy(crop), torch.from_numpy(mel))
    res["max_abs_diff_blendshapes"] = float(np.abs(got[0] - want["blendshapes"].numpy()).max())
    return res


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--device", default="cuda", choices=("cuda", "cpu"))
    p.add_argument("--batches", default="32,64,128,256,512")
    p.add_argument("--steps", type=int, default=20, help="timed steps per batch size and precision")
    p.add_argument("--loop-steps", type=int, default=60, help="steps of the real loop (0: skip)")
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args()
    if a.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit(
            "no CUDA GPU visible to torch: run with a CUDA build on a GPU, or --device cpu"
        )
    device = torch.device(a.device)
    torch.backends.cudnn.benchmark = True
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU x{os.cpu_count()}"
    print(f"torch {torch.__version__} on {name}")
    out = a.out or Path(tempfile.mkdtemp(prefix="bench_gpu_"))
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    rows = []
    print(
        f"{'batch':>6} {'fp32 clips/s':>13} {'bf16 clips/s':>13} {'bf16/fp32':>9} {'peak GiB bf16':>13}"
    )
    for b in (int(x) for x in a.batches.split(",")):
        fp32, _ = step_throughput(b, False, device, a.steps)
        bf16, mem = step_throughput(b, True, device, a.steps)
        rows.append({"batch": b, "fp32_clips_per_s": fp32, "bf16_clips_per_s": bf16,
                     "peak_gib_bf16": mem})  # fmt: skip
        print(f"{b:>6} {fp32:>13.0f} {bf16:>13.0f} {bf16 / fp32:>9.2f} {mem:>13.2f}", flush=True)
    loop = None
    if a.loop_steps > 0:
        loop = real_loop(out, a.device, a.loop_steps, int(a.batches.split(",")[-1]) // 2 or 1)
        if loop is not None:
            print(f"real loop (2 loader workers, amp auto): {loop['clips_per_s']:.0f} clips/s, "
                  f"loss {loop['first_loss']:.4f} -> {loop['final_loss']:.4f}")  # fmt: skip
    ckpt = Path(str(loop["checkpoint"])) if loop else None
    exp = export(ckpt, out)
    print("onnx:", json.dumps(exp))
    total = time.perf_counter() - t_start
    print(f"total {total:.0f} s; a sample is one clip of {CLIP_LEN} frames")
    (out / "bench_train_gpu.json").write_text(json.dumps(
        {"device": name, "torch": torch.__version__, "rows": rows, "loop": loop, "export": exp,
         "total_s": total}, indent=1))  # fmt: skip


if __name__ == "__main__":
    main()
