"""Simulator tools.

avrig sim snapshot --sim-config F --frames N --out DIR
    PNGs of what the simulator renders: RGB, depth (colour-mapped) and the truth landmarks
    drawn over RGB, for N frames spread over the performance, plus a grid of them.
avrig sim config
    prints the default sim config (every key, with its meaning) to start a file from.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="sim_command", metavar="SIM_COMMAND")
    sub.required = True
    snap = sub.add_parser(
        "snapshot", help="write PNGs of rendered frames, depth and truth landmarks"
    )
    snap.add_argument(
        "--sim-config", type=Path, default=None, help="sim config TOML (default: built-in defaults)"
    )
    snap.add_argument(
        "--frames", type=int, default=6, help="how many frames, spread over the take (default 6)"
    )
    snap.add_argument("--out", type=Path, required=True, help="folder for the PNGs")
    snap.add_argument("--cache", type=Path, default=None, help="speech cache folder")
    sub.add_parser("config", help="print the default sim config")


def run(args: argparse.Namespace) -> int:
    if args.sim_command == "config":
        import sim.config

        doc = sim.config.__doc__ or ""
        body = doc.split("::", 1)[1] if "::" in doc else doc
        lines = [
            line[4:] if line.startswith("    ") else line for line in body.strip("\n").splitlines()
        ]
        print("\n".join(lines).split('"""')[0].rstrip())
        return 0

    from capture.errors import ConfigError
    from sim.config import load_sim_config
    from sim.snapshot import snapshot

    if args.frames < 1:
        raise ConfigError(f"--frames {args.frames} is below 1", hint="Use e.g. --frames 6.")
    cfg = load_sim_config(args.sim_config)
    paths = snapshot(
        cfg,
        args.frames,
        args.out,
        cache_dir=args.cache,
        progress=lambda m: print(f"  {m}", file=sys.stderr),
    )
    grid = next(p for p in paths if p.name == "grid.png")
    print(f"wrote {len(paths)} images to {args.out}; look at {grid}")
    return 0
