"""Export a take for review: an MP4 with H.264 video and the audio aligned by the clock model.

Video is constant frame rate (the take's RGB rate), each frame in the slot nearest its host
time; the audio is placed by host time through the take's audio clock model, trimmed or
padded so that MP4 time 0 is the first video frame. Needs the ffmpeg binary
(`sudo apt-get install ffmpeg`). A take that lost its end (see ``avrig inspect``) is refused:
`avrig recover TAKE` first, or ``--allow-truncated`` to export the part that is readable.
See docs/recording.md.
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
    parser.add_argument(
        "--allow-truncated",
        action="store_true",
        help="export a take that lost its end (up to its last complete chunk)",
    )


def run(args: argparse.Namespace) -> int:
    from avrig.commands.checks import output_file, take_file
    from sync.export import ExportConfig, export_mp4

    cfg = ExportConfig(fps=args.fps, crf=args.crf, overwrite=args.overwrite)
    take_file(args.take)
    output_file(args.mp4, "--mp4")
    truncated = refuse_truncated(args.take, allowed=args.allow_truncated)
    r = export_mp4(args.take, args.mp4, cfg)
    if truncated:
        print(f"WARNING: {args.take} is truncated; the MP4 ends at its last complete chunk.")
    print(
        f"wrote {r.path}: {r.duration_s:.2f} s at {r.fps:g} fps, {r.frames_in} frames "
        f"({r.repeated} slots repeat the previous frame, {r.collisions} frames not shown), "
        f"audio placed by {r.audio_source.replace('_', ' ')}, first sample at "
        f"{r.audio_start_s * 1e3:+.1f} ms"
    )
    return 0


def refuse_truncated(take: Path, *, allowed: bool) -> bool:
    """Whether ``take`` lost its end; without ``allowed`` that is an error.

    Raises:
        InputError: the take is truncated and ``allowed`` is false.
        SessionFormatError: not a readable take.
    """
    import warnings

    from capture.errors import InputError
    from sync.session_reader import SessionReader, SessionTruncatedWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SessionTruncatedWarning)
        reader = SessionReader(take)
    with reader:
        complete = reader.complete
        chunks = reader.chunk_count
    if complete:
        return False
    if not allowed:
        raise InputError(
            f"{take} is truncated (no footer; {chunks} complete chunks are readable)",
            hint=f"Run `avrig recover {take}` first, or pass --allow-truncated to export "
            "what is readable.",
        )
    return True
