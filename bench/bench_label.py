"""Labeller benchmark: accuracy against the sim's truth, speed, and --workers scaling.

    python bench/bench_label.py --out /tmp/avrig-bench-label [--seconds 8] [--enroll]
    python bench/bench_label.py --out OUT --compare-tree OLD_CHECKOUT [--rounds 2]
    PYTHONPATH=. python bench/bench_label.py --out OUT --subjects 5 6 [--seconds 6]
    PYTHONPATH=. python bench/bench_label.py --out OUT --jaw-map 4 5 9 [--seconds 6]

Records (once) a sim enrollment for subject 3 and builds its rig with ``avrig enroll``
(``--enroll``; otherwise a rig.npz already in OUT/s3 is used), records speech takes of the
same subject with other seeds (one with ``mic.latency_ms = 40``), labels them with the
personalised and the generic rig, and prints: blendshape MAE (all 52, jawOpen, mouthClose),
head rotation/translation medians (in the subject's head frame: the rigs' neutrals aligned
by one Procrustes transform), lips closed at /p b m/ closures, the A/V offset, CPU time per
depth frame and depth frames per second, and the wall time of 2 takes with 1 and 2 workers.

``--compare-tree DIR`` measures speed side by side instead: a take of ``--seconds`` labelled in a
fresh process by the code in DIR (e.g. ``git archive`` of an older commit, sharing this
virtual environment) and by this tree, alternately, ``--rounds`` times each, with the same
rig; it prints each run's CPU ms per depth frame (the machine is shared: alternating runs
see the same load, a before and an after figure from different hours do not).

``--subjects S ...`` measures held-out subjects instead (sim subject seeds the labeller was
never tuned on: the tuning subject is 4, ``tests/sim/test_labeller_sim.py``): per subject an
enrollment (``avrig enroll``, sim seed 100 + S) and one speech take (seed 200 + S, 40 ms mic
latency), labelled with the subject's rig and the generic one; one line per subject and rig
with every figure and its bound, ``(over)`` beside a figure outside it.

``--jaw-map S ...`` measures the jaw map (personalization step 5) before and after, per
subject: one enrollment with the small jaw hold, a rig of the code before (that hold left
out, no map) and one of this code, one speech take labelled with each (:func:`jaw_map_bench`).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

# one BLAS thread, set before numpy loads (set later it is ignored, and two spinning BLAS
# threads on a shared 2-core machine quadrupled the CPU time per frame)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np


def record(
    out: Path, take: str, seconds: float, seed: int, latency_ms: float, subject: int = 3
) -> Path:
    cfg = out / f"{take}.toml"
    cfg.write_text(
        f"seed = {seed}\n[subject]\nseed = {subject}\n[mic]\nlatency_ms = {latency_ms}\n"
    )
    path = out / f"s{subject}" / f"{take}.mcap"
    if not path.exists():
        subprocess.run([sys.executable, "-m", "avrig", "record", "--backend", "sim", "--subject",
                        f"s{subject}", "--take", take, "--seconds", str(seconds), "--out", str(out),
                        "--sim-config", str(cfg)], check=True, capture_output=True)  # fmt: skip
    return path


def evaluate(labels_file: Path, rig, truth, jaw_map=None) -> dict[str, float]:
    """The labels' figures against the truth; ``jaw_map`` (knots): score the labels as if
    labelled with that map (``fitting.jaw_map``, as the labeller applies it)."""
    import dataclasses

    from fitting.arkit import INDEX
    from fitting.geometry import aligned_head_pose_errors
    from fitting.jaw_map import apply_jaw_map
    from fitting.labels import read_labels

    lab = read_labels(labels_file)
    if jaw_map is not None:
        w = lab.blendshapes.copy()
        sel = np.array([s != "none" for s in lab.source], bool)
        w[sel] = apply_jaw_map(jaw_map, w[sel])
        lab = dataclasses.replace(lab, blendshapes=w)
    ok, idx = lab.trusted, lab.rgb_seq
    # one rigid alignment of head frames: the rig's head frame is its own, the sim's face has
    # another; the constant offset between them comes from the trusted pose trajectories
    pred = lab.head_pose
    fin = ok & np.isfinite(pred).all(axis=1)
    if fin.sum() < 3:  # nothing to align the head frames on (the generic rig lost the face)
        rot = tr = np.full(len(idx), np.nan)
    else:
        try:
            rot, tr = aligned_head_pose_errors(pred, truth["head_pose"][idx], fin)
        except np.linalg.LinAlgError as e:  # the generic rig's poses on s5: SVD did not converge
            print(f"  head frames not aligned ({e}): rotation and translation nan")
            rot = tr = np.full(len(idx), np.nan)
    e = np.abs(lab.blendshapes - truth["blendshapes"][idx])
    # closures: frames inside a /p b m/ phone, shifted back by the lips' lead (80 ms), where
    # the truth has the lips closed; labelled closed = jawOpen - mouthClose <= 0.02
    t_rgb = (truth["rgb_t_true_ns"][idx] - truth["audio_t0_true_ns"]) / 1e9
    tw = truth["blendshapes"][idx]
    closed_true = tw[:, INDEX["jawOpen"]] - tw[:, INDEX["mouthClose"]] <= 0.02
    in_bil = np.zeros(len(idx), bool)
    for p in truth["phones"]:
        if str(p["label"]) in ("p", "b", "m"):
            in_bil |= (t_rgb >= p["start_s"] - 0.08) & (t_rgb < p["end_s"] - 0.08)
    sel = in_bil & closed_true & ok
    lw = lab.blendshapes
    closed_lab = lw[:, INDEX["jawOpen"]] - lw[:, INDEX["mouthClose"]] <= 0.02
    # the labelled jaw as a line of the true one (a gain and a rest offset: the one-point
    # calibration's signature, docs/labeller.md session 5)
    jt, jl = tw[ok, INDEX["jawOpen"]], lw[ok, INDEX["jawOpen"]]
    slope, icpt = np.polyfit(jt, jl, 1) if ok.sum() > 2 else (np.nan, np.nan)
    return {
        "jaw_slope": float(slope), "jaw_icpt": float(icpt),
        "mae": float(e[ok].mean()), "jaw": float(e[ok, INDEX["jawOpen"]].mean()),
        "close": float(e[ok, INDEX["mouthClose"]].mean()), "rot_deg": float(np.median(rot[ok])),
        "tr_mm": float(np.median(tr[ok])), "closure_frames": int(sel.sum()),
        "closed_share": float(closed_lab[sel].mean()) if sel.any() else float("nan"),
        "trusted": float(ok.mean()),
    }  # fmt: skip


_LABEL_ONE = """
import sys, time
from fitting.labeller import LabelConfig, label_take
from fitting.rig import FaceRig
rig = FaceRig.load(sys.argv[2])
c0, t0 = time.process_time(), time.perf_counter()
r = label_take(sys.argv[1], rig, LabelConfig(landmarks="none", av_check=False), force=True)
print(r.depth_frames, time.process_time() - c0, time.perf_counter() - t0)
"""


def compare_trees(take: Path, rig_path: Path, old_tree: Path, rounds: int) -> None:
    here = Path(__file__).resolve().parents[1]
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    cpu: dict[str, list[float]] = {"old": [], "new": []}
    for rnd in range(rounds):
        for name, tree in (("old", old_tree), ("new", here)):
            out = subprocess.run([sys.executable, "-c", _LABEL_ONE, str(take), str(rig_path)],
                                 env={**env, "PYTHONPATH": str(tree)}, check=True,
                                 capture_output=True, text=True, cwd=tree).stdout.split()  # fmt: skip
            n, c, w = int(out[-3]), float(out[-2]), float(out[-1])
            cpu[name].append(1000 * c / n)
            print(f"round {rnd + 1} {name}: {1000 * c / n:.1f} ms CPU per depth frame, "
                  f"{n / w:.1f} depth frames/s wall ({n} frames)", flush=True)  # fmt: skip
    old, new = np.median(cpu["old"]), np.median(cpu["new"])
    print(f"median CPU per depth frame: old {old:.1f} ms, new {new:.1f} ms ({new / old:.2f}x)")


# the bounds (#11): a figure passes when ``ok(value)``
BOUNDS = {
    "mae": ("<= 0.03", lambda v: v <= 0.03), "jaw": ("<= 0.02", lambda v: v <= 0.02),
    "close": ("<= 0.02", lambda v: v <= 0.02), "rot_deg": ("<= 0.5", lambda v: v <= 0.5),
    "tr_mm": ("<= 1", lambda v: v <= 1.0), "closed_share": (">= 0.9", lambda v: v >= 0.9),
    "av_late_ms": ("40 +- 5", lambda v: abs(v - 40.0) <= 5.0),
}  # fmt: skip


def held_out(out: Path, subjects: list[int], seconds: float, landmarks: str) -> None:
    """Enroll, record and label each held-out subject; print its figures against the bounds."""
    from fitting.labeller import LabelConfig, label_take
    from fitting.rig import FaceRig, generic_rig

    maes: dict[str, list[float]] = {"personal": [], "generic": []}
    out.mkdir(parents=True, exist_ok=True)
    for subj in subjects:
        folder = out / f"s{subj}"
        if not (folder / "rig.npz").exists():
            cfg = out / f"enroll{subj}.toml"
            cfg.write_text(f"seed = {100 + subj}\n[subject]\nseed = {subj}\n")
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "avrig", "enroll", "--backend", "sim",
                            "--subject", f"s{subj}", "--out", str(out), "--sim-config", str(cfg)],
                           check=True, capture_output=True)  # fmt: skip
            print(f"s{subj}: enroll {time.perf_counter() - t0:.0f} s wall", flush=True)
        take = record(out, f"h{subj}", seconds, 200 + subj, 40.0, subject=subj)
        truth = dict(np.load(take.with_name(take.stem + ".truth.npz")))
        # both rigs label into the take's one labels file: the generic rig first, so the file
        # left on disk is the personalized rig's (the labels a user of the take would use)
        for name, rig in (
            ("generic", generic_rig()),
            ("personal", FaceRig.load(folder / "rig.npz")),
        ):
            res = label_take(take, rig, LabelConfig(landmarks=landmarks), force=True)
            ev = evaluate(res.path, rig, truth)
            ev["av_late_ms"] = (res.av_offset or {}).get("audio_late_ms", float("nan"))
            maes[name].append(ev["mae"])
            cells = []
            for k, v in ev.items():
                txt = f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                if k in BOUNDS and isinstance(v, float) and not BOUNDS[k][1](v):
                    txt += f" (over: {BOUNDS[k][0]})"
                cells.append(txt)
            print(f"s{subj} {name:8s} " + " ".join(cells), flush=True)
    ratio = float(np.mean(maes["personal"]) / np.mean(maes["generic"]))
    print(f"personalized/generic MAE {ratio:.2f} (bound <= 0.70)"
          + ("" if ratio <= 0.7 else " (over)"))  # fmt: skip


def jaw_map_rigs(out: Path, subj: int, before: bool = True) -> dict[str, Path]:
    """Subject ``subj``'s enrollment (recorded once, sim seed 100 + S, the script with the
    small jaw hold) and two rigs from its hold frames: ``before``, the code before the jaw
    map on the script before it (the small hold's frames left out, ``jaw_map=False``), and
    ``after``, every hold and the map (``before=False``: only that one). Each rig is built
    once (kept in OUT/sS)."""
    import argparse as ap_

    from avrig.commands.enroll import _calibration, hold_frames, record_take
    from fitting.enrollment import enrollment_script, take_t0_ns
    from fitting.personalize import PersonalizeConfig, personalize
    from fitting.rig import generic_rig

    folder = out / f"s{subj}"
    take = folder / "enroll.mcap"
    segments = enrollment_script(0)
    if not take.exists():
        cfg = out / f"enroll{subj}.toml"
        cfg.write_text(f"seed = {100 + subj}\n[subject]\nseed = {subj}\n")
        t0 = time.perf_counter()
        args = ap_.Namespace(backend="sim", subject=f"s{subj}", out=out, take="enroll",
                             sim_config=cfg, cache=None, mic=None, device=None)  # fmt: skip
        record_take(args, segments)
        print(f"s{subj}: enrollment recorded in {time.perf_counter() - t0:.0f} s", flush=True)
    paths = {"before": folder / "rig_before.npz", "after": folder / "rig_after.npz"}
    if not before:
        del paths["before"]
    frames = None
    for name, path in paths.items():
        if path.exists():
            continue
        if frames is None:
            frames = hold_frames(take, segments, take_t0_ns(take), 3)
        use = [f for f in frames if name == "after" or f.segment != "jaw_small"]
        c0 = time.process_time()
        rig, rep = personalize(generic_rig(), use, _calibration(take), name=f"s{subj}",
                               cfg=PersonalizeConfig(jaw_map=name == "after"))  # fmt: skip
        rig.save(path)
        print(f"s{subj} rig {name}: {len(use)} frames, neutral RMS {rep.neutral_rms_mm:.2f} mm, "
              f"expressions {rep.expression_rms_transferred_mm:.2f} -> {rep.expression_rms_mm:.2f}"
              f" mm, jaw scale {rep.jaw_gain:.3f}, jaw map {rig.jaw_map.round(3).tolist()}, "
              f"{time.process_time() - c0:.0f} s CPU", flush=True)  # fmt: skip
    return paths


def jaw_map_bench(out: Path, subjects: list[int], seconds: float, before: bool = True) -> None:
    """Before/after the two-point jaw calibration, per subject: the rigs of
    :func:`jaw_map_rigs`, one speech take (seed 200 + S, 40 ms mic latency) labelled with
    each; the ``after`` rig's labels are also scored without its map (the small hold's
    effect on steps 3-4 alone; ``before=False``: only those two rows, a CPU-bound shortcut)."""
    import dataclasses

    from fitting.labeller import LabelConfig, label_take
    from fitting.rig import FaceRig

    out.mkdir(parents=True, exist_ok=True)
    for subj in subjects:
        paths = jaw_map_rigs(out, subj, before)
        take = record(out, f"h{subj}", seconds, 200 + subj, 40.0, subject=subj)
        truth = dict(np.load(take.with_name(take.stem + ".truth.npz")))
        for name in paths:
            rig = FaceRig.load(paths[name])
            knots = rig.jaw_map
            bare = dataclasses.replace(rig, jaw_map=np.zeros((0, 2)))  # labelled as fitted
            c0 = time.process_time()
            res = label_take(take, bare, LabelConfig(landmarks="none", av_check=False),
                             force=True)  # fmt: skip
            cpu = time.process_time() - c0
            rows = [(name, None)] if name == "before" else [("after, no map", None),
                                                            ("after", knots)]  # fmt: skip
            for row, jm in rows:
                ev = evaluate(res.path, rig, truth, jaw_map=jm)
                cells = " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                                 for k, v in ev.items())  # fmt: skip
                print(f"s{subj} {row:14s} {cells}", flush=True)
            print(f"s{subj} {name} labelled in {cpu:.0f} s CPU", flush=True)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, default=Path("/tmp/avrig-bench-label"))
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--enroll", action="store_true")
    ap.add_argument("--landmarks", default="none")
    ap.add_argument("--compare-tree", type=Path, default=None)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--subjects", type=int, nargs="+", default=None,
                    help="held-out sim subject seeds (never 4, the tuning subject)")  # fmt: skip
    ap.add_argument("--jaw-map", type=int, nargs="+", default=None, metavar="S",
                    help="before/after the jaw map on these sim subject seeds")  # fmt: skip
    ap.add_argument("--no-before", action="store_true",
                    help="--jaw-map: skip the rig of the code before (one rig build less)")  # fmt: skip
    args = ap.parse_args()
    if args.jaw_map is not None:
        jaw_map_bench(args.out, args.jaw_map, args.seconds, before=not args.no_before)
        return 0
    if args.subjects is not None:
        if 4 in args.subjects:
            print("subject 4 is the tuning subject: pick held-out seeds (e.g. 5 6)")
            return 2
        held_out(args.out, args.subjects, args.seconds, args.landmarks)
        return 0
    if args.compare_tree is not None:
        take = record(args.out, f"speed{args.seconds:g}", args.seconds, 7, 0.0)
        compare_trees(take, args.out / "s3" / "rig.npz", args.compare_tree, args.rounds)
        return 0
    from fitting.labeller import LabelConfig, label_take
    from fitting.rig import FaceRig, generic_rig

    out = args.out
    (out / "s3").mkdir(parents=True, exist_ok=True)
    if args.enroll or not (out / "s3" / "rig.npz").exists():
        (out / "enroll.toml").write_text("seed = 11\n[subject]\nseed = 3\n")
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "avrig", "enroll", "--backend", "sim", "--subject",
                        "s3", "--out", str(out), "--sim-config", str(out / "enroll.toml")],
                       check=True)  # fmt: skip
        print(f"enroll: {time.perf_counter() - t0:.0f} s wall")
    personal = FaceRig.load(out / "s3" / "rig.npz")
    takes = [record(out, "t0", args.seconds, 7, 0.0), record(out, "t40", args.seconds, 8, 40.0)]
    rows = {}
    for name, rig in (("generic", generic_rig()), ("personal", personal)):  # personal's left
        for take in takes:
            truth = dict(np.load(take.with_name(take.stem + ".truth.npz")))
            c0, t0 = time.process_time(), time.perf_counter()
            res = label_take(take, rig, LabelConfig(landmarks=args.landmarks), force=True)
            cpu, wall = time.process_time() - c0, time.perf_counter() - t0
            ev = evaluate(res.path, rig, truth)
            ev["cpu_ms_per_depth_frame"] = 1000 * cpu / res.depth_frames
            ev["av_late_ms"] = (res.av_offset or {}).get("audio_late_ms", float("nan"))
            rows[(name, take.stem)] = ev
            print(
                f"{name:8s} {take.stem:4s} "
                + " ".join(
                    f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in ev.items()
                )
            )
            print(f"         wall {wall:.1f} s for {res.depth_frames} depth frames "
                  f"({res.depth_frames / wall:.1f}/s wall, {1000 / ev['cpu_ms_per_depth_frame']:.1f}"
                  " /s per core)")  # fmt: skip
    gain = 1 - np.mean([rows[("personal", t.stem)]["mae"] for t in takes]) / np.mean(
        [rows[("generic", t.stem)]["mae"] for t in takes]
    )
    print(f"personalised rig lowers the MAE by {100 * gain:.0f}% against the generic rig")
    depth_frames = {t.stem: 0 for t in takes}
    for take in takes:
        truth = np.load(take.with_name(take.stem + ".truth.npz"))
        depth_frames[take.stem] = int(len(truth["depth_seq"]) - truth["depth_dropped"].sum())
    for w in (1, 2):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "avrig", "label", *map(str, takes), "--workers",
                        str(w), "--force", "--landmarks", args.landmarks], check=True,
                       capture_output=True)  # fmt: skip
        wall = time.perf_counter() - t0
        n = sum(depth_frames.values())
        print(f"avrig label, 2 takes, --workers {w}: {wall:.1f} s wall, {n} depth frames "
              f"({n / wall:.1f} depth frames/s)")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
