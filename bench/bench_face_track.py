"""Time the face tracker per frame: tracking frames, detection frames, and the average.

    python bench/bench_face_track.py                 # drawn face, 600 frames at 640x400
    python bench/bench_face_track.py --sim           # a rendered sim face instead (slower start)

Prints wall and CPU milliseconds per frame (median, p99, mean), split by frames that ran the
detector and frames that only tracked, and the Haar detector's own cost at full size and
on the working copy. The live budget is about 2 ms per frame on average.
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from inference.face_track import FaceTrackConfig, FaceTracker


def drawn_face(h: int = 400, w: int = 640) -> np.ndarray:
    rng = np.random.default_rng(1)
    img = cv2.GaussianBlur(rng.normal(100, 20, (h, w, 3)).clip(0, 255).astype(np.uint8), (0, 0), 3)
    cx, cy, s = w // 2, h // 2, h // 4
    cv2.ellipse(img, (cx, cy), (int(0.75 * s), s), 0, 0, 360, (150, 175, 205), -1)
    for side in (-1, 1):
        ex, ey = cx + int(side * 0.33 * s), cy - int(0.2 * s)
        cv2.ellipse(img, (ex, ey), (int(0.17 * s), int(0.08 * s)), 0, 0, 360, (235, 235, 235), -1)
        cv2.circle(img, (ex, ey), int(0.07 * s), (40, 30, 30), -1)
        cv2.ellipse(img, (ex, ey - int(0.16 * s)), (int(0.2 * s), int(0.05 * s)), 0, 0, 360, (40, 50, 60), -1)  # fmt: skip
    cv2.ellipse(img, (cx, cy + int(0.15 * s)), (int(0.08 * s), int(0.14 * s)), 0, 0, 360, (120, 140, 175), -1)  # fmt: skip
    cv2.ellipse(img, (cx, cy + int(0.5 * s)), (int(0.28 * s), int(0.08 * s)), 0, 0, 360, (70, 60, 150), -1)  # fmt: skip
    return cv2.GaussianBlur(img, (5, 5), 1.2)


def sim_face() -> np.ndarray:
    from sim.render import Renderer, oak_d_calibration
    from sim.subject import make_subject

    subject = make_subject(3)
    renderer = Renderer(oak_d_calibration(), subject.rig, subject.palette)
    frame = renderer.render(
        np.zeros(52), [0, 0, 0, 0, 0, 600], 0.0, np.random.default_rng(0), False
    )
    return frame.bgr


def frames(base: np.ndarray, n: int, rng: np.random.Generator) -> list[np.ndarray]:
    """A face swaying sideways (+-30 px, 2 s period) and nodding slightly, with sensor noise."""
    out = []
    h, w = base.shape[:2]
    for k in range(n):
        dx, dy = 30 * np.sin(2 * np.pi * k / 120), 8 * np.sin(2 * np.pi * k / 90)
        m = np.float32([[1, 0, dx], [0, 1, dy]])
        img = cv2.warpAffine(base, m, (w, h), borderMode=cv2.BORDER_REFLECT)
        noise = 2.0 * rng.standard_normal(img.shape, dtype=np.float32)
        out.append(np.clip(img + noise, 0, 255).astype(np.uint8))
    return out


def stats(ms: np.ndarray) -> str:
    if ms.size == 0:
        return "n=0"
    return f"n={ms.size:4d} median {np.median(ms):6.2f}  p99 {np.percentile(ms, 99):6.2f}  mean {ms.mean():6.2f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim", action="store_true", help="track a rendered sim face")
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--work-width", type=int, default=FaceTrackConfig().work_width_px)
    args = ap.parse_args()
    cv2.setNumThreads(1)  # the live pipeline's budget is per core; keep the figure honest
    base = sim_face() if args.sim else drawn_face()
    video = frames(base, args.frames, np.random.default_rng(2))

    cfg = FaceTrackConfig(work_width_px=args.work_width)
    wall, cpu, det = [], [], []
    lost = 0
    with FaceTracker(cfg) as tr:
        for k, img in enumerate(video):
            t0, c0 = time.perf_counter(), time.process_time()
            t = tr.update(img, k * 16_666_667)
            wall.append((time.perf_counter() - t0) * 1e3)
            cpu.append((time.process_time() - c0) * 1e3)
            det.append(t.detected)
            lost += not t.found
    wall_a, cpu_a, det_a = np.array(wall), np.array(cpu), np.array(det)
    print(f"face tracker, {args.frames} frames {base.shape[1]}x{base.shape[0]}, "
          f"work width {cfg.work_width_px} px, redetect every {cfg.redetect_every_frames}, "
          f"{'sim' if args.sim else 'drawn'} face; frames lost: {lost}")  # fmt: skip
    print(f"  wall ms, tracking frames : {stats(wall_a[~det_a])}")
    print(f"  wall ms, detection frames: {stats(wall_a[det_a])}")
    print(f"  wall ms, all frames      : {stats(wall_a)}")
    print(f"  cpu  ms, all frames      : {stats(cpu_a)}")

    casc = cv2.CascadeClassifier(cv2.data.haarcascades + "haarcascade_frontalface_default.xml")
    grey = cv2.cvtColor(base, cv2.COLOR_BGR2GRAY)
    for width in (grey.shape[1], cfg.work_width_px):
        img = cv2.resize(grey, (width, round(grey.shape[0] * width / grey.shape[1])))
        min_px = max(20, int(cfg.min_face_frac * img.shape[0]))
        t0 = time.perf_counter()
        for _ in range(5):
            casc.detectMultiScale(img, scaleFactor=1.1, minNeighbors=5, minSize=(min_px, min_px))
        print(
            f"  Haar detect at {width:4d} px wide: {(time.perf_counter() - t0) / 5 * 1e3:6.1f} ms"
        )


if __name__ == "__main__":
    main()
