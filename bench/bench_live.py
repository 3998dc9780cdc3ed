"""Live latency on the simulator at 60 fps, real-time pacing: avrig's share and end to end.

    python bench/bench_live.py --seconds 60 [--noncausal] [--model M.onnx] [--render]
        [--size 1280x720] [--bare] [--busy 2[,0]] [--cores 0,1] [--no-shed | --both]

The honest path by default: every output on (VMC, Live Link Face, MetaHuman Live Link,
CSV, JSON lines, to loopback and a temporary folder) and the preview page serving, at the
OAK's 1280x720 colour size (``--size 640x480`` for a webcam's); ``--bare`` measures the
pipeline alone, as the figures before issue #14 did. ``--busy N`` starts N processes that
spin on the CPU for the whole run, and ``--cores`` pins this process and them to those
cores (``0,1``: two cores shared by the pipeline and the load), so the run shows what
contention does: with shedding (the default) stale frames are dropped and counted by
reason; ``--no-shed`` queues every frame as before. ``--busy 2,0`` and ``--both`` (shedding,
then queueing) run each case back to back in one invocation, on the same pre-rendered loop
and model, and print their figures side by side at the end: the fair comparison on a machine
whose load from others changes. The process's whole CPU time (the worker, the router, the
background detector, the outputs, the preview's encoder) is reported per frame sent, next to
the worker's own and the detector thread's.

The bound of issue #14: with two busy processes on the 2 cores (``--busy 2 --cores 0,1``),
avrig's share p99 within 2 frame intervals (33.3 ms at 60 fps) and every frame sent or shed
with a reason.

The simulated devices run on the host clock (``pacing = "realtime"``), so every message is
handed over when its arrival time comes, with the camera's and the microphone's own latency
(sim config: camera 8 ms + half the 8 ms exposure + jitter, microphone 10 ms transport after
the block's last sample). By default the camera shows a pre-rendered 2 s loop of the
subject (rendered before the clock starts): the raycasting renderer needs about a core per
30 fps, and on a 2-core machine it would take the CPU the pipeline is measured on. The audio
is the simulator's own, live. ``--render`` renders every frame live instead.

Prints per-frame latency percentiles (the definitions are in ``inference/live.py``), CPU
per frame, frames delivered vs sent (no frame may be dropped) and the load average.
"""

from __future__ import annotations

import argparse
import itertools
import multiprocessing as mp
import os
import sys
import tempfile
import time
from contextlib import ExitStack
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

LOOP_FRAMES = 120


def _model(context: str, out: Path) -> Path:
    import torch

    from inference.export import export_onnx
    from inference.features import NormStats
    from inference.model import AVNet, NetConfig

    torch.manual_seed(0)  # latency does not depend on the weights
    return export_onnx(AVNet(NetConfig(context=context)), NormStats.identity(), out)


def _spin(cores: list[int] | None) -> None:
    if cores:
        os.sched_setaffinity(0, cores)
    while True:
        pass


def _outputs(stack: ExitStack, tmp: Path, fps: int) -> tuple[list, object]:
    """Every output avrig has, to loopback ports nobody reads and files in ``tmp``."""
    from avrig.commands.live import preview_mesh
    from inference.outputs import (
        CsvConfig,
        CsvWriter,
        JsonlConfig,
        JsonlWriter,
        LiveLinkConfig,
        LiveLinkSender,
        MetaHumanLinkConfig,
        MetaHumanLinkSender,
        VmcConfig,
        VmcSender,
    )  # fmt: skip
    from inference.preview import PreviewServer

    outs = [
        stack.enter_context(VmcSender(VmcConfig(port=39541))),
        stack.enter_context(LiveLinkSender(LiveLinkConfig(port=11112, fps=fps))),
        stack.enter_context(MetaHumanLinkSender(MetaHumanLinkConfig(port=11113, fps=fps))),
        stack.enter_context(CsvWriter(CsvConfig(tmp / "live.csv", fps=fps))),
        stack.enter_context(JsonlWriter(JsonlConfig(tmp / "live.jsonl"))),
    ]
    preview = stack.enter_context(PreviewServer(port=0, mesh=preview_mesh()))
    return outs, preview


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--model", type=Path, default=None, help="default: an untrained network")
    p.add_argument("--noncausal", action="store_true")
    p.add_argument("--threads", type=int, default=1, help="ONNX Runtime threads")
    p.add_argument("--render", action="store_true", help="render every frame live")
    p.add_argument("--no-background-detection", action="store_true")
    p.add_argument("--size", default="1280x720", help="colour size (webcam: 640x480)")
    p.add_argument("--bare", action="store_true", help="no outputs, no preview")
    p.add_argument("--busy", default="0", help="CPU-spinning processes during the run; "
                   "a list (2,0) runs each case back to back")  # fmt: skip
    p.add_argument("--cores", default=None, help="pin to these cores, e.g. 0,1")
    shed = p.add_mutually_exclusive_group()
    shed.add_argument("--no-shed", action="store_true", help="queue every frame (as before)")
    shed.add_argument("--both", action="store_true", help="shedding, then queueing")
    p.add_argument("--track-thread", choices=("on", "off", "both"), default="off",
                   help="decode and track on a thread of their own (both: each, back to back)")  # fmt: skip
    p.add_argument("--shed-age-ms", default="25", help="LiveConfig.shed_age_ns in ms; a list "
                   "(25,16) runs each back to back")  # fmt: skip
    p.add_argument("--budget-frames", default=None, help="LiveConfig.budget_frames (default: "
                   "LiveConfig's); a list (2,1.75) runs each back to back")  # fmt: skip
    args = p.parse_args(argv)
    width, height = (int(v) for v in args.size.lower().split("x"))
    cores = [int(c) for c in args.cores.split(",")] if args.cores else None
    busy_counts = [int(n) for n in args.busy.split(",")]
    if cores:
        os.sched_setaffinity(0, cores)

    from sim.config import SimConfig
    from sim.devices import SimWorld

    context = "noncausal" if args.noncausal else "causal"
    tmp = Path(tempfile.mkdtemp(prefix="bench_live_"))
    model = args.model or _model(context, tmp / f"{context}.onnx")
    cfg = SimConfig(pacing="realtime", duration_s=args.seconds + 0.5)
    cfg = cfg.replace(**{"camera.width": width, "camera.height": height})
    loop = None
    if not args.render:
        t0 = time.perf_counter()
        pre = SimWorld(cfg.replace(pacing="virtual", duration_s=LOOP_FRAMES / 60 + 1))
        pre.camera.open()
        loop = [pre.camera._render(k) for k in range(LOOP_FRAMES)]
        pre.camera.close()
        print(f"pre-rendered a {LOOP_FRAMES}-frame loop in {time.perf_counter() - t0:.0f} s")
    sheds = [True, False] if args.both else [not args.no_shed]
    tracks = {"on": [True], "off": [False], "both": [True, False]}[args.track_thread]
    rows = []
    ok = True
    from inference.live import LiveConfig

    ages = [float(a) for a in args.shed_age_ms.split(",")]
    budgets = (
        [float(b) for b in args.budget_frames.split(",")]
        if args.budget_frames
        else [LiveConfig.budget_frames]
    )
    for n_busy, shedding, track, age_ms, budget in itertools.product(
        busy_counts, sheds, tracks, ages, budgets
    ):
        case = (f"busy {n_busy}, {'shedding' if shedding else 'queueing'}, "
                f"track thread {'on' if track else 'off'}, shed age {age_ms:g} ms, "
                f"budget {budget:g} frames")  # fmt: skip
        row, good = _run_case(
            args, cfg, model, context, loop, cores, n_busy, shedding, tmp, track,
            round(age_ms * 1e6), budget,
        )  # fmt: skip
        rows.append((case, row))
        ok = ok and good
    if len(rows) > 1:
        print("\nside by side (one invocation, back to back):")
    _print_table(rows)
    return 0 if ok else 1


def _run_case(args, cfg, model, context, loop, cores, n_busy, shedding, tmp, track, age_ns, budget):  # type: ignore[no-untyped-def]
    """One run of the live path on a fresh simulated world; its figures for the table."""
    from inference.live import LiveConfig, run_live
    from sim.devices import SimWorld

    # With the pre-rendered loop the camera must take its frames from ``_render`` (the render
    # threads' path): render worker processes would render every frame live instead, taking
    # the CPU the pipeline is measured on and holding their render-ahead in memory.
    world = SimWorld(cfg, render_processes=2 if loop is None else 0)
    if loop is not None:
        world.camera._render = lambda k: loop[k % LOOP_FRAMES]  # type: ignore[method-assign]
    world.prepare()
    width, height = cfg.camera.width, cfg.camera.height
    live = LiveConfig(
        model_path=model,
        context=context,
        threads=args.threads,
        read_timeout_s=15.0,
        background_detection=not args.no_background_detection,
        shed_stale_frames=shedding,
        track_thread=track,
        shed_age_ns=age_ns,
        budget_frames=budget,
    )
    busy = [mp.Process(target=_spin, args=(cores,), daemon=True) for _ in range(n_busy)]
    for b in busy:
        b.start()
    load0 = os.getloadavg()
    print(f"\nrunning {args.seconds:.0f} s of sim at 60 fps, {width}x{height}, {context} model, "
          f"{'bare' if args.bare else 'all outputs + preview'}, "
          f"{'shedding' if shedding else 'queueing'}, track thread {track}, {n_busy} busy processes, "
          f"cores {cores or 'all'} of {os.cpu_count()}, load average {load0[0]:.1f}")  # fmt: skip
    try:
        with ExitStack() as stack:
            outs, preview = ([], None) if args.bare else _outputs(stack, tmp, 60)
            cpu0 = time.process_time()
            stats = run_live(live, world.camera, world.microphone, outs, preview=preview,
                             status=lambda s: print(s, flush=True))  # fmt: skip
            cpu_s = time.process_time() - cpu0
    finally:
        for b in busy:
            b.terminate()
    load1 = os.getloadavg()
    counts = world.counts()
    print()
    for line in stats.summary_lines():
        print(line)
    print(
        f"rgb frames: generated {counts['rgb'].generated}, delivered by the sim "
        f"{counts['rgb'].delivered}, bundled {stats.n_bundles}, sent {stats.n_outputs}, "
        f"dropped by avrig {stats.dropped_frames}"
    )
    print(f"detections {stats.n_detections} ({stats.n_inline_detections} in line)")
    added = stats.added_ns
    share = np.mean(added <= 8_000_000) * 100 if len(added) else float("nan")
    print(f"frames within 8 ms of their last input: {share:.2f} %")
    two = 2 * 1e9 / 60
    within = np.mean(added <= two) * 100 if len(added) else float("nan")
    print(f"frames within 2 frame intervals (33.3 ms) of their last input: {within:.2f} %")
    shed = sum(stats.shed.values())
    accounted = stats.n_bundles == stats.n_outputs + shed
    print(f"accounting: bundled {stats.n_bundles} = sent {stats.n_outputs} + shed {shed} "
          f"{stats.shed}: {'ok' if accounted else 'MISMATCH'}; audio-only outputs "
          f"{stats.n_audio_only}, hole frames skipped as stale {stats.n_hole_skipped}")  # fmt: skip
    n = max(stats.n_outputs, 1)
    print(f"process CPU per frame sent (all threads): {cpu_s / n * 1e3:.2f} ms; detector thread "
          f"{stats.detector_cpu_ns / n / 1e6:.2f} ms; {cpu_s:.1f} s CPU over {stats.wall_s:.1f} s")  # fmt: skip
    print(f"load average 1 min: {load0[0]:.1f} at start, {load1[0]:.1f} at end")
    lat = stats.latency_ms()
    p99 = lat["added"]["p99"]
    bound = p99 is not None and p99 <= two / 1e6
    print(f"bound (#14): added p99 {p99 if p99 is None else round(p99, 2)} ms "
          f"{'within' if bound else 'NOT within'} 33.3 ms; every frame accounted: {accounted}")  # fmt: skip
    row = {key: lat[key] for key in ("added", "end_to_end", "camera", "microphone", "cpu", "infer")}
    row["extra"] = {
        "sent": f"{stats.n_outputs}/{stats.n_bundles}",
        "shed": " ".join(f"{k} {v}" for k, v in stats.shed.items()),
        "within 33 ms": f"{within:.1f} %",
        "CPU/frame": f"{cpu_s / n * 1e3:.2f} ms",
        "load": f"{load0[0]:.1f}-{load1[0]:.1f}",
    }
    return row, accounted


def _print_table(rows) -> None:  # type: ignore[no-untyped-def]
    names = (
        ("avrig's share (last input -> sent)", "added"),
        ("end to end (mid-exposure -> sent)", "end_to_end"),
        ("camera's own (mid-exposure -> arrival)", "camera"),
        ("microphone's own (last sample -> arrival)", "microphone"),
        ("worker CPU per frame", "cpu"),
        ("ONNX call (wall)", "infer"),
    )

    def cell(d) -> str:  # type: ignore[no-untyped-def]
        return "-" if d["p50"] is None else f"{d['p50']:.2f} / {d['p99']:.2f}"

    print("| figure, p50 / p99 ms | " + " | ".join(case for case, _ in rows) + " |")
    print("|---" * (len(rows) + 1) + "|")
    for name, key in names:
        print(f"| {name} | " + " | ".join(cell(r[key]) for _, r in rows) + " |")
    for key in rows[0][1]["extra"]:
        print(f"| {key} | " + " | ".join(str(r["extra"][key]) for _, r in rows) + " |")


if __name__ == "__main__":
    sys.exit(main())
