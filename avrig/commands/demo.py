"""The whole rig end to end on the simulator, no hardware and no network needed.

Enrolls simulated subjects (their personalised rigs), records takes of them, labels the takes
with the offline labeller and says how close the labels are to the sim's ground truth,
builds the training set from the labels, trains a small causal model with modality dropout
(reused on the next run), then replays a held-out subject's take through the live path: the
preview page (its URL is printed) and a Live Link Face CSV. Says what it does at each step
and ends with where to look. ``--quick`` is a small smoke version. See docs/live.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--out", type=Path, default=None, help="working folder (default ~/.cache/avrig/demo)"
    )
    parser.add_argument("--preview", type=int, default=8080, metavar="PORT",
                        help="preview page port (0: any free port)")  # fmt: skip
    parser.add_argument("--no-preview", action="store_true", help="no preview page")
    parser.add_argument("--steps", type=int, default=None,
                        help="train exactly this many steps (default: as many as fit the budget)")  # fmt: skip
    parser.add_argument("--budget", type=float, default=10.0, metavar="MIN",
                        help="minutes the cold run should take here: the training is sized to "
                        "fit, from a measurement at the start (default 10; 0: no budget, the "
                        "most steps)")  # fmt: skip
    parser.add_argument("--quick", action="store_true", help="tiny takes and model (smoke test)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--workers", type=int, default=2,
                        help="processes for enrolling and labelling (one per core)")  # fmt: skip


# the smoke version trains a fixed 30 steps (its budget would be a few minutes anyway)
QUICK = dict(train_seconds=4.0, held_out_seconds=3.0, n_train_subjects=1, steps=30,
             min_steps=30, batch_size=8, width=320, height=200, frames_per_hold=1,
             budget_s=None)  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from avrig.commands.checks import output_dir
    from avrig.demo import DemoConfig, run_demo

    if args.out is not None:
        output_dir(args.out, "--out")
    kw: dict[str, object] = dict(QUICK) if args.quick else {}
    if args.out is not None:
        kw["out_dir"] = args.out
    if not args.quick:
        kw["budget_s"] = args.budget * 60.0 if args.budget != 0 else None
    if args.steps is not None:
        kw["steps"] = kw["min_steps"] = args.steps
        kw["budget_s"] = None
    kw["preview_port"] = None if args.no_preview else args.preview
    kw["progress"] = not args.no_progress
    kw["workers"] = args.workers
    run_demo(DemoConfig(**kw))  # type: ignore[arg-type]
    return 0
