"""Export a take for review: an MP4 with H.264 video and the audio aligned by the clock model.

Video is constant frame rate (the take's RGB rate), each frame in the slot nearest its host
time; the audio is placed by host time through the take's audio clock model, trimmed or
padded so that MP4 time 0 is the first video frame. Needs the ffmpeg binary
(`sudo apt-get install ffmpeg`). See docs/recording.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("take", type=Path, help="the take's .mcap file")
    parser.add_argument("--mp4", type=Path, required=True, help="the MP4 file to write")
    parser.add_argument("--fps", type=float, default=None, help="frame rate (default: the take's)")
    parser.add_argument("--crf", type=int, default=20, help="x264 quality, lower is better")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing MP4")


def run(args: argparse.Namespace) -> int:
    from sync.export import ExportConfig, export_mp4

    cfg = ExportConfig(fps=args.fps, crf=args.crf, overwrite=args.overwrite)
    r = export_mp4(args.take, args.mp4, cfg)
    print(
        f"wrote {r.path}: {r.duration_s:.2f} s at {r.fps:g} fps, {r.frames_in} frames "
        f"({r.repeated} slots repeat the previous frame, {r.collisions} frames not shown), "
        f"audio placed by {r.audio_source.replace('_', ' ')}, first sample at "
        f"{r.audio_start_s * 1e3:+.1f} ms"
    )
    return 0
