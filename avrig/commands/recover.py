"""Rewrite a take that lost its end (kill -9, power loss, full disk) as a proper file.

Every complete chunk is kept as it is; the original stays beside it as TAKE.mcap.orig
(or give --out to write the recovered take elsewhere and leave the original alone).
A take that is complete and undamaged is left alone (``--force`` rewrites it anyway).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("take", type=Path, help="the take's .mcap file")
    parser.add_argument("--out", type=Path, default=None, help="write the recovered take here")
    parser.add_argument(
        "--force", action="store_true", help="rewrite the take even if it is complete"
    )


def run(args: argparse.Namespace) -> int:
    from avrig.commands.checks import output_file, take_file
    from sync.session_reader import recover

    take_file(args.take)
    if args.out is not None:
        output_file(args.out, "--out")
    r = recover(args.take, args.out, force=args.force)
    if not r.rewritten:
        print(
            f"{args.take} is complete: {r.messages} messages in {r.chunks_read} chunks, every "
            "chunk passes its CRC check. Nothing to recover; left as it is (--force rewrites it)."
        )
        return 0
    print(
        f"recovered {r.out_path}: {r.messages} messages from {r.chunks_read} chunks "
        f"({r.chunks_damaged} damaged chunks skipped, {r.bytes_dropped} bytes of cut-off tail)"
    )
    if r.backup_path is not None:
        print(f"the original is kept as {r.backup_path}")
    return 0
