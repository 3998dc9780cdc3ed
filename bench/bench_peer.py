"""Peer comparison on held-out sim takes: MediaPipe Face Landmarker blendshapes vs avrig's model.

    python bench/bench_peer.py [--demo-dir ~/.cache/avrig/demo] [--take T.mcap ...] [--model M.onnx]

Without ``--take``: the demo's held-out take (the last subject's ``take0.mcap`` under
``DEMO_DIR/takes``) and any other ``take*.mcap`` of that subject. Both systems see the same
recorded frames; MediaPipe video only (its own blendshape head), avrig through the live path
(``run_live`` on a replay as fast as possible: synchroniser, tracker, streaming log-mel,
ONNX, smoothing). Against the sim's ground truth (``<take>.truth.npz``, matched by RGB
sequence number), pooled over all frames of all takes:

* mouth-control error: mean absolute error over the 31 speech controls (jaw, mouth, cheeks,
  tongue), and on jawOpen alone with its correlation;
* lip-closure hit rate: of the frames where the truth has the lips closed
  (``jawOpen - mouthClose <= 0.02``, sim/visemes.py's rule), the share predicted closed by
  the same rule; and the false-closure rate: of the frames where the truth has them open,
  the share predicted closed (a system that always says "closed" hits 100 %);
* CPU time per frame, p50 (the live worker's thread for avrig: tracking, log-mel, network,
  smoothing; the calling thread of MediaPipe's ``detect_for_video``).

A row "all zeros (neutral face)" is the error of predicting no mouth motion at all, for scale.
Needs MediaPipe's model (``../shared/models/face_landmarker.task``, or --mediapipe-model).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

CLOSED = 0.02


def closures(pred: np.ndarray, truth: np.ndarray) -> tuple[float, int, float]:
    """(hit rate on truly closed frames, their count, false-closure rate on open ones)."""
    from fitting.arkit import INDEX

    j, c = INDEX["jawOpen"], INDEX["mouthClose"]
    closed = truth[:, j] - truth[:, c] <= CLOSED
    said = pred[:, j] - pred[:, c] <= CLOSED
    hit = float(said[closed].mean()) if closed.any() else float("nan")
    false = float(said[~closed].mean()) if (~closed).any() else float("nan")
    return hit, int(closed.sum()), false


def held_out_takes(demo_dir: Path) -> list[Path]:
    """The demo's held-out subject's speech takes (not labels, not enrollment)."""
    subjects = sorted(p for p in (demo_dir / "takes").iterdir() if p.is_dir())
    if not subjects:
        raise SystemExit(f"no takes under {demo_dir / 'takes'}: run `avrig demo` first")
    return sorted(p for p in subjects[-1].glob("take*.mcap") if p.name.count(".") == 1)


def run_avrig(take: Path, model: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(seq, (N, 52) predictions, per-frame worker CPU ns) through the live path."""
    from inference.live import LiveConfig, run_live
    from inference.runtime import OnnxModel
    from sync.replay import SessionReplay

    context = OnnxModel(model).net_config["context"]  # run the model in its own context
    frames: list = []
    with SessionReplay(take, speed=None) as replay:
        stats = run_live(
            LiveConfig(model_path=model, context=context, virtual_time=True, read_timeout_s=5.0),
            replay.camera,
            replay.microphone,
            on_frame=frames.append,
        )
    seq = np.array([f.seq for f in frames])
    return seq, np.stack([f.blendshapes for f in frames]), np.asarray(stats.cpu_ns)


def run_mediapipe(take: Path, mp) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(seq, (N, 52) blendshape scores, per-frame CPU ns) of MediaPipe in video mode."""
    from capture.messages import VideoFrame
    from sync.replay import EndOfStream, SessionReplay

    seqs, bs, cpu = [], [], []
    with SessionReplay(take, speed=None) as replay, replay.camera as cam:
        t_ms = 0
        while True:
            try:
                msg = cam.read(5.0)
            except EndOfStream:
                break
            if not isinstance(msg, VideoFrame):
                continue
            bgr = msg.bgr()
            # video mode needs increasing timestamps; a new take continues after the last
            t_ms = (
                max(t_ms + 1, msg.stamp.t_host_ns // 1_000_000)
                if msg.stamp.t_host_ns
                else t_ms + 33
            )
            c0 = time.thread_time_ns()
            lm = mp.detect(bgr, t_ms)
            cpu.append(time.thread_time_ns() - c0)
            seqs.append(msg.stamp.seq)
            if lm is not None and getattr(lm, "blendshapes", None) is not None:
                bs.append(np.asarray(lm.blendshapes, np.float64))
            else:  # no face found: no mouth motion reported
                bs.append(np.zeros(52))
    return np.array(seqs), np.stack(bs), np.array(cpu)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--demo-dir", type=Path, default=Path.home() / ".cache" / "avrig" / "demo")
    p.add_argument("--take", type=Path, action="append", default=None)
    p.add_argument("--model", type=Path, default=None)
    p.add_argument("--mediapipe-model", type=Path, default=None)
    args = p.parse_args(argv)

    from fitting.arkit import INDEX, SPEECH_INDICES
    from fitting.landmarks import MediaPipeLandmarks

    model = args.model or args.demo_dir / "model.onnx"
    takes = args.take or held_out_takes(args.demo_dir)
    speech = list(SPEECH_INDICES)
    mp_default = Path(__file__).resolve().parents[2] / "shared" / "models" / "face_landmarker.task"
    mp = MediaPipeLandmarks(args.mediapipe_model or mp_default, video=True)
    pooled: dict[str, list] = {"avrig": [], "mediapipe": [], "zeros": []}
    cpus: dict[str, list] = {"avrig": [], "mediapipe": []}
    truths: dict[str, list] = {"avrig": [], "mediapipe": [], "zeros": []}
    found = 0
    try:
        for take in takes:
            with np.load(take.with_name(take.stem + ".truth.npz")) as z:
                row = {int(s): i for i, s in enumerate(z["rgb_seq"])}
                t_bs = z["blendshapes"].astype(np.float64)
            for name, (seq, pred, cpu) in (
                ("avrig", run_avrig(take, model)),
                ("mediapipe", run_mediapipe(take, mp)),
            ):
                ok = np.array([int(s) in row for s in seq])
                pooled[name].append(pred[ok])
                truths[name].append(t_bs[[row[int(s)] for s in seq[ok]]])
                cpus[name].append(cpu)
            found += int(np.sum([np.any(b) for b in pooled["mediapipe"][-1]]))
            pooled["zeros"].append(np.zeros_like(truths["avrig"][-1]))
            truths["zeros"].append(truths["avrig"][-1])
    finally:
        mp.close()
    from inference.runtime import OnnxModel

    context = OnnxModel(model).net_config["context"]
    labels = {
        "avrig": f"avrig ({context}, live path, audio + video)",
        "mediapipe": "MediaPipe Face Landmarker (video only)",
        "zeros": "all zeros (neutral face)",
    }
    j = INDEX["jawOpen"]
    n_total = sum(len(t) for t in truths["avrig"])
    print(f"takes: {', '.join(map(str, takes))}")
    print(f"model {model}; {n_total} frames; MediaPipe found a face in {found} of "
          f"{sum(len(t) for t in truths['mediapipe'])}")  # fmt: skip
    print("| system | frames | mouth MAE (31) | jawOpen MAE | jawOpen r | lip-closure hits "
          "| false closures | CPU ms/frame (p50) |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for name in ("avrig", "mediapipe", "zeros"):
        pr, tr = np.concatenate(pooled[name]), np.concatenate(truths[name])
        mae = float(np.abs(pr[:, speech] - tr[:, speech]).mean())
        jaw = float(np.abs(pr[:, j] - tr[:, j]).mean())
        r = float(np.corrcoef(pr[:, j], tr[:, j])[0, 1]) if pr[:, j].std() > 0 else float("nan")
        hit, n_closed, false = closures(pr, tr)
        cpu = f"{np.median(np.concatenate(cpus[name])) / 1e6:.1f}" if name in cpus else "-"
        r_txt = f"{r:.2f}" if np.isfinite(r) else "-"
        print(f"| {labels[name]} | {len(pr)} | {mae:.3f} | {jaw:.3f} | {r_txt} | "
              f"{100 * hit:.0f} % of {n_closed} | {100 * false:.0f} % | {cpu} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
