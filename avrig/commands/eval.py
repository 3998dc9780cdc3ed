"""Evaluate a trained run on held-out subjects: ``avrig eval --run RUN --data DS``.

Mean absolute error per blendshape, lip-closure hit rate on /p b m/, jawOpen correlation and
energy ratio against the targets, each with both inputs, audio only and video only (the other
input zeroed, as modality dropout does). Writes ``RUN/eval.json`` (with per-utterance lip
errors); ``--json`` prints it. See docs/experiments.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--run", type=Path, required=True, help="run folder (from avrig train)")
    parser.add_argument("--data", type=Path, required=True, help="dataset folder")
    parser.add_argument(
        "--subjects", default=None, help="subjects to evaluate (default: the run's held-out)"
    )
    parser.add_argument("--threads", type=int, default=2, help="ONNX Runtime threads")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")


def run(args: argparse.Namespace) -> int:
    import json

    from inference.evaluate import evaluate_run, format_eval

    subjects = None if args.subjects is None else [s for s in args.subjects.split(",") if s]
    result = evaluate_run(args.run, args.data, subjects=subjects, threads=args.threads)
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        print(format_eval(result))
    return 0
