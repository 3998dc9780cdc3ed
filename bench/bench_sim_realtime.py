"""Does the simulator keep up with real time (60 RGB + 30 depth frames per second)?

Run: ``python bench/bench_sim_realtime.py [--seconds 30] [--frames 120] [--processes 2]``.

(a) Renderer throughput on the sim's own frame maker (weights and pose from the performance,
    render, JPEG encode): frames/s and CPU ms per frame for RGB only and for the camera's
    60+30 schedule in this process (one thread), then the 60+30 schedule on the pool of
    worker processes the realtime camera uses, with the real-time ratio against 60 fps.
(b) The sim devices at realtime pacing for ``--seconds``: both devices read in two threads,
    as the router reads them; per stream the lateness of each message (hand-over time minus
    its scheduled arrival: p50/p99/max) and how many were more than 20 ms late; the time
    the start waited for rendering ahead; the CPU share of this process and the workers.

The machine's cores may be shared: the load average is printed beside the figures, and the
quiet-machine expectation is stated from CPU time (CPU ms per frame x 60 fps / cores).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: see sim.devices._WORKER_ENV
os.environ.setdefault("DEPTHAI_TELEMETRY", "0")

import argparse
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

RGB_FPS = 60.0


def _proc_cpu_s(pids: list[int]) -> float:
    """User + system CPU seconds of processes (Linux /proc)."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += (int(fields[11]) + int(fields[12])) / tick
    return total


def _pids(ahead: Any) -> list[int]:
    return [p.pid for p in ahead._pool._pool]  # the pool's worker processes


def throughput(frames: int, processes: int, cache: Path | None) -> float:
    """Print (a); return the CPU ms per frame of the 60+30 schedule in one process."""
    from sim.config import SimConfig
    from sim.devices import ProcessRenderAhead, SimWorld

    world = SimWorld(SimConfig(duration_s=frames / RGB_FPS + 1.0), cache_dir=cache)
    maker = world.frame_maker
    r = maker.renderer
    maker(0)  # warm-up: imports, noise bank
    rows: dict[str, tuple[float, float]] = {}
    for name, depth_every in (("rgb only", 0), ("60+30 schedule", 2)):
        wall0, cpu0 = time.perf_counter(), time.thread_time()
        for k in range(frames):
            if depth_every:
                maker(k)  # depth on every other frame, JPEG encode included
            else:
                w, pose = maker.inputs(k)
                r.render(w, pose, float(maker.t_s(k)), np.random.default_rng(k), False)
        wall, cpu = time.perf_counter() - wall0, time.thread_time() - cpu0
        rows[name] = (wall, cpu)
        fps = frames / wall
        print(
            f"  {name:28s} {fps:6.1f} fps wall, {1e3 * cpu / frames:6.2f} CPU ms/frame, "
            f"real-time ratio {fps / RGB_FPS:4.2f}x (load {os.getloadavg()[0]:.1f})"
        )
    if processes > 0:
        ahead = ProcessRenderAhead(maker, frames + 2 * processes, processes)
        try:
            ahead.request(2 * processes)
            for k in range(2 * processes):
                ahead.get(k, 300.0)  # warm-up: spawn, unpickle, imports
            cpu0, wall0 = _proc_cpu_s(_pids(ahead)), time.perf_counter()
            ahead.request(frames + 2 * processes)
            for k in range(2 * processes, frames + 2 * processes):
                ahead.get(k, 300.0)
            wall = time.perf_counter() - wall0
            cpu = _proc_cpu_s(_pids(ahead)) - cpu0
        finally:
            ahead.close()
        fps = frames / wall
        print(
            f"  {'60+30, ' + str(processes) + ' worker processes':28s} {fps:6.1f} fps wall, "
            f"{1e3 * cpu / frames:6.2f} CPU ms/frame, real-time ratio {fps / RGB_FPS:4.2f}x "
            f"(load {os.getloadavg()[0]:.1f})"
        )
    return 1e3 * rows["60+30 schedule"][1] / frames


def realtime(seconds: float, processes: int, cache: Path | None) -> None:
    """Print (b)."""
    from capture.errors import EndOfStream
    from capture.messages import DepthFrame, VideoFrame
    from sim.config import SimConfig
    from sim.devices import SimWorld

    cfg = SimConfig(duration_s=seconds, pacing="realtime")
    world = SimWorld(cfg, cache_dir=cache, render_processes=processes, progress=print)
    t = time.perf_counter()
    world.prepare()
    print(f"  prepare (speech, bake, workers, render-ahead): {time.perf_counter() - t:.1f} s")
    cam_clock, mic_clock = None, None
    late: dict[str, list[float]] = {"rgb": [], "depth": [], "audio": []}
    every = cfg.camera.depth_every

    def pump(dev: Any) -> None:
        nonlocal cam_clock, mic_clock
        with dev:
            cam_clock, mic_clock = world.camera_clock, world.mic_clock
            while True:
                try:
                    m = dev.read(timeout_s=15.0)
                except EndOfStream:
                    return
                now = time.monotonic_ns()
                if isinstance(m, VideoFrame):
                    late["rgb"].append(now - int(cam_clock.arrival(m.stamp.seq, 0)[0]))
                elif isinstance(m, DepthFrame):
                    late["depth"].append(now - int(cam_clock.arrival(m.stamp.seq * every, 1)[0]))
                else:
                    late["audio"].append(now - int(mic_clock.arrival(m.stamp.seq)[0]))

    pids = _pids(world._ahead) if world._ahead is not None else []
    cpu0, wcpu0, wall0 = time.process_time(), _proc_cpu_s(pids), time.perf_counter()
    load0 = os.getloadavg()[0]
    threads = [threading.Thread(target=pump, args=(d,)) for d in (world.camera, world.microphone)]
    for th in threads:
        th.start()
    wcpu1 = wcpu0
    while any(th.is_alive() for th in threads):
        wcpu1 = max(wcpu1, _proc_cpu_s(pids))  # the workers end with the camera
        time.sleep(0.2)
    wall = time.perf_counter() - wall0
    cpu_main, cpu_workers = time.process_time() - cpu0, wcpu1 - wcpu0
    n_cpu = os.cpu_count() or 1
    print(
        f"  {seconds:.0f} s take read in {wall:.1f} s, load {load0:.1f} -> {os.getloadavg()[0]:.1f}"
    )
    for name, values in late.items():
        v = np.asarray(values, dtype=np.float64) / 1e6
        print(
            f"  {name:6s} {len(v):5d} messages, lateness p50 {np.median(v):6.1f} ms, "
            f"p99 {np.percentile(v, 99):7.1f} ms, max {v.max():7.1f} ms, "
            f">20 ms late: {int((v > 20).sum())}"
        )
    print(
        f"  CPU share of {n_cpu} cores: this process {100 * cpu_main / wall / n_cpu:.0f}%, "
        f"workers {100 * cpu_workers / wall / n_cpu:.0f}%"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0, help="realtime take length")
    ap.add_argument("--frames", type=int, default=120, help="frames per throughput run")
    ap.add_argument("--processes", type=int, default=2, help="render worker processes")
    ap.add_argument("--cache", type=Path, default=None, help="speech cache directory")
    ap.add_argument("--skip-throughput", action="store_true")
    args = ap.parse_args()
    n_cpu = os.cpu_count() or 1
    print(f"{n_cpu} CPUs, load average {os.getloadavg()}")
    if not args.skip_throughput:
        print("(a) renderer throughput, 640x400 clean")
        cpu_ms = throughput(args.frames, args.processes, args.cache)
        need = cpu_ms * RGB_FPS / 1e3
        print(
            f"  quiet-machine expectation: 60 fps needs {need:.2f} cores of {n_cpu} "
            f"({cpu_ms:.1f} CPU ms/frame x 60), a real-time ratio of about "
            f"{min(n_cpu, max(args.processes, 1)) / need:.2f}x on {args.processes} workers"
        )
    print(f"(b) sim devices at realtime pacing, {args.seconds:.0f} s")
    realtime(args.seconds, args.processes, args.cache)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
