"""Peer comparison on held-out sim takes: avrig's live path vs MediaPipe's Face Landmarker.

    python bench/bench_peer.py [--out DIR] [--model M.onnx] [--subject-seeds 4,5] [--seconds 10]

1. **Takes.** Recorded here, once, and cached under ``--out`` (``DIR/takes/peerSS/COND.mcap``
   with the sim's truth beside it): for each subject seed, one take per video condition
   (clean, noisy, dark, blur, occluded), the same wiring as ``avrig record --backend sim``
   (``avrig.commands.experiment.record_sim_take``), virtual pacing, the demo's camera
   (640x400, 30 fps). The default seeds 4 and 5 are subjects ``avrig demo`` never enrolls,
   labels or trains on (it trains on seeds 7 and 2 and holds out 3).
2. **Systems**, on the same recorded frames:
   * avrig: ``run_live`` on a ``SessionReplay`` as fast as possible, what ``avrig replay
     --speed 0`` runs (synchroniser, tracker, streaming log-mel, ONNX, smoothing), with the
     model ``--model`` (default ``avrig demo``'s ``model.onnx``) in its own context;
   * MediaPipe Face Landmarker (video mode, its own 52 blendshape scores; video only): every
     replayed RGB frame, JPEG decoded to BGR; a frame with no face found scores all zeros;
   * the floor: all zeros (a still face).
3. **Scores** against the truth, matched by RGB sequence number (``inference.peer_metrics``):
   jawOpen Pearson r and MAE, the mean r over the speech controls moving in the truth (std
   >= 0.02), the balanced closure score at /p b m/ (hit rate minus false-closure rate; lips
   closed: ``jawOpen - mouthClose <= 0.02``), false closures, and CPU ms per frame: the
   process's CPU time (``time.process_time``: every thread of it) from the system's first
   output to its last, over the frames between. For both systems alike that includes the
   replay (MCAP reading, JPEG decoding, its reader threads); for avrig the router, tracker,
   background detector, log-mel, network and smoothing; for MediaPipe every thread of its
   graph. Model loading and MediaPipe's graph set-up come before the first output and are
   not counted.
   Per take, then pooled per condition (over the seeds) and over the challenging four, each
   with a ranking verdict per metric (a difference within ``TIE_BELOW`` is a tie). An MAE
   the floor matches or beats is printed with a ``*`` and not ranked.
4. **Files** under ``--out``: ``peer.json`` (every score), ``preds/TAKE.npz`` (each system's
   outputs and the truth rows they were scored on), ``peer.png`` (per condition, each
   metric of the three rows as bars; OpenCV drawing).

Needs MediaPipe's model (``../shared/models/face_landmarker.task``, $AVRIG_FACE_LANDMARKER or
``--mediapipe-model``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from inference.peer_metrics import FLOOR, METRICS, Scores, TakeTruth

CONDITIONS = ("clean", "noisy", "dark", "blur", "occluded")
VOICES = ("kal", "slt")
SYSTEMS = ("avrig", "mediapipe", FLOOR)
# A difference below these is a tie: avrig's live path is not bit-exact from run to run (its
# face detector re-detects on a thread of its own): two runs of the same takes moved its
# pooled jawOpen r by 0.02, speech r by 0.04 and jawOpen MAE by 0.006 (22 Dec); CPU moves by
# tenths of a ms.
TIE_BELOW = {"": 0.02, "speech_r": 0.04, "jaw_mae": 0.01, "cpu_ms": 0.5}
LABELS = {
    "avrig": "avrig (live path, audio + video)",
    "mediapipe": "MediaPipe Face Landmarker (video only)",
    FLOOR: "all zeros (floor)",
}


@dataclass(frozen=True)
class _Spec:
    """What ``record_sim_take`` reads of a take spec."""

    subject: str
    take: str
    seconds: float


def _sim_toml(seed: int, subject_seed: int, seconds: float, voice: str, condition: str) -> str:
    return (
        f'seed = {seed}\npacing = "virtual"\nduration_s = {seconds}\nkind = "speech"\n\n'
        f'[subject]\nseed = {subject_seed}\n\n[speech]\nvoice = "{voice}"\n\n'
        "[camera]\nwidth = 640\nheight = 400\nrgb_fps = 30.0\ndepth_fps = 15.0\n\n"
        f'[video]\ncondition = "{condition}"\n'
    )


def record_takes(
    out: Path, subject_seeds: list[int], conditions: list[str], seconds: float
) -> list[tuple[Path, str]]:
    """(take, condition) for each seed and condition, recorded if not cached."""
    from avrig.commands.experiment import record_sim_take

    takes: list[tuple[Path, str]] = []
    conf_dir = out / "sim_configs"
    conf_dir.mkdir(parents=True, exist_ok=True)
    for i, subject_seed in enumerate(subject_seeds):
        subject = f"peer{subject_seed:02d}"
        for j, cond in enumerate(conditions):
            path = out / "takes" / subject / f"{cond}.mcap"
            if not (path.is_file() and path.with_name(f"{cond}.truth.npz").is_file()):
                conf = conf_dir / f"{subject}_{cond}.toml"
                seed = 7000 + 100 * subject_seed + j  # the take's noise, speech and head motion
                conf.write_text(_sim_toml(seed, subject_seed, seconds, VOICES[i % 2], cond))
                t0 = time.perf_counter()
                path = record_sim_take(_Spec(subject, cond, seconds), conf, out / "takes",
                                       out / "cache")  # fmt: skip
                print(f"recorded {path} in {time.perf_counter() - t0:.0f} s", flush=True)
            takes.append((path, cond))
    return takes


def take_truth(take: Path) -> tuple[dict[int, int], TakeTruth]:
    """(RGB seq -> truth row, the truth of every frame with its /p b m/ closures)."""
    from inference.dataset import load_truth, truth_path
    from inference.peer_metrics import closure_frames

    z = load_truth(truth_path(take))
    # the phones' time base: seconds from audio sample 0 (both on the sim's true clock)
    times_s = (z["rgb_t_true_ns"] - int(z["audio_t0_true_ns"])) / 1e9
    phones = [(float(p["start_s"]), float(p["end_s"]), str(p["label"])) for p in z["phones"]]
    leads = z["phone_lead_s"] if "phone_lead_s" in z else 0.0
    bs = z["blendshapes"].astype(np.float64)
    row = {int(s): i for i, s in enumerate(z["rgb_seq"])}
    return row, TakeTruth(bs, closure_frames(bs, times_s, phones, leads), take.stem)


class _CpuSpan:
    """Process CPU time (every thread) from the first output to the last."""

    def __init__(self) -> None:
        self.first: float | None = None
        self.last = 0.0
        self.n = 0

    def tick(self) -> None:
        t = time.process_time()
        if self.first is None:
            self.first = t
        self.last = t
        self.n += 1

    def ms_per_frame(self) -> float:
        if self.first is None or self.n < 2:
            return float("nan")
        return 1e3 * (self.last - self.first) / (self.n - 1)


def run_avrig(take: Path, model: Path) -> tuple[np.ndarray, np.ndarray, float]:
    """(seq, (N, 52) outputs, CPU ms per frame) through ``avrig replay --speed 0``'s path."""
    from inference.live import LiveConfig, run_live
    from inference.runtime import OnnxModel
    from sync.replay import SessionReplay

    context = OnnxModel(model).net_config["context"]
    seqs, bs = [], []
    cpu = _CpuSpan()

    def on_frame(f: Any) -> None:
        cpu.tick()
        seqs.append(f.seq)
        bs.append(np.asarray(f.blendshapes, np.float64))

    cfg = LiveConfig(model_path=model, context=context, virtual_time=True, read_timeout_s=5.0,
                     replay=True)  # fmt: skip
    with SessionReplay(take, speed=None) as replay:
        run_live(cfg, replay.camera, replay.microphone, on_frame=on_frame)
    return np.array(seqs), np.stack(bs), cpu.ms_per_frame()


def run_mediapipe(take: Path, mp_model: Path) -> tuple[np.ndarray, np.ndarray, float, int]:
    """(seq, (N, 52) blendshape scores, CPU ms per frame, frames with a face); a fresh
    landmarker per take (video mode tracks from frame to frame)."""
    from capture.messages import VideoFrame
    from fitting.landmarks import MediaPipeLandmarks
    from sync.replay import EndOfStream, SessionReplay

    seqs, bs = [], []
    cpu = _CpuSpan()
    found = 0
    t_ms = 0
    with (
        MediaPipeLandmarks(mp_model, video=True) as mp,
        SessionReplay(take, speed=None) as replay,
        replay.camera as cam,
    ):
        while True:
            try:
                msg = cam.read(5.0)
            except EndOfStream:
                break
            if not isinstance(msg, VideoFrame):
                continue
            # video mode needs strictly increasing timestamps
            t_ms = max(t_ms + 1, msg.stamp.t_host_ns // 1_000_000)
            lm = mp.detect(msg.bgr(), t_ms)
            cpu.tick()
            seqs.append(msg.stamp.seq)
            if lm is not None and getattr(lm, "blendshapes", None) is not None:
                bs.append(np.asarray(lm.blendshapes, np.float64))
                found += 1
            else:  # no face found: no mouth motion reported
                bs.append(np.zeros(52))
    return np.array(seqs), np.stack(bs), cpu.ms_per_frame(), found


def _matched(
    seq: np.ndarray, pred: np.ndarray, row: dict[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    ok = np.array([int(s) in row for s in seq], bool)
    return pred[ok], np.array([row[int(s)] for s in seq[ok]], int)


# ---- printing -------------------------------------------------------------------------------


def _f(v: float, digits: int = 2, pct: bool = False) -> str:
    if not math.isfinite(v):
        return "-"
    return f"{100 * v:.0f} %" if pct else f"{v:.{digits}f}"


def table(title: str, scores: dict[str, Scores]) -> list[str]:
    from inference.peer_metrics import floor_flags

    flags = floor_flags(scores)
    lines = [
        f"**{title}**",
        "",
        "| system | frames | jawOpen r | jawOpen MAE | speech r (moving) | closure score "
        "| hits | false closures | CPU ms/frame |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, s in scores.items():
        mae = _f(s.jaw_mae, 3) + (" *" if "jaw_mae" in flags[name] else "")
        lines.append(
            f"| {LABELS[name]} | {s.frames} | {_f(s.jaw_r)} | {mae} | {_f(s.speech_r)} "
            f"({s.moving_controls}) | {_f(s.closure_score)} | {_f(s.hit_rate, pct=True)} of "
            f"{s.closure_frames} | {_f(s.false_closure_rate, pct=True)} of {s.open_frames} "
            f"| {_f(s.cpu_ms, 1)} |"
        )
    return lines


def compact(groups: dict[str, dict[str, Scores]]) -> list[str]:
    """One row per condition group and system (the floor's MAE beside each group's)."""
    from inference.peer_metrics import floor_flags

    lines = [
        "| condition | system | frames | jawOpen r | jawOpen MAE (floor) | speech r | closure "
        "score (hits / false) | CPU ms/frame |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for title, scores in groups.items():
        flags = floor_flags(scores)
        floor_mae = scores[FLOOR].jaw_mae
        for name in ("avrig", "mediapipe"):
            s = scores[name]
            mae = _f(s.jaw_mae, 3) + (" *" if "jaw_mae" in flags[name] else "")
            lines.append(
                f"| {title} | {name} | {s.frames} | {_f(s.jaw_r)} | {mae} ({_f(floor_mae, 3)}) "
                f"| {_f(s.speech_r)} | {_f(s.closure_score)} ({_f(s.hit_rate, pct=True)} / "
                f"{_f(s.false_closure_rate, pct=True)}) | {_f(s.cpu_ms, 1)} |"
            )
    return lines


def verdicts(scores: dict[str, Scores]) -> list[str]:
    from inference.peer_metrics import verdict

    out = []
    for metric in METRICS:
        tie = TIE_BELOW.get(metric, TIE_BELOW[""])
        if metric == "cpu_ms" and not math.isfinite(scores[FLOOR].cpu_ms):
            # the floor costs nothing: CPU is ranked between the two systems only
            out.append(verdict({k: scores[k] for k in ("avrig", "mediapipe")}, metric,
                               "avrig", "mediapipe", tie))  # fmt: skip
        else:
            out.append(verdict(scores, metric, "avrig", "mediapipe", tie))
    return [f"- {v}" for v in out]


# ---- picture --------------------------------------------------------------------------------

_BGR = {"avrig": (200, 120, 30), "mediapipe": (40, 140, 230), FLOOR: (150, 150, 150)}
_BARS = (
    ("jaw_r", "jaw r", 1.0),
    ("jaw_mae", "jaw MAE", 0.3),
    ("speech_r", "speech r", 1.0),
    ("closure_score", "closure", 1.0),
    ("false_closure_rate", "false cl.", 1.0),
    ("cpu_ms", "CPU ms", None),
)


def draw(groups: dict[str, dict[str, Scores]], path: Path) -> None:
    """One panel per condition: each metric's bars for the three rows (negative r below the
    axis; CPU scaled to the largest figure)."""
    import cv2

    names = list(groups)
    pw, ph = 520, 260
    cols = 3
    rows = math.ceil(len(names) / cols)
    img = np.full((rows * ph + 40, cols * pw, 3), 255, np.uint8)
    cpu_max = max((s.cpu_ms for g in groups.values() for s in g.values()
                   if math.isfinite(s.cpu_ms)), default=1.0)  # fmt: skip
    font = cv2.FONT_HERSHEY_SIMPLEX
    for k, (sys_name, color) in enumerate(_BGR.items()):
        x = 10 + 360 * k
        cv2.rectangle(img, (x, 12), (x + 16, 28), color, -1)
        cv2.putText(img, LABELS[sys_name], (x + 22, 26), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for n, name in enumerate(names):
        ox, oy = (n % cols) * pw, 40 + (n // cols) * ph
        cv2.putText(img, name, (ox + 10, oy + 20), font, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
        base, top = oy + 180, oy + 40  # the zero line; bars of 1.0 reach ``top``
        cv2.line(img, (ox + 10, base), (ox + pw - 10, base), (0, 0, 0), 1)
        slot = (pw - 20) // len(_BARS)
        for b, (metric, label, full) in enumerate(_BARS):
            x0 = ox + 10 + b * slot
            cv2.putText(img, label, (x0 + 2, oy + 240), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
            scale = full if full is not None else cpu_max
            for k, sys_name in enumerate(SYSTEMS):
                v = getattr(groups[name][sys_name], metric)
                if not math.isfinite(v):
                    continue
                h = round(float(np.clip(v / scale, -0.4, 1.0)) * (base - top))
                x = x0 + 6 + k * 22
                cv2.rectangle(img, (x, min(base, base - h)), (x + 18, max(base, base - h)),
                              _BGR[sys_name], -1)  # fmt: skip
                txt = f"{v:.1f}" if metric == "cpu_ms" else f"{v:.2f}"
                cv2.putText(img, txt, (x - 2, (base - h - 4) if h >= 0 else base - h + 12),
                            font, 0.28, (0, 0, 0), 1, cv2.LINE_AA)  # fmt: skip
    cv2.imwrite(str(path), img)


# ---- main -----------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--out", type=Path, default=Path.home() / ".cache" / "avrig" / "peer")
    p.add_argument("--model", type=Path, default=None,
                   help="ONNX model (default: ~/.cache/avrig/demo/model.onnx, `avrig demo`'s)")  # fmt: skip
    p.add_argument("--subject-seeds", default="4,5", help="held-out sim subjects, comma-separated")
    p.add_argument("--conditions", default=",".join(CONDITIONS))
    p.add_argument("--seconds", type=float, default=10.0, help="length of each take")
    p.add_argument("--mediapipe-model", type=Path, default=None)
    args = p.parse_args(argv)

    from capture.errors import AvrigError
    from fitting.landmarks import find_face_landmarker
    from inference.peer_metrics import score_pooled, score_take

    model = args.model or Path.home() / ".cache" / "avrig" / "demo" / "model.onnx"
    if not model.is_file():
        raise SystemExit(f"error: no model at {model}: run `avrig demo` first, or pass --model")
    try:
        seeds = [int(s) for s in args.subject_seeds.split(",") if s]
    except ValueError:
        raise SystemExit(f"error: --subject-seeds {args.subject_seeds!r}: use e.g. 4,5") from None
    conditions = [c for c in args.conditions.split(",") if c]
    bad = sorted(set(conditions) - set(CONDITIONS))
    if bad or not conditions:
        raise SystemExit(
            f"error: --conditions {args.conditions!r}: use some of {','.join(CONDITIONS)}"
        )
    if not seeds or args.seconds <= 0:
        raise SystemExit(
            "error: give at least one subject seed and --seconds > 0 (e.g. 4,5 and 10)"
        )
    try:
        mp_path = find_face_landmarker(args.mediapipe_model)
    except AvrigError as e:
        raise SystemExit(f"error: {e} {getattr(e, 'hint', '')}") from None

    args.out.mkdir(parents=True, exist_ok=True)
    takes = record_takes(args.out, seeds, conditions, args.seconds)
    per_take: dict[str, dict[str, Scores]] = {}
    kept: dict[str, dict[str, tuple[np.ndarray, TakeTruth]]] = {}
    cond_of: dict[str, str] = {}
    found_of: dict[str, int] = {}
    (args.out / "preds").mkdir(exist_ok=True)
    for take, cond in takes:
        key = f"{take.parent.name}/{take.stem}"
        row, truth = take_truth(take)
        a_seq, a_bs, a_cpu = run_avrig(take, model)
        m_seq, m_bs, m_cpu, found = run_mediapipe(take, mp_path)
        a_pred, a_rows = _matched(a_seq, a_bs, row)
        m_pred, m_rows = _matched(m_seq, m_bs, row)
        z_rows = a_rows
        runs = {
            "avrig": (a_pred, truth.subset(a_rows), a_cpu),
            "mediapipe": (m_pred, truth.subset(m_rows), m_cpu),
            FLOOR: (np.zeros((len(z_rows), 52)), truth.subset(z_rows), float("nan")),
        }
        per_take[key] = {n: score_take(pr, tr, c) for n, (pr, tr, c) in runs.items()}
        kept[key] = {n: (pr, tr) for n, (pr, tr, _c) in runs.items()}
        cond_of[key], found_of[key] = cond, found
        np.savez_compressed(
            args.out / "preds" / f"{take.parent.name}_{take.stem}.npz",
            truth=truth.blendshapes, closure=truth.closure,
            avrig=a_pred, avrig_rows=a_rows, mediapipe=m_pred, mediapipe_rows=m_rows,
        )  # fmt: skip
        print(f"scored {key}: avrig {len(a_pred)} frames, MediaPipe {len(m_pred)} "
              f"(a face in {found})", flush=True)  # fmt: skip

    def pooled(keys: list[str]) -> dict[str, Scores]:
        out = {}
        for n in SYSTEMS:
            preds = [kept[k][n][0] for k in keys]
            truths = [kept[k][n][1] for k in keys]
            frames = [len(x) for x in preds]
            cpus = [per_take[k][n].cpu_ms for k in keys]
            cpu = float(np.average(cpus, weights=frames)) if n != FLOOR else float("nan")
            out[n] = score_pooled(preds, truths, cpu)
        return out

    groups: dict[str, dict[str, Scores]] = {}
    for cond in conditions:
        keys = [k for k in per_take if cond_of[k] == cond]
        groups[cond] = pooled(keys)
    challenging = [k for k in per_take if cond_of[k] != "clean"]
    summary: dict[str, dict[str, Scores]] = {}
    if challenging:
        summary[
            "challenging (pooled: " + ", ".join(c for c in conditions if c != "clean") + ")"
        ] = pooled(challenging)

    from inference.runtime import OnnxModel

    net = OnnxModel(model).net_config
    print(f"\nmodel {model} ({net.get('context')}); takes under {args.out / 'takes'}, subject "
          f"seeds {seeds}, {args.seconds:g} s each")  # fmt: skip
    print("closed lips: jawOpen - mouthClose <= 0.02; speech r over the speech controls whose "
          "truth std >= 0.02 (their count in brackets); * = the floor's MAE is as good: not ranked\n")  # fmt: skip
    for key, s in per_take.items():
        print("\n".join(table(f"{key} ({cond_of[key]}; MediaPipe found a face in "
                              f"{found_of[key]} frames)", s)))  # fmt: skip
        print()
    print("\n".join(compact({**groups, **summary})))
    print()
    for title, s in {**groups, **summary}.items():
        print(f"verdicts, {title}:")
        print("\n".join(verdicts(s)))
    print()
    for title, s in {**{c: groups[c] for c in ("clean",) if c in groups}, **summary}.items():
        print("\n".join(table(title, s)))
        print()
    draw({**groups, **summary}, args.out / "peer.png")
    report = {
        "model": str(model),
        "net_config": net,
        "subject_seeds": seeds,
        "seconds": args.seconds,
        "takes": {k: {"condition": cond_of[k], "mediapipe_face_frames": found_of[k],
                      **{n: s.as_dict() for n, s in v.items()}} for k, v in per_take.items()},
        "groups": {g: {n: s.as_dict() for n, s in v.items()} for g, v in {**groups, **summary}.items()},
    }  # fmt: skip
    (args.out / "peer.json").write_text(json.dumps(report, indent=1, default=float))
    print(f"wrote {args.out / 'peer.json'}, {args.out / 'peer.png'}, {args.out / 'preds'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
