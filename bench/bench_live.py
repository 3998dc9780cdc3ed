"""Live latency on the simulator at 60 fps, real-time pacing: avrig's share and end to end.

    python bench/bench_live.py --seconds 60 [--noncausal] [--model M.onnx] [--render]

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
import os
import sys
import tempfile
import time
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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--model", type=Path, default=None, help="default: an untrained network")
    p.add_argument("--noncausal", action="store_true")
    p.add_argument("--threads", type=int, default=1, help="ONNX Runtime threads")
    p.add_argument("--render", action="store_true", help="render every frame live")
    p.add_argument("--no-background-detection", action="store_true")
    args = p.parse_args(argv)

    from inference.live import LiveConfig, run_live
    from sim.config import SimConfig
    from sim.devices import SimWorld

    context = "noncausal" if args.noncausal else "causal"
    tmp = Path(tempfile.mkdtemp(prefix="bench_live_"))
    model = args.model or _model(context, tmp / f"{context}.onnx")
    cfg = SimConfig(pacing="realtime", duration_s=args.seconds + 0.5)
    # With the pre-rendered loop the camera must take its frames from ``_render`` (the render
    # threads' path): render worker processes would render every frame live instead, taking
    # the CPU the pipeline is measured on and holding their render-ahead in memory.
    world = SimWorld(cfg, render_processes=2 if args.render else 0)
    if not args.render:
        t0 = time.perf_counter()
        pre = SimWorld(cfg.replace(pacing="virtual", duration_s=LOOP_FRAMES / 60 + 1))
        pre.camera.open()
        loop = [pre.camera._render(k) for k in range(LOOP_FRAMES)]
        pre.camera.close()
        world.camera._render = lambda k: loop[k % LOOP_FRAMES]  # type: ignore[method-assign]
        print(f"pre-rendered a {LOOP_FRAMES}-frame loop in {time.perf_counter() - t0:.0f} s")
    world.prepare()
    live = LiveConfig(
        model_path=model,
        context=context,
        threads=args.threads,
        read_timeout_s=15.0,
        background_detection=not args.no_background_detection,
    )
    load0 = os.getloadavg()
    print(f"running {args.seconds:.0f} s of sim at 60 fps, {context} model, "
          f"{os.cpu_count()} CPUs, load average {load0[0]:.1f}")  # fmt: skip
    stats = run_live(live, world.camera, world.microphone, status=lambda s: print(s, flush=True))
    load1 = os.getloadavg()
    counts = world.counts()
    print()
    for line in stats.summary_lines():
        print(line)
    lat = stats.latency_ms()
    print(
        f"rgb frames: generated {counts['rgb'].generated}, delivered by the sim "
        f"{counts['rgb'].delivered}, bundled {stats.n_bundles}, sent {stats.n_outputs}, "
        f"dropped by avrig {stats.dropped_frames}"
    )
    print(f"detections {stats.n_detections} ({stats.n_inline_detections} in line)")
    share = np.mean(stats.added_ns <= 8_000_000) * 100 if len(stats.added_ns) else float("nan")
    print(f"frames within 8 ms of their last input: {share:.2f} %")
    print(f"load average 1 min: {load0[0]:.1f} at start, {load1[0]:.1f} at end")
    print(
        "| figure | p50 ms | p99 ms |\n|---|---|---|\n"
        + "\n".join(
            f"| {name} | {lat[key]['p50']:.2f} | {lat[key]['p99']:.2f} |"
            for name, key in (
                ("avrig's share (last input -> sent)", "added"),
                ("end to end (mid-exposure -> sent)", "end_to_end"),
                ("camera's own (mid-exposure -> arrival)", "camera"),
                ("microphone's own (last sample -> arrival)", "microphone"),
                ("worker CPU per frame", "cpu"),
                ("ONNX call (wall)", "infer"),
            )
            if lat[key]["p50"] is not None
        )
    )
    return 0 if stats.dropped_frames == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
