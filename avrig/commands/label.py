"""Label takes: per-frame blendshapes, head pose and landmarks into TAKE.labels.mcap.

Each take is fitted with its subject's rig (``rig.npz`` beside the take, from ``avrig
enroll``, or ``--rig``). A complete labels file is kept unless ``--force``; an interrupted
run continues where it stopped. ``--workers N`` labels N takes at once in separate
processes; ``--ray [ADDRESS]`` labels one take per Ray task across a cluster
(docs/cluster.md). Each take's A/V offset is measured from its bilabial releases (lips parting
in the labels against the bursts in the audio); a take outside the budget (audio 5 ms early ..
15 ms late) makes the command exit with status 3, unless ``--accept-av-offset``. See
docs/labeller.md.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

EXIT_AV_OUTSIDE_BUDGET = 3  # a take's audio is outside the A/V budget (labels written)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("takes", nargs="+", type=Path, help="take files (.mcap)")
    parser.add_argument(
        "--rig", default=None, help="rig file (default: rig.npz beside each take); 'generic'"
    )
    parser.add_argument("--workers", type=int, default=1, help="takes labelled in parallel")
    parser.add_argument("--force", action="store_true", help="relabel complete takes")
    parser.add_argument(
        "--ray", nargs="?", const="auto", default=None, metavar="ADDRESS",
        help="one Ray task per take on the cluster at ADDRESS (default: auto); needs "
        "avrig[cluster] and a folder every node sees (docs/cluster.md)",
    )  # fmt: skip
    parser.add_argument(
        "--landmarks", choices=("auto", "mediapipe", "none"), default="auto",
        help="landmark source (auto: MediaPipe when installed and its model is found)",
    )  # fmt: skip
    parser.add_argument(
        "--landmarker", type=Path, default=None, metavar="PATH",
        help="MediaPipe's face_landmarker.task (default: $AVRIG_FACE_LANDMARKER, "
        "../shared/models/)",
    )  # fmt: skip
    parser.add_argument(
        "--accept-av-offset", action="store_true",
        help="exit 0 even when a take's A/V offset is outside the budget (it is stored with "
        "the labels; `avrig dataset build --apply-av-offset` corrects it)",
    )  # fmt: skip


def resolve_rig(take: Path, rig: str | None) -> Path | str:
    """The rig file for a take: ``--rig``, else ``rig.npz`` in the take's subject folder.

    Raises:
        ConfigError: no rig for the subject.
    """
    from avrig.commands.checks import rig_file
    from capture.errors import ConfigError

    if rig is not None:
        if rig == "generic":
            return "generic"
        return rig_file(Path(rig))
    p = take.parent / "rig.npz"
    if not p.exists():
        raise ConfigError(
            f"subject {take.parent.name!r} has no rig ({p} is missing)",
            hint=f"Run `avrig enroll --subject {take.parent.name}` first, or pass --rig.",
        )
    return rig_file(p)


def _label_one(job: tuple[str, str, dict[str, Any], bool, int, Any]) -> dict[str, Any]:
    take, rig_ref, opts, force, idx, queue = job
    from avrig import __version__
    from fitting.labeller import LabelConfig, label_take
    from fitting.rig import FaceRig, generic_rig

    rig = generic_rig() if rig_ref == "generic" else FaceRig.load(rig_ref)
    cfg = LabelConfig(landmarks=opts["landmarks"], landmark_model=opts.get("landmarker"))

    def progress(done: int, total: int) -> None:
        if queue is not None:
            queue.put((idx, done, total))

    r = label_take(take, rig, cfg, force=force, progress=progress, software_version=__version__)
    return {"take": take, "path": str(r.path), "frames": r.frames, "trusted": r.trusted,
            "depth_frames": r.depth_frames, "landmarks": r.landmark_source,
            "av": r.av_offset, "skipped": r.skipped}  # fmt: skip


def _init_worker() -> None:
    # one BLAS thread per process: N workers use N cores, not N x all of them
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    os.environ["OMP_NUM_THREADS"] = "1"


def run(args: argparse.Namespace) -> int:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from tqdm import tqdm

    from avrig.commands.checks import landmark_choice, readable_take
    from capture.errors import ConfigError
    from fitting.av_offset import AvOffset

    if args.workers < 1:
        raise ConfigError("--workers must be >= 1", hint="Use about one per core.")
    jobs = []
    landmarks, why = landmark_choice(args.landmarks, args.landmarker)
    landmarker = None if args.landmarker is None else str(args.landmarker)
    for take in args.takes:
        readable_take(take)
        rig = resolve_rig(take, args.rig)
        jobs.append((str(take), str(rig), {"landmarks": landmarks, "landmarker": landmarker},
                     args.force))  # fmt: skip
    print(why, file=sys.stderr)
    results: list[dict[str, Any]] = []
    # with --ray the cluster runner draws this same bar itself
    bar = tqdm(
        total=0, unit="frame", desc="labelling", file=sys.stderr, disable=args.ray is not None
    )
    totals: dict[int, int] = {}
    dones: dict[int, int] = {}

    def update(idx: int, done: int, total: int) -> None:
        totals[idx] = total
        dones[idx] = done
        bar.total = sum(totals.values())
        bar.n = sum(dones.values())
        bar.refresh()

    try:
        if args.ray is not None:
            from fitting.label_cluster import LabelJob, label_takes

            results = label_takes(
                [LabelJob(take, rig, o["landmarks"], o["landmarker"], force)
                 for take, rig, o, force in jobs],
                args.ray,
            )  # fmt: skip
        elif args.workers == 1:
            _init_worker()
            for i, j in enumerate(jobs):

                class _Q:
                    def put(self, item: tuple[int, int, int]) -> None:
                        update(*item)

                results.append(_label_one((*j, i, _Q())))
        else:
            ctx = mp.get_context("spawn")
            _init_worker()  # inherited by the spawned workers before numpy loads there
            with ctx.Manager() as manager:
                queue = manager.Queue()
                with ProcessPoolExecutor(args.workers, mp_context=ctx) as pool:
                    futs = [pool.submit(_label_one, (*j, i, queue)) for i, j in enumerate(jobs)]
                    pending = set(futs)
                    while pending:
                        while not queue.empty():
                            update(*queue.get())
                        pending = {f for f in pending if not f.done()}
                        import time

                        time.sleep(0.1)
                    while not queue.empty():
                        update(*queue.get())
                    results = [f.result() for f in futs]
    finally:
        bar.close()
    for r in results:
        kept = " (kept: complete; --force relabels)" if r["skipped"] else ""
        print(f"{r['path']}: {r['frames']} frames ({r['depth_frames']} with depth), "
              f"{r['trusted']} trusted, landmarks: {r['landmarks']}{kept}")  # fmt: skip
        if r["av"] is not None:
            try:
                av = AvOffset.from_dict(r["av"])
                line = av.warning()
                print(f"  {av.summary()}" + (f"  WARNING: {line}" if line else ""))
            except ValueError as e:
                print(f"  A/V: {e}")
        if r["frames"] and r["trusted"] < 0.5 * r["frames"]:
            print(f"  WARNING: only {r['trusted']} of {r['frames']} frames passed the quality gate")
    code, message = av_exit_status([(r["path"], r["av"]) for r in results],
                                   args.accept_av_offset)  # fmt: skip
    if message:
        print(message, file=sys.stderr)
    return code


def av_exit_status(
    takes: list[tuple[str, dict[str, Any] | None]], accept: bool
) -> tuple[int, str | None]:
    """The exit status of ``avrig label`` from each take's A/V record, and what to say.

    A take whose reading is measured (at least ``min_pairs`` agreeing pairs, ``min_margin``
    more than on any rival offset; however uncertain) and outside the budget fails the run
    unless ``accept``; an unmeasurable one is only warned about (a take without /p b/
    cannot be checked)."""
    from fitting.av_offset import BUDGET_EARLY_MS, BUDGET_LATE_MS, AvOffset

    outside = []
    for path, rec in takes:
        try:
            av = AvOffset.from_dict(rec) if rec is not None else None
        except ValueError:
            continue
        if av is not None and av.outside_budget:
            outside.append(f"{path} {av.audio_late_ms:+.1f} ms")
    if not outside:
        return 0, None
    budget = f"-{BUDGET_EARLY_MS:g}/+{BUDGET_LATE_MS:g} ms"
    what = f"{len(outside)} take(s) outside the A/V budget ({budget}): {', '.join(outside)}"
    if accept:
        return 0, what + " (accepted: --accept-av-offset)"
    return EXIT_AV_OUTSIDE_BUDGET, (
        what + ". The labels are written. Fix the microphone's latency and re-record, or "
        "accept with --accept-av-offset and build with `avrig dataset build --apply-av-offset`."
    )
