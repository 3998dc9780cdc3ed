"""``avrig`` entry point.

Each sub-command lives in its own module under ``avrig.commands`` with two functions:
``add_arguments(parser)`` and ``run(args) -> int``. The list below is the whole registry:
explicit, in the order the commands appear in ``avrig --help``. Command modules keep their
imports light at module level (heavy libraries are imported inside ``run``), so ``--help``
stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from capture.errors import AvrigError

# (command, module under avrig.commands, one-line help)
COMMANDS: tuple[tuple[str, str, str], ...] = (
    ("devices", "devices", "list OAK cameras, webcams, audio inputs and the simulator"),
    ("sim", "sim", "simulator tools: snapshot pictures, the default config"),
    ("record", "record", "record a take (RGB, depth, audio) into an MCAP file"),
    ("inspect", "inspect", "show a take's streams, gaps, drops, clocks and coverage"),
    ("export", "export", "export a take as an MP4 with the audio aligned"),
    ("recover", "recover", "rewrite a take that lost its end as a proper file"),
    ("enroll", "enroll", "enroll a subject: record the enrollment, build their rig"),
    ("label", "label", "label takes with blendshapes, head pose and landmarks"),
    ("dataset", "dataset", "build training shards from takes and their labels"),
    ("train", "train", "train the audiovisual network (modality dropout)"),
    ("eval", "eval", "evaluate a run on held-out subjects"),
    ("experiment", "experiment", "the paper's experiment on a simulated corpus"),
    ("live", "live", "run the model live: preview page, VMC, Live Link Face, CSV"),
    ("replay", "replay", "play a recorded take through the live path"),
    ("animate", "animate", "animate a video or sound file: CSV, JSON lines, labels, MP4"),
    ("demo", "demo", "the whole rig end to end on the simulator (no hardware needed)"),
)


def build_parser() -> argparse.ArgumentParser:
    from avrig import __version__

    parser = argparse.ArgumentParser(
        prog="avrig",
        description="Studio rig for performance-driven audiovisual 3D talking faces.",
    )
    parser.add_argument("--version", action="version", version=f"avrig {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log more detail")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, module, help_text in COMMANDS:
        mod = importlib.import_module(f"avrig.commands.{module}")
        p = sub.add_parser(name, help=help_text, description=(mod.__doc__ or help_text).strip())
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    # depthai looks up a telemetry host at import unless told not to; avrig never phones home.
    os.environ.setdefault("DEPTHAI_TELEMETRY", "0")
    import logging

    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(args._run(args) or 0)
    except AvrigError as e:
        print(f"avrig {args.command}: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"avrig {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
