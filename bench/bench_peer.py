"""Peer comparison on a held-out sim take: MediaPipe Face Landmarker blendshapes vs avrig's model.

    python bench/bench_peer.py [--demo-dir ~/.cache/avrig/demo] [--take T.mcap --model M.onnx]

Both see the same recorded frames; MediaPipe video only (its own blendshape head), avrig
through the live path (``run_live`` on a replay as fast as possible: synchroniser, tracker,
streaming log-mel, ONNX, smoothing). Against the sim's ground truth (``<take>.truth.npz``):

* mouth-control error: mean absolute error over the 31 speech controls (jaw, mouth, cheeks,
  tongue), per frame, then averaged;
* lip-closure hit rate: of the frames where the truth has the lips closed
  (``jawOpen - mouthClose <= 0.02``, sim/visemes.py's rule), the share predicted closed by
  the same rule;
* CPU time per frame (process CPU, this thread for MediaPipe; the live worker's for avrig).

Needs MediaPipe's model (``../shared/models/face_landmarker.task``).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

CLOSED = 0.02


def closure_hits(pred: np.ndarray, truth: np.ndarray) -> tuple[float, int]:
    from fitting.arkit import INDEX

    j, c = INDEX["jawOpen"], INDEX["mouthClose"]
    closed = truth[:, j] - truth[:, c] <= CLOSED
    if not closed.any():
        return float("nan"), 0
    hit = pred[closed, j] - pred[closed, c] <= CLOSED
    return float(hit.mean()), int(closed.sum())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--demo-dir", type=Path, default=Path.home() / ".cache" / "avrig" / "demo")
    p.add_argument("--take", type=Path, default=None)
    p.add_argument("--model", type=Path, default=None)
    p.add_argument("--mediapipe-model", type=Path, default=None)
    args = p.parse_args(argv)

    from fitting.arkit import SPEECH_INDICES
    from fitting.landmarks import MediaPipeLandmarks
    from inference.live import LiveConfig, run_live
    from sync.replay import SessionReplay

    model = args.model or args.demo_dir / "model.onnx"
    take = args.take
    if take is None:
        held = sorted((args.demo_dir / "takes").glob("*/*.mcap"))
        take = held[-1]  # the demo's held-out subject is the last one
    truth = np.load(take.with_name(take.stem + ".truth.npz"))
    t_bs = truth["blendshapes"]
    speech = list(SPEECH_INDICES)

    # avrig through the live path
    frames = []
    with SessionReplay(take, speed=None) as replay:
        stats = run_live(
            LiveConfig(model_path=model, virtual_time=True, read_timeout_s=5.0),
            replay.camera,
            replay.microphone,
            on_frame=frames.append,
        )
    seq = np.array([f.seq for f in frames])
    pred_av = np.stack([f.blendshapes for f in frames])
    cpu_av = float(np.median(stats.cpu_ns)) / 1e6

    # MediaPipe on the same frames
    mp_default = Path(__file__).resolve().parents[2] / "shared" / "models" / "face_landmarker.task"
    mp = MediaPipeLandmarks(args.mediapipe_model or mp_default, video=True)
    mp_seq, mp_bs, mp_cpu = [], [], []
    with SessionReplay(take, speed=None) as replay, replay.camera as cam:
        from capture.messages import VideoFrame
        from sync.replay import EndOfStream

        t_ms = 0
        while True:
            try:
                msg = cam.read(5.0)
            except EndOfStream:
                break
            if not isinstance(msg, VideoFrame):
                continue
            bgr = msg.bgr()
            t_ms = (
                max(t_ms + 1, msg.stamp.t_host_ns // 1_000_000)
                if msg.stamp.t_host_ns
                else t_ms + 17
            )
            c0 = time.thread_time_ns()
            lm = mp.detect(bgr, t_ms)
            mp_cpu.append(time.thread_time_ns() - c0)
            if lm is not None and getattr(lm, "blendshapes", None) is not None:
                mp_seq.append(msg.stamp.seq)
                mp_bs.append(np.asarray(lm.blendshapes, np.float64))
    mp.close()
    rows = []
    for name, s, pred, cpu in (
        ("avrig (causal, live path)", seq, pred_av, cpu_av),
        (
            "MediaPipe Face Landmarker (video)",
            np.array(mp_seq),
            np.stack(mp_bs),
            float(np.median(mp_cpu)) / 1e6,
        ),
    ):
        ok = s < len(t_bs)
        tr = t_bs[s[ok]]
        pr = pred[ok]
        mae = float(np.abs(pr[:, speech] - tr[:, speech]).mean())
        hit, n_closed = closure_hits(pr, tr)
        rows.append((name, len(pr), mae, hit, n_closed, cpu))
    print(f"take {take} ({len(t_bs)} frames), model {model}")
    print("| system | frames | mouth MAE | lip-closure hits | CPU ms/frame (p50) |")
    print("|---|---|---|---|---|")
    for name, n, mae, hit, n_closed, cpu in rows:
        print(f"| {name} | {n} | {mae:.3f} | {100 * hit:.0f} % of {n_closed} | {cpu:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
