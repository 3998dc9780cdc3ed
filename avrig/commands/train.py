"""Train the audiovisual network on a dataset: ``avrig train --data DS --out RUN``.

Builds an ``inference.train.TrainConfig`` and calls ``inference.train.train``: modality
dropout per clip (``--audio-drop``, ``--video-drop``), the paper's video-only baseline
(``--video-only``), causal or non-causal audio context. Resumes when RUN already has a
checkpoint (same settings required). Held-out subjects come from the dataset's split
(``dataset.json``) unless ``--holdout`` names them. Exports ``RUN/model.onnx`` at the end.

Across processes, GPUs and machines: ``TORCH_DISABLE_SHARE_RDZV_TCP_STORE=1 torchrun --nnodes N
--nproc-per-node G --rdzv-backend c10d --rdzv-endpoint HOST:PORT --max-restarts 3 -m avrig
train ...`` (docs/cluster.md);
``--batch`` is then per process, rank 0 writes the checkpoints and the model.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=Path, required=True, help="dataset folder")
    parser.add_argument("--out", type=Path, required=True, help="run folder")
    parser.add_argument("--audio-drop", type=float, default=0.0, help="P(audio dropped) per clip")
    parser.add_argument("--video-drop", type=float, default=0.0, help="P(video dropped) per clip")
    parser.add_argument("--context", choices=("causal", "noncausal"), default="noncausal")
    parser.add_argument("--steps", type=int, default=1000, help="total optimiser steps")
    parser.add_argument("--batch", type=int, default=32, help="clips per step")
    parser.add_argument("--lr", type=float, default=1e-4, help="Adam's (peak) learning rate")
    parser.add_argument(
        "--lr-schedule", choices=("constant", "cosine"), default="constant",
        help="constant, or cosine decay to 0 at --steps after the warm-up",
    )  # fmt: skip
    parser.add_argument(
        "--warmup-steps", type=int, default=0, help="linear learning-rate warm-up steps"
    )
    parser.add_argument(
        "--grad-clip", type=float, default=0.0, help="clip the gradients' L2 norm (0: off)"
    )
    parser.add_argument(
        "--closure-weight", type=float, default=0.0,
        help="weight of the lip-closure hinge on the labels' closed / open lips (0: off, the paper's loss)",
    )  # fmt: skip
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    parser.add_argument("--video-only", action="store_true", help="the paper's baseline")
    parser.add_argument(
        "--holdout", default=None, help="held-out subjects, comma-separated (default: the split)"
    )
    parser.add_argument(
        "--jitter-shift",
        type=float,
        default=0.05,
        help="framing augmentation: the crop box moves by up to this fraction of its side",
    )
    parser.add_argument(
        "--jitter-scale",
        type=float,
        default=0.05,
        help="framing augmentation: the crop box side scales by up to this fraction",
    )
    parser.add_argument("--checkpoint-every", type=int, default=500, help="steps")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument(
        "--device", choices=("auto", "cpu", "cuda"), default="auto",
        help="auto: cuda:LOCAL_RANK when CUDA is there, else the CPU",
    )  # fmt: skip
    parser.add_argument(
        "--amp", choices=("auto", "bf16", "off"), default="auto",
        help="mixed precision (auto: bf16 autocast on CUDA, none on the CPU)",
    )  # fmt: skip
    parser.add_argument(
        "--loader-workers", type=int, default=0, help="DataLoader processes reading ahead"
    )
    parser.add_argument("--prefetch", type=int, default=2, help="batches per loader worker")


def held_out_of(data: Path, holdout: str | None) -> tuple[str, ...]:
    """``--holdout`` if given, else the dataset's split (none for data without dataset.json)."""
    if holdout is not None:
        return tuple(s for s in holdout.split(",") if s)
    if not (data / "dataset.json").is_file():
        return ()
    from inference.dataset import read_dataset_meta

    return tuple(read_dataset_meta(data)["split"]["held_out"])


def run(args: argparse.Namespace) -> int:
    from avrig.commands.checks import existing_dir, existing_file, output_dir
    from inference.export import export_checkpoint
    from inference.train import TrainConfig, train

    hint = "Build it first: `avrig dataset build TAKE... --out DS`, then --data DS."
    existing_dir(args.data, "--data", hint=hint)
    existing_file(args.data / "index.json", "dataset index", hint=hint)
    output_dir(args.out, "--out")

    cfg = TrainConfig(
        data_dir=args.data,
        out_dir=args.out,
        audio_drop=args.audio_drop,
        video_drop=args.video_drop,
        context=args.context,
        steps=args.steps,
        batch_size=args.batch,
        lr=args.lr,
        lr_schedule=args.lr_schedule,
        warmup_steps=args.warmup_steps,
        grad_clip=args.grad_clip,
        closure_weight=args.closure_weight,
        seed=args.seed,
        video_only=args.video_only,
        num_threads=args.threads,
        checkpoint_every=args.checkpoint_every,
        jitter_shift=args.jitter_shift,
        jitter_scale=args.jitter_scale,
        held_out_subjects=held_out_of(args.data, args.holdout),
        progress=not args.no_progress,
        device=args.device,
        amp=args.amp,
        loader_workers=args.loader_workers,
        prefetch=args.prefetch,
    )
    result = train(cfg)
    if int(os.environ.get("RANK", "0")) != 0:
        return 0  # under torchrun: rank 0 reports and exports
    if result.resumed_from:
        print(f"resumed from step {result.resumed_from}")
    print(
        f"{result.steps} steps, final loss {result.final_loss:.4g}, "
        f"{result.frames_per_s:.1f} frames/s; held out: "
        f"{', '.join(cfg.held_out_subjects) or '(none)'}"
    )
    if result.checkpoint is None:
        return 0
    onnx = export_checkpoint(result.checkpoint, args.out / "model.onnx")
    print(f"checkpoint {result.checkpoint}\nmodel {onnx}")
    return 0
