"""Evaluation of a trained run on held-out subjects: errors, lip closures, the jaw's energy.

Every labelled (``valid & 1``) frame of the evaluated subjects is run through the run's newest
checkpoint (torch, :class:`TorchModel`; the exported ONNX model gives the same outputs within
1e-5, tested, but the ONNX export of a video-only model drops its unused ``logmel`` input,
which ``OnnxModel`` then refuses), three ways
for an audiovisual model: with both inputs ("av"), audio only ("audio": the crop zeroed) and
video only ("video": the normalised log-mel zeroed), the zero inputs modality dropout trains
with. A video-only model is run once ("av" = its normal input).

Measures, per way:

* **MAE per blendshape** (52, ARKit order) and its means over the 31 speech controls
  (``fitting.arkit.SPEECH_INDICES``) and the 21 others.
* **Lip-closure hit rate** on /p b m/: the closure frames are those the dataset flags
  ``bilabial`` (the frame's time plus the lead lies in a /p b m/ phone of the take) where the
  target lips are closed; a hit is a frame where the predicted lips are closed too. Lips
  closed means ``jawOpen - mouthClose <= LIPS_CLOSED_GAP`` (0.02): the same definition as the
  simulator's ground truth (``sim/visemes.py``, ``lips_closed``), restated here because
  production code does not import ``sim/``. Also the false-closure rate (predicted closed
  where the true lips are open, on speech frames) and the mean predicted gap
  ``max(jawOpen - mouthClose, 0)`` on those frames (a continuous view of the same thing).
  Split by video condition ("clean" and "challenging" = any other sim condition).
* **jawOpen correlation and energy ratio** against the target (the paper's Figure 2): each
  take's mean is removed from both signals; correlation is Pearson's over the pooled
  frames; the energy ratio is ``sum((p - mean_take p)^2) / sum((y - mean_take y)^2)``, i.e.
  ``var(pred) / var(truth)`` pooled over takes. Below 1 the prediction is flatter than the
  truth (the under-articulated audio-only output of a model trained without dropout).
* **Per-utterance lip error** for the comparisons (the objective counterpart of the paper's
  preference tests): the MAE over the 31 speech controls on an utterance's frames, with its
  closure frames and hits. Utterances come from the dataset (phones); a dataset without
  phones is cut into ``SEGMENT_FRAMES``-frame segments per take instead.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from capture.errors import ConfigError
from fitting.arkit import BLENDSHAPE_NAMES, INDEX, OTHER_INDICES, SPEECH_INDICES

# Same rule and threshold as sim/visemes.py lips_closed (the rig's convention: mouthClose
# closes the lips over an open jaw; they touch when mouthClose reaches jawOpen).
LIPS_CLOSED_GAP = 0.02
SEGMENT_FRAMES = 120
MODES = ("av", "audio", "video")
CLEAN = "clean"
EVAL_FILE = "eval.json"
PREDICTIONS_FILE = "predictions.npz"
_JAW, _CLOSE = INDEX["jawOpen"], INDEX["mouthClose"]


def lips_closed(weights: npt.ArrayLike, gap: float = LIPS_CLOSED_GAP) -> npt.NDArray[np.bool_]:
    """Per row of ``(..., 52)`` weights: ``jawOpen - mouthClose <= gap``."""
    w = np.asarray(weights)
    return np.asarray((w[..., _JAW] - w[..., _CLOSE]) <= gap)


def condition_group(condition: str) -> str:
    """Group a condition: "clean" stays; every other video condition (noisy, dark, blur, occluded) is
    "challenging"; a real take's condition is kept as it is."""
    if condition == CLEAN or condition == "real":
        return condition
    return "challenging"


def jaw_stats(pred: npt.ArrayLike, truth: npt.ArrayLike, groups: npt.ArrayLike) -> dict[str, float]:
    """Correlation and energy ratio of two signals, each group's (take's) mean removed."""
    p = np.asarray(pred, np.float64).copy()
    y = np.asarray(truth, np.float64).copy()
    g = np.asarray(groups)
    for k in np.unique(g):
        m = g == k
        p[m] -= p[m].mean()
        y[m] -= y[m].mean()
    ey, ep = float(np.sum(y * y)), float(np.sum(p * p))
    corr = float(np.sum(p * y) / np.sqrt(ep * ey)) if ep > 0 and ey > 0 else float("nan")
    return {"corr": corr, "energy_ratio": ep / ey if ey > 0 else float("nan")}


def closure_stats(
    pred: npt.ArrayLike,
    truth: npt.ArrayLike,
    bilabial: npt.ArrayLike,
    speech: npt.ArrayLike | None = None,
) -> dict[str, float]:
    """Lip-closure frames (bilabial and truly closed), hits, hit rate, mean predicted gap;
    and, on ``speech`` frames whose true lips are open, the false-closure rate (a model that
    always closes the lips would otherwise score every hit)."""
    p, y = np.asarray(pred), np.asarray(truth)
    at = np.asarray(bilabial, bool) & lips_closed(y)
    n = int(at.sum())
    hits = int((at & lips_closed(p)).sum())
    gap = np.maximum(p[..., _JAW] - p[..., _CLOSE], 0.0)[at]
    sp = np.ones(at.shape, bool) if speech is None else np.asarray(speech, bool)
    open_ = sp & ~lips_closed(y)
    n_open = int(open_.sum())
    return {
        "frames": n,
        "hits": hits,
        "hit_rate": hits / n if n else float("nan"),
        "mean_gap": float(gap.mean()) if n else float("nan"),
        "open_frames": n_open,
        "false_closure_rate": float((open_ & lips_closed(p)).sum() / n_open)
        if n_open
        else float("nan"),
    }


@dataclass(frozen=True)
class EvalData:
    """The evaluated rows of a dataset and what they need (all numpy)."""

    rows: npt.NDArray[np.int64]
    crop: npt.NDArray[np.uint8]  # (N, 128, 128)
    logmel: npt.NDArray[np.float32]  # (N, 21, 40) raw
    blendshapes: npt.NDArray[np.float32]  # (N, 52)
    take: npt.NDArray[np.int32]
    utterance: npt.NDArray[np.int32]  # per take; segments where the dataset has none
    bilabial: npt.NDArray[np.bool_]
    condition: tuple[str, ...]  # per row
    take_names: tuple[str, ...]


def load_eval_data(data_dir: Path | str, subjects: Sequence[str]) -> EvalData:
    """Labelled rows of ``subjects`` with crops, windows, targets, utterances, conditions.

    Raises:
        ConfigError: for a data directory without ``dataset.json``/``frames.npz``, unknown
            subjects, or no labelled frame of them.
    """
    from inference.dataset import read_dataset_meta
    from inference.shards import ShardSet

    data_dir = Path(data_dir)
    meta = read_dataset_meta(data_dir)
    shards = ShardSet(data_dir)
    unknown = sorted(set(subjects) - set(shards.subjects))
    if unknown:
        raise ConfigError(f"subjects {unknown} are not in {data_dir}", hint="Check --subjects.")
    ids = [shards.subjects.index(s) for s in subjects]
    valid = shards.column("valid")
    rows = np.flatnonzero(np.isin(shards.column("subject"), ids) & ((valid & 1) > 0))
    if rows.size == 0:
        raise ConfigError(
            f"no labelled frames of {list(subjects)} in {data_dir}", hint="Check the split."
        )
    # datasets keep the per-frame extras in their index; a frames.npz beside it overrides
    legacy = data_dir / "frames.npz"
    bilabial = np.load(legacy)["bilabial"] if legacy.is_file() else shards.column("bilabial")
    take = shards.column("take")[rows]
    utt = shards.column("utterance")[rows].copy()
    if (utt < 0).all():
        # No phones: fixed segments of consecutive rows within each take.
        for t in np.unique(take):
            m = np.flatnonzero(take == t)
            utt[m] = np.arange(m.size) // SEGMENT_FRAMES
    cond_of = {t["take"]: t["condition"] for t in meta["takes"]}
    return EvalData(
        rows=rows.astype(np.int64),
        crop=shards.gather("crop", rows),
        logmel=shards.gather("logmel", rows).astype(np.float32),
        blendshapes=shards.gather("blendshapes", rows),
        take=take,
        utterance=utt,
        bilabial=np.asarray(bilabial, bool)[rows],
        condition=tuple(cond_of.get(shards.takes[int(t)], "unknown") for t in take),
        take_names=tuple(shards.takes),
    )


def save_eval_frames(data: EvalData, path: Path | str) -> Path:
    """The evaluated frames as arrays (``rows``, ``blendshapes`` truth, ``take``,
    ``utterance``, ``bilabial``, ``group``: "clean" / "challenging" per row, ``take_names``),
    the other half of ``RUN/predictions.npz``."""
    path = Path(path)
    np.savez_compressed(
        path,
        rows=data.rows,
        blendshapes=data.blendshapes,
        take=data.take,
        utterance=data.utterance,
        bilabial=data.bilabial,
        group=np.array([condition_group(c) for c in data.condition]),
        take_names=np.array(data.take_names),
    )
    return path


class TorchModel:
    """A checkpoint as a model with :class:`~inference.runtime.OnnxModel`'s ``predict``.

    Inputs as in training: crop / 255, log-mel normalised by the stored statistics; a
    missing input is the zero tensor (a black crop, the training-mean log-mel).

    Raises:
        inference.runtime.ModelError: an unreadable checkpoint.
    """

    def __init__(self, checkpoint: Path | str, threads: int = 2) -> None:
        import torch

        from inference.train import load_model

        torch.set_num_threads(threads)
        self.net, self.norm, meta = load_model(checkpoint)
        self.net_config: dict[str, Any] = meta["net_config"]
        self.audio_frames = self.net.cfg.audio_frames

    def predict(
        self,
        crop: npt.NDArray[np.uint8],
        logmel: npt.NDArray[np.floating],
        *,
        audio_present: bool = True,
        video_present: bool = True,
    ) -> dict[str, npt.NDArray[np.float32]]:
        import torch

        c = torch.from_numpy(np.asarray(crop, np.float32) / 255.0)[:, None]
        m = torch.from_numpy(self.norm.apply(logmel))[:, None]
        if not video_present:
            c = torch.zeros_like(c)
        if not audio_present:
            m = torch.zeros_like(m)
        with torch.no_grad():
            out = self.net(c, m)
        return {k: v.numpy() for k, v in out.items()}


def predict(
    model: Any, data: EvalData, *, audio: bool = True, video: bool = True, batch: int = 256
) -> npt.NDArray[np.float32]:
    """Blendshapes (N, 52) from a :class:`TorchModel` (or an ``OnnxModel``), an input zeroed
    where ``audio``/``video`` is False."""
    t = model.audio_frames
    out = []
    for i in range(0, data.rows.size, batch):
        sl = slice(i, i + batch)
        res = model.predict(
            data.crop[sl], data.logmel[sl, :t], audio_present=audio, video_present=video
        )
        out.append(res["blendshapes"])
    return np.concatenate(out).astype(np.float32)


def utterance_errors(pred: npt.NDArray[np.float32], data: EvalData) -> list[dict[str, Any]]:
    """One row per (take, utterance): frames, lip error (speech-control MAE), closures."""
    speech = np.asarray(SPEECH_INDICES)
    err = np.abs(pred[:, speech] - data.blendshapes[:, speech]).mean(axis=1)
    closed_true = data.bilabial & lips_closed(data.blendshapes)
    hit = closed_true & lips_closed(pred)
    out = []
    keys = np.stack([data.take, data.utterance], 1)
    for t, u in np.unique(keys[data.utterance >= 0], axis=0):
        m = (data.take == t) & (data.utterance == u)
        first = int(np.flatnonzero(m)[0])
        out.append(
            {
                "take": data.take_names[int(t)],
                "utterance": int(u),
                "condition": data.condition[first],
                "frames": int(m.sum()),
                "lip_error": float(err[m].mean()),
                "closure_frames": int(closed_true[m].sum()),
                "closure_hits": int(hit[m].sum()),
            }
        )
    return out


def measure(pred: npt.NDArray[np.float32], data: EvalData) -> dict[str, Any]:
    """All measures of one way of running the model (see the module doc)."""
    y = data.blendshapes
    mae = np.abs(pred - y).mean(axis=0)
    groups = np.array([condition_group(c) for c in data.condition])
    speech = data.utterance >= 0
    closure = {"all": closure_stats(pred, y, data.bilabial, speech)}
    for g in sorted(set(groups.tolist())):
        m = groups == g
        closure[g] = closure_stats(pred[m], y[m], data.bilabial[m], speech[m])
    return {
        "frames": int(y.shape[0]),
        "per_blendshape_mae": dict(zip(BLENDSHAPE_NAMES, mae.round(6).tolist(), strict=True)),
        "mae": float(mae.mean()),
        "speech_mae": float(mae[list(SPEECH_INDICES)].mean()),
        "other_mae": float(mae[list(OTHER_INDICES)].mean()),
        "lip_closure": closure,
        "jaw": jaw_stats(pred[:, _JAW], y[:, _JAW], data.take),
        "utterances": utterance_errors(pred, data),
    }


def run_held_out(run_dir: Path | str) -> list[str]:
    """The held-out subjects of a run (its newest checkpoint's train config).

    Raises:
        ConfigError: a run without a checkpoint.
    """
    from inference.train import latest_checkpoint

    ckpt = latest_checkpoint(run_dir)
    if ckpt is None:
        raise ConfigError(f"No checkpoint in {run_dir}.", hint="Train it first (`avrig train`).")
    meta = json.loads(ckpt.with_suffix(".json").read_text())
    return list(meta["train_config"].get("held_out_subjects", []))


def model_path(run_dir: Path | str) -> Path:
    """``RUN/model.onnx``, exported from the newest checkpoint when it is missing or older.

    Raises:
        ConfigError: a run without a checkpoint.
    """
    from inference.export import export_checkpoint
    from inference.train import latest_checkpoint

    run_dir = Path(run_dir)
    onnx = run_dir / "model.onnx"
    ckpt = latest_checkpoint(run_dir)
    if ckpt is None:
        raise ConfigError(f"No checkpoint in {run_dir}.", hint="Train it first (`avrig train`).")
    if not onnx.is_file() or onnx.stat().st_mtime < ckpt.stat().st_mtime:
        export_checkpoint(ckpt, onnx)
    return onnx


def evaluate_run(
    run_dir: Path | str,
    data_dir: Path | str,
    *,
    subjects: Sequence[str] | None = None,
    threads: int = 2,
    data: EvalData | None = None,
) -> dict[str, Any]:
    """Evaluate a run's newest checkpoint on held-out subjects; writes ``RUN/eval.json``.

    ``subjects`` default to the run's held-out subjects. ``data`` (from
    :func:`load_eval_data`) saves reloading when many runs share a dataset.

    Raises:
        ConfigError: no held-out subjects, a run without checkpoint, a bad data directory.
        inference.runtime.ModelError: an unreadable model.
    """
    from inference.train import latest_checkpoint

    run_dir = Path(run_dir)
    ckpt = latest_checkpoint(run_dir)
    if ckpt is None:
        raise ConfigError(f"No checkpoint in {run_dir}.", hint="Train it first (`avrig train`).")
    if subjects is None:
        subjects = run_held_out(run_dir)
    if not subjects:
        raise ConfigError(
            f"{run_dir} was trained without held-out subjects.",
            hint="Evaluate on subjects it never saw: pass --subjects, or retrain with a split.",
        )
    if data is None:
        data = load_eval_data(data_dir, subjects)
    model = TorchModel(ckpt, threads=threads)
    video_only = bool(model.net_config.get("video_only", False))
    modes = ("av",) if video_only else MODES
    result: dict[str, Any] = {
        "run": str(run_dir),
        "checkpoint": str(ckpt),
        "data": str(data_dir),
        "subjects": list(subjects),
        "net_config": model.net_config,
        "lips_closed_gap": LIPS_CLOSED_GAP,
        "modes": {},
    }
    preds = {}
    for mode in modes:
        pred = predict(model, data, audio=mode != "video", video=mode != "audio")
        preds[mode] = pred
        result["modes"][mode] = measure(pred, data)
    # The predictions themselves, row for row with the evaluated frames (save_eval_frames),
    # so every measure can be recomputed from the files.
    np.savez_compressed(run_dir / PREDICTIONS_FILE, rows=data.rows, **preds)
    (run_dir / EVAL_FILE).write_text(json.dumps(result, indent=1))
    return result


def compare_utterances(
    system: Sequence[dict[str, Any]],
    baseline: Sequence[dict[str, Any]],
    *,
    tie_rel: float = 0.05,
) -> dict[str, dict[str, float]]:
    """Per utterance, which has the lower lip error: wins / ties / losses of ``system``.

    A tie is a difference within ``tie_rel`` of the two errors' mean. Per condition group
    ("clean", "challenging", ...) and "all"; counts and fractions.

    Raises:
        ConfigError: when the two lists are not of the same utterances.
    """
    key = lambda r: (r["take"], r["utterance"])  # noqa: E731
    base = {key(r): r for r in baseline}
    if set(base) != {key(r) for r in system}:
        raise ConfigError("the two evaluations cover different utterances (other data?)")
    tally: dict[str, dict[str, float]] = {}
    for r in system:
        b = base[key(r)]
        d = r["lip_error"] - b["lip_error"]
        tol = tie_rel * 0.5 * (r["lip_error"] + b["lip_error"])
        outcome = "ties" if abs(d) <= tol else ("wins" if d < 0 else "losses")
        for g in ("all", condition_group(r["condition"])):
            t = tally.setdefault(g, {"wins": 0, "ties": 0, "losses": 0, "n": 0})
            t[outcome] += 1
            t["n"] += 1
    for t in tally.values():
        for k in ("wins", "ties", "losses"):
            t[f"{k}_frac"] = t[k] / t["n"] if t["n"] else float("nan")
    return tally


def format_eval(result: dict[str, Any]) -> str:
    """A plain-text summary of :func:`evaluate_run`'s result."""
    lines = [f"run {result['run']} on {', '.join(result['subjects'])}"]
    lines.append(
        f"  {'input':<6} {'frames':>7} {'MAE':>7} {'speech':>7} {'other':>7} "
        f"{'closure hit (clean/chall.)':>27} {'jaw r':>6} {'jaw E':>6}"
    )
    for mode, m in result["modes"].items():
        lc = m["lip_closure"]
        hr = "/".join(
            f"{lc[g]['hit_rate']:.2f}" if g in lc else "-" for g in ("clean", "challenging")
        )
        lines.append(
            f"  {mode:<6} {m['frames']:>7} {m['mae']:>7.4f} {m['speech_mae']:>7.4f} "
            f"{m['other_mae']:>7.4f} {hr:>27} {m['jaw']['corr']:>6.3f} "
            f"{m['jaw']['energy_ratio']:>6.3f}"
        )
    worst = sorted(result["modes"]["av"]["per_blendshape_mae"].items(), key=lambda kv: -kv[1])[:5]
    lines.append("  largest MAE (av): " + ", ".join(f"{k} {v:.3f}" for k, v in worst))
    return "\n".join(lines)
