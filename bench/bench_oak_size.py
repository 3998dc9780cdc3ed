"""The live path's host cost at the OAK's colour size, against the sim's.

    python bench/bench_oak_size.py [--frames 300] [--threads 1]

The sim renders 640x400; an OAK-D's colour camera defaults to 1280x720 (``OakConfig``),
2.9x the pixels, and ``avrig live --backend oak`` gets it as MJPEG (``record_jpeg``), so the
host decodes every frame. Per frame size (1280x720, the sim's 640x400, and 640x360: the same
camera asked for a half-size ISP output, ``OakConfig(rgb_width=640, rgb_height=360)``), on
synthetic frames (a drawn face swaying, sensor noise; the face the same share of the frame)
encoded at the device's MJPEG quality (92), one OpenCV thread:

- JPEG decode (``VideoFrame.bgr()``: ``cv2.imdecode``), and the decode at half size
  (``IMREAD_REDUCED_COLOR_2``: libjpeg's DCT scaling, for a host that records full size but
  tracks at half);
- NV12 -> BGR (what ``live_frames`` costs instead of a decode);
- face tracking (the live path's ``BackgroundDetectTracker``, its default config);
- the live worker's per-frame cost without audio: decode + track + the network (an untrained
  export of the paper's network, ONNX Runtime, ``--threads``).

Prints median / p99 / mean CPU ms per frame (the process's, background detection thread
included: the machine is shared, and wall time would measure the neighbours) and the share of the 60 fps budget (16.7 ms) the
whole path takes on one core.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

SIZES = ((1280, 720, "OAK default"), (640, 400, "sim"), (640, 360, "OAK, half-size ISP output"))
BUDGET_MS = 1000.0 / 60.0


def _stats(ms: list[float]) -> str:
    a = np.asarray(ms)
    return f"{np.median(a):6.2f} {np.percentile(a, 99):6.2f} {a.mean():6.2f}"


def _timed(fn, items) -> tuple[list[float], list]:
    """CPU ms of the process per call (the machine is shared: wall time measures the
    neighbours; this counts the tracker's background detection thread too), and the results."""
    ms, out = [], []
    for x in items:
        t0 = time.process_time()
        out.append(fn(x))
        ms.append((time.process_time() - t0) * 1e3)
    return ms, out


def _track(video: list[np.ndarray]) -> tuple[list[float], list]:
    from inference.live import BackgroundDetectTracker

    with BackgroundDetectTracker() as tr:
        stamps = iter(range(len(video)))
        return _timed(lambda f: tr.update(f, next(stamps) * 16_666_667), video)


def _live(jpegs: list[bytes], model, mel: np.ndarray) -> list[float]:
    """The live worker's frame without audio: decode, track, the network."""
    from inference.live import BackgroundDetectTracker

    with BackgroundDetectTracker() as tr:
        stamps = iter(range(len(jpegs)))

        def one(j: bytes) -> None:
            f = cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_COLOR)
            t = tr.update(f, next(stamps) * 16_666_667)
            crop = t.crop if t.found and t.crop is not None else np.zeros((128, 128), np.uint8)
            model.predict(crop, mel, audio_present=True, video_present=bool(t.found))

        ms, _ = _timed(one, jpegs)
    return ms


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--threads", type=int, default=1, help="ONNX Runtime threads")
    args = ap.parse_args()
    cv2.setNumThreads(1)

    import torch
    from bench_face_track import drawn_face, frames

    from inference.export import export_onnx
    from inference.features import CONTEXT_FRAMES, N_MELS, NormStats
    from inference.model import AVNet, NetConfig
    from inference.runtime import OnnxModel

    torch.manual_seed(0)
    onnx = export_onnx(AVNet(NetConfig(context="causal")), NormStats.identity(),
                       Path(tempfile.mkdtemp(prefix="bench_oak_")) / "causal.onnx")  # fmt: skip
    model = OnnxModel(onnx, threads=args.threads)
    mel = np.zeros((CONTEXT_FRAMES["causal"], N_MELS), np.float32)
    import os

    print(f"{args.frames} frames per size, one OpenCV thread, ONNX Runtime {args.threads} "
          f"thread(s), load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs; "
          "CPU ms per frame (the process's): median p99 mean")  # fmt: skip
    rows = []
    for w, h, what in SIZES:
        video = frames(drawn_face(h, w), args.frames, np.random.default_rng(2))
        jpegs = [
            cv2.imencode(".jpg", f, [cv2.IMWRITE_JPEG_QUALITY, 92])[1].tobytes() for f in video
        ]
        nv12 = [cv2.cvtColor(f, cv2.COLOR_BGR2YUV_I420) for f in video]  # same bytes as NV12
        dec_ms, decoded = _timed(lambda j: cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_COLOR), jpegs)  # fmt: skip
        half_ms, _ = _timed(
            lambda j: cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_REDUCED_COLOR_2), jpegs
        )
        nv_ms, _ = _timed(lambda y: cv2.cvtColor(y, cv2.COLOR_YUV2BGR_I420), nv12)
        track_ms, tracks = _track(decoded)
        found = sum(t.found for t in tracks)
        live_ms = _live(jpegs, model, mel)
        kb = np.mean([len(j) for j in jpegs]) / 1024
        print(f"\n{w}x{h} ({what}), JPEG {kb:.0f} kB, face found in {found}/{len(tracks)} frames")
        print(f"  JPEG decode            {_stats(dec_ms)}")
        print(f"  JPEG decode, half size {_stats(half_ms)}")
        print(f"  NV12 -> BGR            {_stats(nv_ms)}")
        print(f"  face tracking          {_stats(track_ms)}")
        print(f"  live path (no audio)   {_stats(live_ms)}  = {np.mean(live_ms) / BUDGET_MS:.0%} "
              "of the 60 fps budget")  # fmt: skip
        rows.append((w, h, np.mean(dec_ms), np.mean(track_ms), np.mean(live_ms)))
    base = rows[1]
    print("\n| size | decode ms | tracking ms | live path ms | vs sim |\n|---|---|---|---|---|")
    for w, h, d, t, lv in rows:
        print(f"| {w}x{h} | {d:.2f} | {t:.2f} | {lv:.2f} | {lv / base[4]:.2f}x |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
