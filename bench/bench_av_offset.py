"""A/V offset benchmark: the bilabial-release reading on sim takes against injected latency.

    python bench/bench_av_offset.py --out /tmp/avrig-bench-av [--seconds 16] [--fps 60 30]
        [--latency 0 20 40 80] [--lead 30 90 150] [--seed 11 ...] [--size 160x120]
        [--lips truth|labels] [--cycle-lead] [--subject 3] [--rig RIG.npz] [--interpolated]

Records (once per setting; kept in OUT) a sim speech take per seed, colour rate, microphone
latency (``mic.latency_ms``) and mean lip lead (``speech.lead_ms``), then reads the A/V
offset the way ``avrig label`` does (``fitting.av_offset.estimate_av_offset``: the take's RGB
host times, its audio through the fitted clock model). ``--lips truth`` takes the lip gap from
the sim's true blendshapes at each recorded frame (the detector and pairing alone; with
``--size 160x120`` a take records in a minute or two, and reads the same as at 640x400, the
images never being looked at); ``--lips labels`` labels the take first (``fitting.labeller``,
depth only, with ``--rig`` (the subject's enrolled rig, e.g. bench/bench_label.py's
``OUT/sN/rig_after.npz``) or else a rig personalised from 11 renders of subject 3, kept in OUT;
minutes per take at 640x400), and leaves out the colour frames interpolated between two depth
fits unless ``--interpolated`` (as ``avrig label`` does: ``fitting.labeller.av_frames``).
``--subject`` is the sim face (3 by default); ``--seed`` the take (voice, sentences).
Prints one row per take: the reading, its error against the injected latency, uncertainty,
pairs, and the reason when it is not reliable; and how far the sim's true releases (``bilabial_release_s``) are from the bursts
found. The bound (issue #12): within 5 ms of the injected latency on every take of at least
8 s of speech (a 16 s sim take has 8-9 s: the sim's sentences have pauses), at 60 and 30 fps,
lead anywhere in 30-150 ms; or "not measurable" with the reason, never a wrong figure marked
reliable (the last line counts both). The latency only moves the sound: takes of one seed and lead
share their speech and lips, and read alike whatever the latency.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("DEPTHAI_TELEMETRY", "0")

import numpy as np


def record(out: Path, take: str, seconds: float, seed: int, fps: float, latency_ms: float,
           lead_ms: float, size: tuple[int, int] = (640, 400), subject: int = 3) -> Path:  # fmt: skip
    cfg = out / f"{take}.toml"
    cfg.write_text(
        f"seed = {seed}\n[subject]\nseed = {subject}\n[speech]\nlead_ms = {lead_ms}\n"
        f"[camera]\nrgb_fps = {fps}\nwidth = {size[0]}\nheight = {size[1]}\n"
        f"[mic]\nlatency_ms = {latency_ms}\n"
    )
    path = out / f"s{subject}" / f"{take}.mcap"
    if not path.exists():
        subprocess.run([sys.executable, "-m", "avrig", "record", "--backend", "sim", "--subject",
                        f"s{subject}", "--take", take, "--seconds", str(seconds), "--out", str(out),
                        "--sim-config", str(cfg)], check=True, capture_output=True)  # fmt: skip
    return path


def read_audio(reader) -> tuple[np.ndarray, np.ndarray, float]:
    from capture.messages import AudioBlock
    from sync.clock import ClockModel, audio_sample_time

    blocks = [r.message for r in reader.messages(["/audio"]) if isinstance(r.message, AudioBlock)]
    samples = np.concatenate([b.samples for b in blocks])
    first = np.concatenate([b.first_sample + np.arange(len(b.samples)) for b in blocks])
    model = ClockModel.from_dict(reader.info.clocks["audio"])
    return samples, np.asarray(audio_sample_time(model, first), np.float64), blocks[0].rate_hz


def lips_from_truth(path: Path) -> tuple[np.ndarray, np.ndarray]:
    from fitting.av_offset import lip_gap
    from sync.session_reader import SessionReader

    truth = np.load(path.with_name(path.name.replace(".mcap", ".truth.npz")))
    with SessionReader(path) as r:
        frames = [(m.log_time, m.sequence) for _s, _c, m in r.raw_messages(["/rgb"])]
    t = np.array([f[0] for f in frames], np.float64)
    seq = np.array([f[1] for f in frames])
    row = np.searchsorted(truth["rgb_seq"], seq)
    return t, lip_gap(truth["blendshapes"][row])


def subject_rig(out: Path):
    """Subject 3's rig, personalised from 11 depth renders (8 neutral yaws, 3 jaw holds) by
    ``tests.sim.rigs.quick_rig``, which tests/sim/test_labeller_sim.py uses too (cheaper than
    ``avrig enroll``); kept in OUT."""
    from fitting.rig import FaceRig
    from tests.sim.rigs import quick_rig

    path = out / "s3" / "rig3.npz"
    if path.exists():
        return FaceRig.load(path)
    rig = quick_rig(3)
    rig.save(path)
    return rig


def lips_from_labels(path: Path, rig_path: Path | None = None) -> tuple[np.ndarray, np.ndarray,
                                                                       np.ndarray]:  # fmt: skip
    """Trusted labelled frames: host ns, lip gap, and whether each has its own depth fit
    (the others are interpolated between two)."""
    from fitting.av_offset import lip_gap
    from fitting.labeller import LabelConfig, av_frames, label_take
    from fitting.labels import read_labels
    from fitting.rig import FaceRig

    rig = FaceRig.load(rig_path) if rig_path is not None else subject_rig(path.parents[1])
    res = label_take(path, rig, LabelConfig(landmarks="none", av_check=False))
    lab = read_labels(res.path)
    ok = lab.trusted
    own = av_frames(lab.source, ok)  # what avrig label's A/V check reads
    return lab.t_host_ns[ok].astype(np.float64), lip_gap(lab.blendshapes[ok]), own[ok]


def speech_seconds(path: Path) -> float:
    """Seconds of speech in the take (its phones, pauses left out)."""
    truth = np.load(path.with_name(path.name.replace(".mcap", ".truth.npz")))
    ph = truth["phones"]
    keep = ~np.isin(ph["label"], ("pau", "sil", "#", "h#"))
    return float((ph["end_s"] - ph["start_s"])[keep].sum())


def burst_vs_true_release_ms(path: Path, res, first_sample_ns: float) -> str:
    """Median over the pairs of (burst found - the sim's true /p b/ release), both on the
    audio's own timeline (``bilabial_release_s`` is relative to audio sample 0, as heard at
    the microphone); '-' when the truth has no releases."""
    truth = np.load(path.with_name(path.name.replace(".mcap", ".truth.npz")))
    if "bilabial_release_s" not in truth.files or not res.pairs:
        return "-"
    rel = np.asarray(truth["bilabial_release_s"], np.float64)
    bursts = (np.array([p[2] for p in res.pairs], np.float64) - first_sample_ns) / 1e9
    d = [(x - rel[np.argmin(np.abs(rel - x))]) * 1e3 for x in bursts]
    return f"{np.median(d):+.1f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument(
        "--seconds", type=float, default=16.0, help="take length (16 s: 8-9 s of speech)"
    )
    ap.add_argument("--fps", type=float, nargs="+", default=[60.0, 30.0])
    ap.add_argument("--latency", type=float, nargs="+", default=[0.0, 20.0, 40.0, 80.0])
    ap.add_argument("--lead", type=float, nargs="+", default=[30.0, 90.0, 150.0])
    ap.add_argument("--seed", type=int, nargs="+", default=[11])
    ap.add_argument(
        "--size",
        default="640x400",
        help="colour and depth WxH (the sim's default; 160x120 renders 13x fewer pixels, "
        "enough for --lips truth, which never looks at the images)",
    )
    ap.add_argument("--lips", choices=("truth", "labels"), default="truth")
    ap.add_argument("--subject", type=int, default=3, help="the sim face's seed")
    ap.add_argument("--rig", type=Path, default=None,
                    help="the subject's enrolled rig for --lips labels (default: a quick "
                    "rig of subject 3)")  # fmt: skip
    ap.add_argument("--interpolated", action="store_true",
                    help="--lips labels: read the colour frames interpolated between two "
                    "depth fits too (avrig label leaves them out)")  # fmt: skip
    ap.add_argument(
        "--cycle-lead",
        action="store_true",
        help="one take per latency, the leads taken in turn (not every pair)",
    )
    args = ap.parse_args()
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from fitting.av_offset import estimate_av_offset
    from sync.session_reader import SessionReader

    args.out.mkdir(parents=True, exist_ok=True)
    if args.lips == "labels" and args.rig is None and args.subject != 3:
        ap.error("--lips labels with --subject other than 3 needs the subject's --rig")
    print(f"{args.seconds:.0f} s sim takes (subject {args.subject}, seeds {args.seed}, "
          f"{args.size}), lips from {args.lips}"
          + (f" ({args.rig})" if args.lips == "labels" and args.rig else ""))  # fmt: skip
    print("seed  fps  lead  latency  speech   reading   error  +-unc  pairs/releases  bursts  "
          "env.lag  burst-vs-true-release")  # fmt: skip
    errors, reliable = [], []
    grid = [(fps, lead, late) for fps in args.fps for lead in args.lead for late in args.latency]
    if args.cycle_lead:
        grid = [(fps, args.lead[(i + j) % len(args.lead)], late) for j, fps in enumerate(args.fps)
                for i, late in enumerate(args.latency)]  # fmt: skip
    w, h = (int(v) for v in args.size.lower().split("x"))
    size = "" if (w, h) == (640, 400) else f"_{w}x{h}"
    for seed, (fps, lead, late) in ((s, g) for s in args.seed for g in grid):
        take = f"av_f{fps:.0f}_l{lead:.0f}_m{late:.0f}_s{seed}{size}"
        path = record(args.out, take, args.seconds, seed, fps, late, lead, (w, h), args.subject)
        with SessionReader(path) as r:
            samples, st, rate = read_audio(r)
        if args.lips == "truth":
            (t, gap), own = lips_from_truth(path), None
        else:
            t, gap, own = lips_from_labels(path, args.rig)
        if own is not None and not args.interpolated:  # frames with their own depth fit
            t, gap = t[own], gap[own]
        res = estimate_av_offset(t, gap, samples, st, rate)
        speech_s = speech_seconds(path)
        err = res.audio_late_ms - late
        errors.append(err)
        reliable.append(res.reliable)
        print(f"{seed:4d} {fps:4.0f} {lead:5.0f} {late:8.0f} {speech_s:6.1f} {res.audio_late_ms:+9.1f} {err:+7.1f} "
              f"{res.uncertainty_ms:6.1f} {res.n_pairs:7d}/{res.n_releases:<7d} "
              f"{res.n_bursts:6d} {res.envelope_lag_ms:8.1f}  "
              f"{burst_vs_true_release_ms(path, res, st[0])}"
              + ("" if res.reliable else f"  ({res.note})"))  # fmt: skip
    e, ok = np.abs(np.array(errors)), np.array(reliable, bool)
    wrong = int((ok & ~(e <= 5)).sum())
    print(f"{len(e)} takes: {int(ok.sum())} reliable (max |error| "
          f"{np.max(e[ok]) if ok.any() else float('nan'):.1f} ms), {wrong} of them outside 5 ms; "
          f"{int((~ok).sum())} not measurable or uncertain, with the reason (their reading, "
          f"where there is one, within 5 ms: {int((~ok & (e <= 5)).sum())})")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
