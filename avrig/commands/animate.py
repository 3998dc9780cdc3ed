"""Animate a recording: a video with sound (MP4, MOV, MKV, WebM) or a sound alone (WAV,
FLAC, MP3, OGG) through the same face tracker, features and model as `avrig live`.

Colour and sound are aligned by the file's own timestamps. A sound alone drives the face as
the model does with no video (the audio-only mode it was trained for), at --fps frames per
second. Outputs: a Live Link Face CSV, JSON lines, avrig's labels MCAP, and --render OUT.mp4
(the rig beside the input, with the sound). See docs/live.md.
"""

from __future__ import annotations

import argparse
import sys
from contextlib import ExitStack
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", type=Path, help="a video with sound, or a sound file")
    parser.add_argument("--model", type=Path, required=True, help="exported ONNX model")
    parser.add_argument("--noncausal", action="store_true", help="the model uses look-ahead")
    parser.add_argument("--csv", type=Path, default=None, help="write a Live Link Face CSV")
    parser.add_argument("--jsonl", type=Path, default=None, help="write one JSON line per frame")
    parser.add_argument("--labels", type=Path, default=None, help="write avrig's labels MCAP")
    parser.add_argument("--render", type=Path, default=None, metavar="OUT.mp4",
                        help="the rig driven by the predictions beside the input, with the sound")  # fmt: skip
    parser.add_argument("--fps", type=float, default=60.0, help="output rate for a sound file")
    parser.add_argument("--threads", type=int, default=1, help="ONNX Runtime threads (1)")
    parser.add_argument("--no-smoothing", action="store_true", help="the raw predictions")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from capture.errors import ConfigError
    from inference.live import LiveConfig, load_model
    from inference.media import AnimateConfig, LabelsSink, animate, probe, read_sound
    from inference.outputs import CsvConfig, CsvWriter, JsonlConfig, JsonlWriter
    from inference.smoothing import SmoothingConfig

    cfg = AnimateConfig(
        input_path=args.input,
        model_path=args.model,
        context="noncausal" if args.noncausal else "causal",
        fps=args.fps,
        threads=args.threads,
        smoothing=SmoothingConfig(enabled=not args.no_smoothing),
    )
    if not (args.csv or args.jsonl or args.labels or args.render):
        raise ConfigError("no output given", hint="Add --csv, --jsonl, --labels or --render.")
    info = probe(cfg.input_path)  # a bad file or model fails before any output is created
    load_model(LiveConfig(model_path=cfg.model_path, context=cfg.context, threads=1))
    fps = round(info.fps) if info.kind == "video" and info.fps > 0 else round(cfg.fps)
    with ExitStack() as stack:
        outputs: list[object] = []
        if args.csv:
            outputs.append(stack.enter_context(CsvWriter(CsvConfig(args.csv, fps=fps))))
        if args.jsonl:
            outputs.append(stack.enter_context(JsonlWriter(JsonlConfig(args.jsonl))))
        if args.labels:
            meta = {"source": "avrig animate", "input": str(cfg.input_path),
                    "model": str(cfg.model_path), "context": cfg.context}  # fmt: skip
            outputs.append(stack.enter_context(LabelsSink(args.labels, meta)))
        if args.render:
            from fitting.rig import generic_rig
            from inference.render_rig import RenderSink

            sound = read_sound(cfg.input_path) if info.has_audio else None
            outputs.append(stack.enter_context(RenderSink(args.render, info, sound, generic_rig())))
        progress = None
        if not args.no_progress:
            from tqdm import tqdm

            bar = stack.enter_context(tqdm(total=None, unit="frame", file=sys.stderr))

            def progress(n: int, total: int) -> None:
                if bar.total != total and total > 0:
                    bar.total = total
                bar.update(n - bar.n)

        result = animate(cfg, outputs, progress=progress)
    print(result.summary())
    for flag, path in (("csv", args.csv), ("jsonl", args.jsonl), ("labels", args.labels),
                       ("render", args.render)):  # fmt: skip
        if path is not None:
            print(f"{flag}: {path}")
    return 0
