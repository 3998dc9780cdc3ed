"""The paper's experiment on a simulated corpus: ``avrig experiment paper --out DIR``.

Records a small corpus from the simulator (virtual pacing: as fast as the renderer goes),
clean and challenging video, builds the dataset with the sim's ground truth as targets,
trains the video-only baseline and the audiovisual systems (no dropout; modality dropout 0.25,
0.4, 0.5; causal 0.4 / 0.5), evaluates them on the held-out subjects and writes
``DIR/report.md``, ``report.json`` and ``report.png``. Resumable: what is in DIR is reused.
``--quick`` is a few-minute smoke run. See docs/experiments.md.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path
from typing import Any


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="experiment", metavar="EXPERIMENT")
    sub.required = True
    p = sub.add_parser("paper", help="modality dropout, ICMI 2020", description=__doc__)
    p.add_argument("--out", type=Path, required=True, help="experiment folder")
    p.add_argument(
        "--minutes", type=float, default=None, help="corpus length in minutes (all takes)"
    )
    p.add_argument("--steps", type=int, default=None, help="training steps per system")
    p.add_argument("--batch", type=int, default=None, help="clips per step")
    p.add_argument(
        "--lr", type=float, default=None,
        help="Adam's peak learning rate (default 1e-3, warmed up over 5 %% of the steps)",
    )  # fmt: skip
    p.add_argument(
        "--lr-schedule", choices=("constant", "cosine"), default=None,
        help="cosine (the default: decay to 0 at the last step) or constant",
    )  # fmt: skip
    p.add_argument(
        "--closure-weight", type=float, default=None,
        help="weight of the training's lip-closure hinge (default: ExperimentConfig's; 0: off)",
    )  # fmt: skip
    p.add_argument("--take-seconds", type=float, default=None, help="length of each take")
    p.add_argument("--train-subjects", type=int, default=None)
    p.add_argument("--held-out-subjects", type=int, default=None)
    p.add_argument(
        "--subject-seeds", default=None, metavar="S,S,...",
        help="sim identities of the corpus, training subjects first (default: ones the live "
        "tracker finds, inference.experiment.DEFAULT_SUBJECT_SEEDS)",
    )  # fmt: skip
    p.add_argument(
        "--scale", type=float, default=None, metavar="F",
        help="size the run up by F (take length and steps x F) for a GPU or a cluster "
        "(docs/cluster.md); the default is sized for 2 cores",
    )  # fmt: skip
    p.add_argument("--systems", default=None, help="comma-separated subset of the systems")
    p.add_argument("--quick", action="store_true", help="a few-minute smoke version")
    p.add_argument("--cache", type=Path, default=None, help="festival speech cache folder")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--no-progress", action="store_true")
    p.add_argument(
        "--ray", nargs="?", const="auto", default=None, metavar="ADDRESS",
        help="record the corpus and build the dataset as Ray tasks (docs/cluster.md)",
    )  # fmt: skip


def record_sim_take(spec: Any, sim_config: Path, takes_dir: Path, cache_dir: Path) -> Path:
    """Record one simulated take with the same wiring as ``avrig record --backend sim``."""
    from avrig.pipelines import open_backend
    from sync.recorder import RecordConfig, Recorder
    from sync.router import RouterConfig

    backend = open_backend("sim", sim_config, seconds=spec.seconds, cache_dir=cache_dir)
    cfg = RecordConfig(
        out_dir=takes_dir,
        subject=spec.subject,
        take=spec.take,
        seconds=spec.seconds,
        backend=backend.name,
        virtual_time=backend.virtual_time,
        session_extra=backend.session_extra or {},
        router=RouterConfig(read_timeout_s=backend.read_timeout_s),
        status_interval_s=60.0,
    )
    result = Recorder(backend.camera, backend.microphone, cfg).run()
    if result.error is not None:
        raise result.error
    backend.write_truth(cfg.path.with_name(f"{spec.take}.truth.npz"))
    return Path(result.path)


def run(args: argparse.Namespace) -> int:
    from avrig.commands.checks import output_dir
    from capture.errors import ConfigError
    from inference.experiment import QUICK, ExperimentConfig, run_experiment

    output_dir(args.out, "--out")

    kw: dict[str, Any] = dict(QUICK) if args.quick else {}
    for key, value in (
        ("steps", args.steps),
        ("batch_size", args.batch),
        ("lr", args.lr),
        ("lr_schedule", args.lr_schedule),
        ("closure_weight", args.closure_weight),
        ("take_seconds", args.take_seconds),
        ("n_train", args.train_subjects),
        ("n_held_out", args.held_out_subjects),
    ):
        if value is not None:
            kw[key] = value
    if args.systems:
        kw["systems"] = tuple(s for s in args.systems.split(",") if s)
    if args.subject_seeds:
        try:
            kw["subject_seeds"] = tuple(int(v) for v in args.subject_seeds.split(",") if v)
        except ValueError:
            raise ConfigError(
                f"--subject-seeds {args.subject_seeds!r} is not a list of integers",
                hint="e.g. --subject-seeds 7,2,3,4,5,6",
            ) from None
    if args.minutes is not None:
        n = kw.get("n_train", ExperimentConfig.n_train) + kw.get(
            "n_held_out", ExperimentConfig.n_held_out
        )
        kw["take_seconds"] = round(args.minutes * 60.0 / (2 * n), 1)
    cfg = ExperimentConfig(
        out_dir=args.out,
        cache_dir=args.cache,
        threads=args.threads,
        progress=not args.no_progress,
        ray=args.ray,
        **kw,
    )
    if args.scale is not None:
        cfg = cfg.scaled(args.scale)
    command = "avrig " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    if not command.strip() or "experiment" not in command:
        command = f"avrig experiment paper --out {args.out}"
    rep = run_experiment(cfg, record_sim_take, command=command)
    print((args.out / "report.md").read_text())
    checks = {k: v["passed"] for k, v in rep["checks"].items()}
    print(f"report: {args.out / 'report.md'} (checks: {checks})")
    return 0
