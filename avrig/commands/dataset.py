"""Build training data from recorded takes: ``avrig dataset build TAKE... --out DS``.

Per RGB frame: the live face tracker's 128 x 128 grey crop, the 21 x 40 log-mel window around
the frame's time on the audio timeline (through the take's fitted audio clock model), and the
targets from ``<take>.labels.mcap`` (``--targets truth``: a sim take's ground truth instead).
Writes one part of WebDataset tar shards per take and one merged index (docs/network.md),
and ``dataset.json`` (the subject split, per-take counts). ``--ray [ADDRESS]`` builds the
takes as Ray tasks across a cluster (docs/cluster.md). See docs/experiments.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", metavar="ACTION")
    sub.required = True
    b = sub.add_parser("build", help="takes + labels -> shards", description=__doc__)
    b.add_argument("takes", nargs="+", type=Path, help="take files, or folders to search for them")
    b.add_argument("--out", type=Path, required=True, help="dataset folder (empty or new)")
    b.add_argument(
        "--context",
        choices=("both", "causal"),
        default="both",
        help="both: 21-frame audio windows (causal and non-causal models); "
        "causal: 11 frames needed, frames kept up to the take's end",
    )
    b.add_argument(
        "--targets",
        choices=("labels", "truth"),
        default="labels",
        help="labels: <take>.labels.mcap (from `avrig label`); truth: a sim take's truth.npz",
    )
    b.add_argument("--holdout", default="", help="held-out subjects, comma-separated")
    b.add_argument(
        "--holdout-fraction",
        type=float,
        default=0.34,
        help="without --holdout: this fraction of subjects is held out (deterministic)",
    )
    b.add_argument("--split-seed", type=int, default=0, help="seed of the subject split")
    b.add_argument(
        "--lead-ms", type=float, default=None, help="lips-lead-sound shift for /p b m/ frames"
    )
    b.add_argument(
        "--apply-av-offset",
        action="store_true",
        help="shift each take's audio by the A/V offset `avrig label` measured and stored in its "
        "labels (a studio whose microphone is late still trains on aligned data)",
    )
    b.add_argument("--no-progress", action="store_true", help="no progress bar")
    b.add_argument(
        "--ray", nargs="?", const="auto", default=None, metavar="ADDRESS",
        help="one Ray task per take on the cluster at ADDRESS (default: auto); --out must be "
        "a folder every node sees (docs/cluster.md)",
    )  # fmt: skip


def expand_takes(paths: list[Path]) -> list[Path]:
    """Files as given; folders searched for ``*.mcap`` takes (not label sidecars), sorted."""
    out: list[Path] = []
    for p in paths:
        if p.is_dir():
            out += sorted(q for q in p.rglob("*.mcap") if not q.name.endswith(".labels.mcap"))
        else:
            out.append(p)
    return out


def run(args: argparse.Namespace) -> int:
    from avrig.commands.checks import output_dir, readable_take
    from inference.dataset import DatasetConfig, build_dataset

    takes = expand_takes(args.takes)
    for take in takes:
        readable_take(take)
    output_dir(args.out, "--out")
    cfg = DatasetConfig(
        takes=tuple(takes),
        out_dir=args.out,
        context=args.context,
        targets=args.targets,
        holdout=tuple(s for s in args.holdout.split(",") if s),
        holdout_fraction=args.holdout_fraction,
        split_seed=args.split_seed,
        lead_ms=args.lead_ms,
        apply_av_offset=args.apply_av_offset,
        progress=not args.no_progress,
        ray=args.ray,
    )
    s = build_dataset(cfg)
    for t in s.takes:
        print(
            f"  {t.take:<24} {t.condition:<9} {t.kept:>6}/{t.rgb_frames} frames kept  "
            f"face {100 * t.face_found_frac:.1f}%  untrusted {t.untrusted}  no label "
            f"{t.no_label}  audio outside {t.audio_outside}  audio gap {t.audio_missing}  "
            f"{t.clips} clips  {t.utterances} utterances"
        )
    print(
        f"dataset {s.out_dir}: {s.n_frames} frames; train {', '.join(s.train_subjects)}; "
        f"held out {', '.join(s.held_out_subjects) or '(none)'}"
    )
    return 0
