"""How fast the sim renders against the camera's real-time schedule (60 RGB + 30 depth fps).

Run: ``python bench/bench_render.py`` (``--help`` for the options). Prints, for the default
640x400 clean render of a talking, moving subject:

* per-stage milliseconds per frame (pose, cast, paint, shade, sensor, depth, landmarks);
* frames per second for RGB only, for RGB + depth on every frame, and for the device's
  schedule (depth on every other RGB frame), with the real-time ratio against 60 fps;
* the same schedule rendered by a pool of worker processes (``render`` is pure and the
  renderer pickles), which is how the sim device can keep ahead of real time.

The machine's cores may be shared: the figures are wall time, and CPU time per frame is
printed beside them so a loaded machine shows as CPU time below wall time.
"""

from __future__ import annotations

import os

# One BLAS thread, set before numpy loads: on 2 shared cores a second OpenBLAS thread spins
# (rig.shape's product costs 8 ms of CPU with two threads, 0.2 ms with one).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("DEPTHAI_TELEMETRY", "0")

import argparse
import math
import multiprocessing as mp
import time
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from sim.render import Renderer

RGB_FPS = 60.0
DEPTH_EVERY = 2  # 30 depth fps: a depth frame with every other RGB frame

_WORKER: dict[str, Renderer] = {}


def performance(i: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Weights and pose of frame ``i`` at 60 fps: speech-like jaw and lips, blinks, a head
    that sways by up to 12 deg of yaw."""
    t = i / RGB_FPS
    w = np.zeros(52)
    w[17] = 0.25 + 0.25 * math.sin(2 * math.pi * 3.1 * t)  # jawOpen
    w[19] = 0.3 * max(0.0, math.sin(2 * math.pi * 1.3 * t))  # mouthFunnel
    w[23] = w[24] = 0.3 + 0.2 * math.sin(2 * math.pi * 0.4 * t)  # smile
    w[0] = w[7] = 1.0 if (t % 3.0) < 0.12 else 0.0  # blink every 3 s
    w[43] = 0.2 + 0.2 * math.sin(2 * math.pi * 0.3 * t)  # browInnerUp
    pose = np.array(
        [
            0.08 * math.sin(2 * math.pi * 0.21 * t),
            math.radians(12) * math.sin(2 * math.pi * 0.17 * t),
            0.05 * math.sin(2 * math.pi * 0.13 * t),
            20 * math.sin(2 * math.pi * 0.11 * t),
            10 * math.sin(2 * math.pi * 0.07 * t),
            600 + 30 * math.sin(2 * math.pi * 0.05 * t),
        ]
    )
    return w, pose, t


def build(condition: str, width: int, height: int, subject_seed: int, threads: int) -> Renderer:
    from sim.render import RenderConfig, Renderer, oak_d_calibration
    from sim.subject import make_subject

    subject = make_subject(subject_seed)
    cfg = RenderConfig(width=width, height=height, condition=condition, cast_threads=threads)
    return Renderer(oak_d_calibration(width, height), subject.rig, subject.palette, cfg)


def run_loop(renderer: Renderer, n: int, depth_every: int) -> tuple[float, float, dict[str, float]]:
    """Render n frames; depth on every ``depth_every``-th (0: never). Returns wall s, CPU s,
    stage seconds."""
    rng = np.random.default_rng(0)
    stages: dict[str, float] = {}
    renderer.render(*performance(0), rng, True)  # warm-up (imports, noise bank)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    for i in range(n):
        w, pose, t = performance(i)
        with_depth = depth_every > 0 and i % depth_every == 0
        renderer.render(w, pose, t, rng, with_depth, timings=stages)
    return time.perf_counter() - wall0, time.process_time() - cpu0, stages


def _init_worker(renderer: Renderer) -> None:
    _WORKER["renderer"] = renderer


def _render_one(i: int) -> int:
    r = _WORKER["renderer"]
    w, pose, t = performance(i)
    res = r.render(w, pose, t, np.random.default_rng(i), i % DEPTH_EVERY == 0)
    return int(res.bgr[0, 0, 0])


def run_pool(renderer: Renderer, n: int, workers: int) -> float:
    ctx = mp.get_context("spawn")
    with ctx.Pool(workers, initializer=_init_worker, initargs=(renderer,)) as pool:
        pool.map(_render_one, range(workers * 2))  # warm-up
        t0 = time.perf_counter()
        for _ in pool.imap(_render_one, range(n), chunksize=4):
            pass
        return time.perf_counter() - t0


def write_grid(path: str, subject_seed: int) -> None:
    """The five conditions side by side (top: colour with landmarks, bottom: depth)."""
    import cv2

    from sim.render import CONDITIONS, RenderConfig, Renderer, bake_rig, oak_d_calibration
    from sim.subject import make_subject

    subject = make_subject(subject_seed)
    bake = bake_rig(subject.rig)
    cal = oak_d_calibration()
    w, pose, t = performance(50)
    top, bottom = [], []
    for condition in CONDITIONS:
        r = Renderer(cal, subject.rig, subject.palette, RenderConfig(condition=condition), bake)
        res = r.render(w, pose, t, np.random.default_rng(0), True)
        img = res.bgr.copy()
        for (x, y), seen in zip(res.landmarks_2d, res.landmarks_visible, strict=True):
            cv2.circle(img, (round(x), round(y)), 1, (0, 255, 0) if seen else (0, 0, 255), -1)
        assert res.depth_mm is not None
        d = res.depth_mm.astype(np.float32)
        depth = cv2.applyColorMap(
            np.clip((d - 450.0) / 1500.0 * 255.0, 0, 255).astype(np.uint8), cv2.COLORMAP_TURBO
        )
        depth[d == 0] = 0
        for im, row in ((img, top), (depth, bottom)):
            crop = im[50:350, 195:445].copy()
            cv2.putText(crop, condition, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255))
            row.append(crop)
    grid = np.vstack([np.hstack(top), np.hstack(bottom)])
    cv2.imwrite(path, grid, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"wrote {path}")


GALLERY_SEEDS = (16, 2, 3, 7, 4, 19)  # Monk 1.4 .. 9.7, with beards, stubble, glasses
GALLERY_FACES = (
    {},
    {"jawOpen": 0.45, "mouthFunnel": 0.3, "browInnerUp": 0.3},
    {"mouthSmileLeft": 0.8, "mouthSmileRight": 0.7, "cheekSquintLeft": 0.4, "jawOpen": 0.15},
    {"eyeBlinkLeft": 1.0, "eyeBlinkRight": 1.0, "mouthPressLeft": 0.6, "mouthPressRight": 0.6},
    {"eyeLookOutLeft": 0.8, "eyeLookInRight": 0.8, "mouthPucker": 0.8, "browDownLeft": 0.5},
    {"jawOpen": 0.6, "tongueOut": 0.7},
)


def write_gallery(path: str) -> None:
    """Subjects of the sim's generator (rows) with expressions (columns), clean light."""
    import cv2

    from fitting.arkit import INDEX
    from sim.render import RenderConfig, Renderer, oak_d_calibration
    from sim.subject import make_subject

    rows = []
    for seed in GALLERY_SEEDS:
        s = make_subject(seed)
        r = Renderer(oak_d_calibration(), s.face, s.palette, RenderConfig(cast_threads=1))
        row = []
        for k, face in enumerate(GALLERY_FACES):
            w = np.zeros(52)
            for name, v in face.items():
                w[INDEX[name]] = v
            pose = np.array([0.03, 0.18 * math.sin(1.7 * k + seed), 0.0, 0.0, 0.0, 520.0])
            res = r.render(w, pose, 0.3, np.random.default_rng(k), False)
            crop = res.bgr[40:360, 200:440].copy()
            if k == 0:
                idn = s.identity
                label = f"{s.name} Monk {idn.monk_tone:.1f}"
                cv2.putText(crop, label, (5, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255))
            row.append(crop)
        rows.append(np.hstack(row))
    cv2.imwrite(path, np.vstack(rows), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"wrote {path}")


def run_ab(subject_seed: int, n: int) -> None:
    """The sim face against the labeller's generic rig (the mesh the sim rendered before it
    had its own face: 11.6 k vertices, painted), frame by frame in one process with one cast
    thread, so both see the same load; thread CPU ms per frame and the stage breakdown."""
    from fitting.rig import Region as RigRegion
    from fitting.rig import generic_rig
    from sim.render import RenderConfig, Renderer, oak_d_calibration
    from sim.subject import make_subject

    s = make_subject(subject_seed)
    cal = oak_d_calibration()
    cfg = RenderConfig(cast_threads=1)
    rig_palette = {
        RigRegion[r.name]: c for r, c in s.palette.items() if r.name in RigRegion.__members__
    }
    pair = {
        "sim face": Renderer(cal, s.face, s.palette, cfg),
        "generic rig": Renderer(cal, generic_rig(), rig_palette, cfg),
    }
    cpu = {k: 0.0 for k in pair}
    stages: dict[str, dict[str, float]] = {k: {} for k in pair}
    rng = {k: np.random.default_rng(0) for k in pair}
    for k, r in pair.items():
        r.render(*performance(0), rng[k], True)  # warm-up
    for i in range(n):
        w, pose, t = performance(i)
        for k, r in pair.items():
            c0 = time.thread_time()
            r.render(w, pose, t, rng[k], i % DEPTH_EVERY == 0, timings=stages[k])
            cpu[k] += time.thread_time() - c0
    for k in pair:
        br = "  ".join(f"{name} {1e3 * v / n:.2f}" for name, v in stages[k].items())
        print(f"A/B {k:12s} {1e3 * cpu[k] / n:6.2f} ms CPU/frame (60+30 schedule) | {br}")
    print(
        f"A/B ratio sim face / generic rig: {cpu['sim face'] / cpu['generic rig']:.2f}, "
        f"load average {os.getloadavg()[0]:.1f}"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=240)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=400)
    ap.add_argument("--condition", default="clean")
    ap.add_argument("--subject", type=int, default=1)
    ap.add_argument("--workers", type=int, default=2, help="processes for the pool run (0: skip)")
    ap.add_argument(
        "--threads", type=int, default=0, help="open3d cast threads in-process (0: all cores)"
    )
    ap.add_argument("--grid", help="write the conditions grid PNG here and exit")
    ap.add_argument("--ab", action="store_true",
                    help="A/B the sim face against the generic rig's mesh in one process and exit")  # fmt: skip
    ap.add_argument("--gallery", help="write the subjects gallery PNG here and exit")
    args = ap.parse_args()
    if args.gallery:
        write_gallery(args.gallery)
        return 0
    if args.grid:
        write_grid(args.grid, args.subject)
        return 0
    if args.ab:
        run_ab(args.subject, args.frames)
        return 0

    r = build(args.condition, args.width, args.height, args.subject, threads=args.threads)
    n_faces = len(r.rig.faces)
    print(
        f"renderer {args.width}x{args.height} {args.condition}, sim face {len(r.rig.neutral_mm)} "
        f"vertices / {n_faces} faces, {os.cpu_count()} CPUs, {args.frames} frames, "
        f"load average {os.getloadavg()[0]:.1f}"
    )
    results = {}
    for name, every in (("rgb only", 0), ("rgb + depth", 1), ("60+30 schedule", DEPTH_EVERY)):
        wall, cpu, stages = run_loop(r, args.frames, every)
        ms = 1e3 * wall / args.frames
        results[name] = ms
        br = "  ".join(f"{k} {1e3 * v / args.frames:.2f}" for k, v in stages.items())
        print(
            f"{name:15s} {ms:6.2f} ms/frame wall ({1e3 / ms:5.1f} fps), "
            f"{1e3 * cpu / args.frames:6.2f} ms CPU | {br}"
        )
    ratio = (1e3 / results["60+30 schedule"]) / RGB_FPS
    print(f"real-time ratio, one process (60 RGB + 30 depth fps): {ratio:.2f}x")
    if args.workers > 0:
        r1 = build(args.condition, args.width, args.height, args.subject, threads=1)
        wall = run_pool(r1, args.frames, args.workers)
        fps = args.frames / wall
        print(
            f"pool of {args.workers} workers (1 cast thread each): {1e3 / fps:.2f} ms/frame, "
            f"{fps:.1f} fps, real-time ratio {fps / RGB_FPS:.2f}x"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
