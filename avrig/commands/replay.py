"""Play a recorded take through the live path: the same synchroniser, tracker, model and outputs.

The take's RGB and audio are replayed on this machine's clock at ``--speed`` (1 = real time,
so latency figures mean what they mean live; 0 = as fast as possible, no latency figures),
and every frame goes to the outputs as ``avrig live`` would send it. See docs/live.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from avrig.commands.live import add_output_arguments

    parser.add_argument("take", type=Path, help="the take's .mcap file")
    add_output_arguments(parser)
    parser.add_argument(
        "--speed",
        type=float,
        default=1.0,
        help="playback speed: 1 real time, 2 twice as fast, 0 as fast as possible",
    )
    parser.add_argument("--no-mic", action="store_true", help="replay the video only")


def run(args: argparse.Namespace) -> int:
    from avrig.commands.checks import readable_take
    from avrig.commands.live import live_config, run_with_outputs
    from capture.errors import ConfigError
    from sync.replay import SessionReplay

    if args.speed < 0:
        raise ConfigError(f"--speed {args.speed} is negative", hint="Use 1 for real time.")
    readable_take(args.take)
    speed = None if args.speed == 0 else args.speed
    cfg = live_config(args, virtual_time=speed is None, read_timeout_s=5.0, replay=True)
    with SessionReplay(args.take, speed=speed) as replay:
        run_with_outputs(
            args,
            cfg,
            replay.camera,
            None if args.no_mic else replay.microphone,
            what=f"replaying {args.take} "
            + ("as fast as possible" if speed is None else f"at {speed:g}x real time"),
        )
    return 0
