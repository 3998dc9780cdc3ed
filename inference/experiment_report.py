"""The paper experiment's report: measures, the issue's four checks, tables and pictures.

Inputs are the evaluations of :func:`inference.evaluate.evaluate_run` (one per system, with
the per-utterance lip errors) and the learning curves of :mod:`inference.experiment`
(``RUN/curves.json``). Everything here is arithmetic on those; nothing is trained or run.

The four checks (issue 15), each measured yes / no with its figures, on held-out subjects:

1. ``av_beats_video_only``: every audiovisual system wins more utterances than it loses
   against video-only on challenging video, and loses no more than it wins on clean video.
2. ``energy_ratio_rises_with_dropout``: the audio-only jawOpen energy ratio rises strictly
   along ``av``, ``av-drop0.25``, ``av-drop0.4``, ``av-drop0.5`` (all four trained, else not
   measured: the figures of those trained are still given).
3. ``causal_beats_video_only_and_trails``: each causal system wins more than it loses
   against video-only on challenging video, and its mean challenging lip error is above the
   non-causal system with the same dropout.
4. ``closure_score``: the best audiovisual system's balanced closure score (hit rate minus
   false-closure rate) on challenging video is at least :data:`CLOSURE_SCORE_MIN`.

A check whose systems were not trained is ``None`` (not measured), never a pass.
"""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from inference.experiment import BASELINE, SYSTEMS, ExperimentConfig

CLOSURE_SCORE_MIN = 0.8
DROPOUT_ORDER = ("av", "av-drop0.25", "av-drop0.4", "av-drop0.5")
GROUPS = ("clean", "challenging")
CURVES_FILE = "curves.json"


def balanced_closure(stats: dict[str, Any]) -> float:
    """Hit rate minus false-closure rate (Youden's J) of one ``closure_stats`` result: a model
    that closes the lips everywhere hits every closure and scores 0."""
    hit, false = stats.get("hit_rate", math.nan), stats.get("false_closure_rate", math.nan)
    return float(hit - false)


def mean_lip_error(utterances: list[dict[str, Any]], group: str) -> float:
    """Mean per-utterance lip error over the utterances of a condition group ("all": every one)."""
    from inference.evaluate import condition_group

    errs = [u["lip_error"] for u in utterances
            if group == "all" or condition_group(u["condition"]) == group]  # fmt: skip
    return float(np.mean(errs)) if errs else math.nan


def _system_row(ev: dict[str, Any], base: dict[str, Any] | None, tie_rel: float) -> dict[str, Any]:
    from inference.evaluate import compare_utterances

    av = ev["modes"]["av"]
    lc = av["lip_closure"]
    row: dict[str, Any] = {
        "speech_mae": av["speech_mae"],
        "other_mae": av["other_mae"],
        "closure_hit_rate": {g: lc[g]["hit_rate"] for g in lc},
        "closure_mean_gap": {g: lc[g]["mean_gap"] for g in lc},
        "false_closure_rate": {g: lc[g]["false_closure_rate"] for g in lc},
        "closure_balanced": {g: balanced_closure(lc[g]) for g in lc},
        "lip_error_mean": {g: mean_lip_error(av["utterances"], g) for g in (*GROUPS, "all")},
        "jaw_av": av["jaw"],
    }
    if "audio" in ev["modes"]:
        row["jaw_audio_only"] = ev["modes"]["audio"]["jaw"]
        row["jaw_video_only_input"] = ev["modes"]["video"]["jaw"]
        row["speech_mae_audio_only"] = ev["modes"]["audio"]["speech_mae"]
        row["speech_mae_video_only_input"] = ev["modes"]["video"]["speech_mae"]
    if base is not None:
        row["vs_video_only"] = compare_utterances(
            av["utterances"], base["modes"]["av"]["utterances"], tie_rel=tie_rel
        )
    return row


def _tally(row: dict[str, Any], group: str) -> dict[str, float] | None:
    t: dict[str, float] | None = row.get("vs_video_only", {}).get(group)
    return t


def check_av_beats_video_only(rows: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Check 1: wins > losses on challenging, losses <= wins on clean, every AV system."""
    per: dict[str, Any] = {}
    for n, r in rows.items():
        if n == BASELINE:
            continue
        ch, cl = _tally(r, "challenging"), _tally(r, "clean")
        per[n] = {
            "challenging": None if ch is None else [ch["wins"], ch["ties"], ch["losses"]],
            "clean": None if cl is None else [cl["wins"], cl["ties"], cl["losses"]],
            "passed": bool(ch is not None and ch["wins"] > ch["losses"]
                           and (cl is None or cl["losses"] <= cl["wins"])),
        }  # fmt: skip
    passed = bool(per) and all(v["passed"] for v in per.values())
    failing = [n for n, v in per.items() if not v["passed"]]
    return {
        "passed": passed if per else None,
        "figures": per,
        "detail": "every system passes"
        if passed
        else "not passing: "
        + "; ".join(
            f"{n} challenging w/t/l {per[n]['challenging']}, clean {per[n]['clean']}"
            for n in failing
        ),
    }


def check_energy_rises(rows: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Check 2: the audio-only jaw energy ratio rises strictly along :data:`DROPOUT_ORDER`."""
    seq = [(n, rows[n]["jaw_audio_only"]["energy_ratio"]) for n in DROPOUT_ORDER
           if n in rows and "jaw_audio_only" in rows[n]]  # fmt: skip
    chain = " -> ".join(f"{n} {v:.3f}" for n, v in seq)
    if len(seq) < len(DROPOUT_ORDER):
        # a rise over two of the four points is not the claim: reported, not judged
        return {"passed": None, "figures": dict(seq),
                "detail": f"needs all of {', '.join(DROPOUT_ORDER)}; trained: {chain or 'none'}"}  # fmt: skip
    vals = [v for _n, v in seq]
    passed = all(b > a for a, b in itertools.pairwise(vals))
    return {
        "passed": bool(passed),
        "figures": dict(seq),
        "detail": chain,
    }


def check_causal(rows: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Check 3: each causal system beats video-only on challenging video (wins > losses) and
    its mean challenging lip error is above the non-causal system with the same dropout."""
    per: dict[str, Any] = {}
    for s in SYSTEMS:
        if s.context != "causal" or s.name not in rows:
            continue
        r = rows[s.name]
        partner = next((p.name for p in SYSTEMS if p.context == "noncausal" and not p.video_only
                        and p.audio_drop == s.audio_drop and p.video_drop == s.video_drop), None)  # fmt: skip
        ch = _tally(r, "challenging")
        beats = bool(ch is not None and ch["wins"] > ch["losses"])
        err = r["lip_error_mean"]["challenging"]
        p_err = rows[partner]["lip_error_mean"]["challenging"] if partner in rows else None
        trails = None if p_err is None else bool(err > p_err)
        per[s.name] = {
            "challenging_wtl": None if ch is None else [ch["wins"], ch["ties"], ch["losses"]],
            "beats_video_only": beats,
            "lip_error_challenging": err,
            "noncausal": partner if partner in rows else None,
            "noncausal_lip_error_challenging": p_err,
            "trails_noncausal": trails,
        }
    if not per:
        return {"passed": None, "figures": per, "detail": "no causal system trained"}
    passed = all(v["beats_video_only"] and v["trails_noncausal"] is not False for v in per.values())
    return {
        "passed": bool(passed),
        "figures": per,
        "detail": "; ".join(
            f"{n}: w/t/l {v['challenging_wtl']} vs video-only, lip error {v['lip_error_challenging']:.4f}"
            + (f" vs {v['noncausal']} {v['noncausal_lip_error_challenging']:.4f}"
               if v["noncausal"] else "")
            for n, v in per.items()
        ),
    }  # fmt: skip


def check_closure_score(rows: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Check 4: the best audiovisual balanced closure score on challenging video >= 0.8."""
    scores = {n: r["closure_balanced"].get("challenging", math.nan) for n, r in rows.items()}
    av = {n: v for n, v in scores.items() if n != BASELINE and np.isfinite(v)}
    if not av:
        return {
            "passed": None,
            "figures": scores,
            "detail": "no closure frame on challenging video",
        }
    best = max(av, key=lambda n: av[n])
    return {
        "passed": bool(av[best] >= CLOSURE_SCORE_MIN),
        "figures": {"scores": scores, "best": best, "best_score": av[best]},
        "detail": f"best {best} {av[best]:.3f} (need >= {CLOSURE_SCORE_MIN}); "
        f"video-only {scores.get(BASELINE, math.nan):.3f}",
    }


CHECKS = (
    ("av_beats_video_only", check_av_beats_video_only,
     "every audiovisual system beats video-only per utterance on challenging video, no worse on clean"),
    ("energy_ratio_rises_with_dropout", check_energy_rises,
     "the audio-only jawOpen energy ratio rises with the dropout P that trains the audio alone (0 -> 0.25 -> 0.4 -> 0.5)"),
    ("causal_beats_video_only_and_trails", check_causal,
     "the causal systems beat video-only on challenging video and trail the non-causal ones"),
    ("closure_score", check_closure_score,
     f"the best audiovisual balanced closure score on challenging video >= {CLOSURE_SCORE_MIN}"),
)  # fmt: skip


def summarise(
    cfg: ExperimentConfig,
    evals: dict[str, dict[str, Any]],
    timings: dict[str, float],
    curves: dict[str, dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """The report's numbers from every system's evaluation (and learning curves)."""
    base = evals.get(BASELINE)
    rows = {
        n: _system_row(ev, None if n == BASELINE else base, cfg.tie_rel) for n, ev in evals.items()
    }
    checks = {}
    for key, fn, claim in CHECKS:
        res = fn(rows)
        checks[key] = {"claim": claim, **res}
    out: dict[str, Any] = {
        "config": {k: str(v) if isinstance(v, Path) else v for k, v in cfg.__dict__.items()},
        "timings_s": timings,
        "systems": rows,
        "checks": checks,
    }
    if curves:
        out["curves"] = {n: {"final_train_loss": c["train"][-1]["loss"] if c["train"] else None,
                             "final_val_loss": c["val"][-1]["loss"] if c["val"] else None,
                             "val_points": len(c["val"])}
                         for n, c in curves.items()}  # fmt: skip
    return out


def _fmt(v: Any, p: int = 3) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-"
    return f"{v:.{p}f}" if isinstance(v, float) else str(v)


def _yes_no(v: bool | None) -> str:
    return "not measured" if v is None else ("yes" if v else "no")


def format_report(rep: dict[str, Any], command: str) -> str:
    """``report.md``: the setting, the four checks, the per-utterance comparison, the table."""
    c = rep["config"]
    lines = [
        "# The paper's experiment on simulated subjects",
        "",
        f"Command: `{command}`",
        "",
        f"{c['n_train']} training + {c['n_held_out']} held-out simulated subjects (seeds "
        f"{c['subject_seeds'][: c['n_train'] + c['n_held_out']]}), a clean and a challenging take "
        f"each ({c['take_seconds']} s, {c['rgb_fps']} fps), targets = the simulator's ground truth "
        f"(labels source `sim-truth`, not the labeller); {c['steps']} steps of {c['batch_size']} "
        f"clips per system, Adam lr {c['lr']}, closure weight {c.get('closure_weight', 0.0)}, "
        f"seed {c['seed']}. Held-out subjects only. Time "
        "spent (all invocations): "
        + ", ".join(f"{k} {v:.0f} s" for k, v in rep["timings_s"].items())
        + ".",
        "",
        "## The issue's four checks, as measured",
        "",
    ]
    for i, (key, ch) in enumerate(rep["checks"].items(), 1):
        lines.append(f"{i}. **{_yes_no(ch['passed'])}**: {ch['claim']} ({key}). "
                     f"{ch['detail']}.")  # fmt: skip
    lines += [
        "",
        "## Per held-out utterance: audiovisual system vs video-only (lower lip error wins)",
        "",
        f"Lip error = MAE over the 31 speech controls; ties within {100 * c['tie_rel']:.0f} % "
        "of the two errors' mean. Counterpart of the paper's Figures 3 and 4.",
        "",
        "| system | clean: wins / ties / losses | challenging: wins / ties / losses | all |",
        "|---|---|---|---|",
    ]
    for name, r in rep["systems"].items():
        if "vs_video_only" not in r:
            continue
        cells = []
        for g in (*GROUPS, "all"):
            t = r["vs_video_only"].get(g)
            cells.append("-" if t is None else
                         f"{t['wins']} / {t['ties']} / {t['losses']} (n={t['n']})")  # fmt: skip
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "## Errors, lip closures and the jaw (held-out subjects)",
        "",
        "Closure frames: /p b m/ from the truth's phones, each shifted by its own lip lead "
        "(`phone_lead_s`), where the truth's lips are closed (`jawOpen - mouthClose <= 0.02`). "
        "Balanced closure score = hit rate - false-closure rate (speech frames with open lips "
        "predicted closed). Jaw: each take's mean removed; energy ratio = var(pred) / "
        "var(truth) (the paper's Figure 2).",
        "",
        "| system | speech MAE | lip error clean / challenging | closure hit challenging "
        "| false closures challenging | balanced closure challenging | jaw r (av) "
        "| jaw energy ratio (av) "
        "| jaw r (audio only) | jaw energy ratio (audio only) | jaw energy ratio (video only) "
        "| val loss (final) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    curves = rep.get("curves", {})
    for name, r in rep["systems"].items():
        ja, jv = r.get("jaw_audio_only", {}), r.get("jaw_video_only_input", {})
        le = r["lip_error_mean"]
        lines.append(
            f"| {name} | {_fmt(r['speech_mae'], 4)} | {_fmt(le['clean'], 4)} / "
            f"{_fmt(le['challenging'], 4)} | {_fmt(r['closure_hit_rate'].get('challenging'))} | "
            f"{_fmt(r['false_closure_rate'].get('challenging'))} | "
            f"{_fmt(r['closure_balanced'].get('challenging'))} | {_fmt(r['jaw_av']['corr'])} | "
            f"{_fmt(r['jaw_av']['energy_ratio'])} | "
            f"{_fmt(ja.get('corr'))} | {_fmt(ja.get('energy_ratio'))} | "
            f"{_fmt(jv.get('energy_ratio'))} | "
            f"{_fmt(curves.get(name, {}).get('final_val_loss'), 4)} |"
        )
    lines += ["", "![report](report.png)", "", "![learning curves](curves.png)", ""]
    return "\n".join(lines)


# ---- pictures (OpenCV; matplotlib is not installed) -----------------------------------------

_BLACK = (0, 0, 0)
_WTL_COLOURS = ((60, 170, 60), (180, 180, 180), (60, 60, 210))


def _text(img: Any, s: str, xy: tuple[int, int], scale: float = 0.4) -> None:
    import cv2

    cv2.putText(img, s, xy, cv2.FONT_HERSHEY_SIMPLEX, scale, _BLACK, 1, cv2.LINE_AA)


def draw_report(rep: dict[str, Any], path: Path) -> Path:
    """Three panels: audio-only jaw energy ratio per system (Figure 2's measure), and wins /
    ties / losses against video-only on clean and on challenging video (Figures 3-4)."""
    import cv2

    names = [n for n in rep["systems"] if n != BASELINE]
    w, h = 1500, 420
    img = np.full((h, w, 3), 255, np.uint8)
    pw, ph, top = 400, 260, 40
    bw = pw // max(len(names), 1)
    # Panel 1: energy ratio (0 .. max(1.2, data)).
    left = 50
    _text(img, "audio-only jawOpen energy ratio var(pred)/var(truth)", (10, 22), 0.5)
    cv2.rectangle(img, (left, top), (left + pw, top + ph), _BLACK, 1)
    vals = [
        rep["systems"][n].get("jaw_audio_only", {}).get("energy_ratio", math.nan) for n in names
    ]
    finite = [v for v in vals if np.isfinite(v)]
    vmax = max([1.2, *finite]) if finite else 1.2
    for v in (0.0, 0.5, 1.0):
        y = int(top + ph - v / vmax * ph)
        cv2.line(img, (left, y), (left + pw, y), (220, 220, 220), 1)
        _text(img, f"{v:.1f}", (left - 35, y + 4))
    for i, (n, v) in enumerate(zip(names, vals, strict=True)):
        x = left + i * bw + 6
        if np.isfinite(v):
            y = int(top + ph - min(v, vmax) / vmax * ph)
            cv2.rectangle(img, (x, y), (x + bw - 12, top + ph), (200, 120, 40), -1)
        _vertical_label(img, n, x + 2, top + ph + 8)
    # Panels 2 and 3: stacked wins/ties/losses.
    for k, group in enumerate(GROUPS):
        left = 520 + k * 490
        _text(img, f"vs video-only, {group} video: win / tie / loss", (left - 40, 22), 0.5)
        cv2.rectangle(img, (left, top), (left + pw, top + ph), _BLACK, 1)
        for i, n in enumerate(names):
            t = rep["systems"][n].get("vs_video_only", {}).get(group)
            x = left + i * bw + 6
            if t is not None and t["n"]:
                y = top + ph
                for key, col in zip(("wins", "ties", "losses"), _WTL_COLOURS, strict=True):
                    hh = round(t[key] / t["n"] * ph)
                    cv2.rectangle(img, (x, y - hh), (x + bw - 12, y), col, -1)
                    y -= hh
                _text(img, f"{t['wins']}/{t['ties']}/{t['losses']}", (x, top + ph - 4), 0.3)
            _vertical_label(img, n, x + 2, top + ph + 8)
    for j, (lab, col) in enumerate(zip(("win", "tie", "loss"), _WTL_COLOURS, strict=True)):
        cv2.rectangle(img, (w - 60, top + 20 * j), (w - 48, top + 20 * j + 12), col, -1)
        _text(img, lab, (w - 44, top + 20 * j + 11))
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img)
    return path


def draw_curves(curves: dict[str, dict[str, Any]], path: Path) -> Path:
    """One panel per system: training loss (blue, the trainer's log rows) and held-out
    validation loss (orange) against step, log10 axis shared by all panels."""
    import cv2

    names = list(curves)
    cols = min(4, max(len(names), 1))
    rows = math.ceil(len(names) / cols) if names else 1
    pw, ph = 300, 200
    cell_w, cell_h = pw + 70, ph + 60
    img = np.full((rows * cell_h + 30, cols * cell_w, 3), 255, np.uint8)
    _text(img, "loss (log10) vs step: training (blue), held-out validation (orange)", (10, 18), 0.5)
    ys = [r["loss"] for c in curves.values() for k in ("train", "val") for r in c[k]
          if r["loss"] > 0]  # fmt: skip
    y0 = math.floor(np.log10(min(ys)) * 2) / 2 if ys else -3.0
    y1 = max(math.ceil(np.log10(max(ys)) * 2) / 2 if ys else 0.0, y0 + 0.5)
    for i, n in enumerate(names):
        left = (i % cols) * cell_w + 55
        top = (i // cols) * cell_h + 50
        cv2.rectangle(img, (left, top), (left + pw, top + ph), _BLACK, 1)
        _text(img, n, (left, top - 6), 0.45)
        c = curves[n]
        s1 = max([1.0] + [r["step"] for k in ("train", "val") for r in c[k]])
        for v in np.arange(y0, y1 + 1e-9, 0.5):
            yy = int(top + (y1 - v) / (y1 - y0) * ph)
            cv2.line(img, (left, yy), (left + pw, yy), (225, 225, 225), 1)
            _text(img, f"{v:.1f}", (left - 35, yy + 4), 0.35)
        _text(img, f"{int(s1)}", (left + pw - 20, top + ph + 14), 0.35)
        _text(img, "0", (left, top + ph + 14), 0.35)
        for key, col in (("train", (200, 80, 0)), ("val", (0, 140, 255))):
            pts = [(left + r["step"] / s1 * pw, top + (y1 - np.log10(r["loss"])) / (y1 - y0) * ph)
                   for r in c[key] if r["loss"] > 0]  # fmt: skip
            if len(pts) >= 2:
                arr = np.round(np.array(pts)).astype(np.int32)
                cv2.polylines(img, [arr], False, col, 2, cv2.LINE_AA)
            for x, y in pts:
                cv2.circle(img, (round(x), round(y)), 2, col, -1)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img)
    return path


def _vertical_label(img: Any, text: str, x: int, y: int) -> None:
    import cv2

    tw = 8 * len(text) + 4
    patch = np.full((14, tw, 3), 255, np.uint8)
    cv2.putText(patch, text, (1, 11), cv2.FONT_HERSHEY_SIMPLEX, 0.35, _BLACK, 1, cv2.LINE_AA)
    rot = np.ascontiguousarray(np.rot90(patch, -1))
    hh, ww = rot.shape[:2]
    hh = min(hh, img.shape[0] - y)
    ww = min(ww, img.shape[1] - x)
    if hh > 0 and ww > 0:
        img[y : y + hh, x : x + ww] = np.minimum(img[y : y + hh, x : x + ww], rot[:hh, :ww])


def read_curves(run_dir: Path) -> dict[str, Any] | None:
    """``RUN/curves.json`` or None."""
    p = Path(run_dir) / CURVES_FILE
    return json.loads(p.read_text()) if p.is_file() else None
