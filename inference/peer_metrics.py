"""Scores that tell face-animation systems apart, per take and pooled: the peer comparison's maths.

``bench/bench_peer.py`` runs avrig's live path and MediaPipe's Face Landmarker on the same
recorded takes; this module scores their (N, 52) outputs against a ground truth of the same
frames (ARKit order), and ranks the systems. Pure numpy: no simulator, no devices.

Measures (each also pooled over several takes, :func:`score_pooled`):

* **jawOpen Pearson r and MAE.** A flat prediction has no correlation with anything: its r
  is taken as 0 (Pearson's is undefined for a constant), so the all-zeros floor ranks last
  on r instead of dropping out.
* **Speech r**: the mean Pearson r over the speech controls (``fitting.arkit.SPEECH_INDICES``)
  that move in the truth, i.e. whose standard deviation over the frames is at least
  ``MOVING_STD`` (0.02); a control the truth holds still has no r to recover.
* **Balanced closure score at /p b m/**: the hit rate on closure frames minus the
  false-closure rate elsewhere. Closure frames are those the truth's phones mark /p b m/
  (the frame's time plus that phone's own lip lead lies in the phone:
  ``inference.dataset.bilabial_frames``) where the truth's lips are closed; a hit is a
  closure frame predicted closed. Elsewhere means the frames whose true lips are open; a
  false closure is one of them predicted closed. Closed is ``jawOpen - mouthClose <= 0.02``
  (``inference.evaluate.lips_closed``, the simulator's own rule). A system that always says
  "closed" (the all-zeros face) hits every closure and closes every open frame: score 0.
* **CPU ms per frame**: measured by the caller (all threads of the process), carried here.

Floor rule: the all-zeros prediction (a still face) is scored like a system. An MAE that
the floor matches or beats is reported but flagged and not used to rank: on a take where the
mouth is mostly near rest, a system can lose to doing nothing while tracking the motion well.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from fitting.arkit import INDEX, SPEECH_INDICES
from inference.dataset import bilabial_frames
from inference.evaluate import LIPS_CLOSED_GAP, closure_stats, lips_closed

MOVING_STD = 0.02  # a speech control "moves" in the truth when its std reaches this
FLOOR = "zeros"
_JAW = INDEX["jawOpen"]

# metric -> (higher is better, is an MAE the floor may beat)
METRICS: dict[str, tuple[bool, bool]] = {
    "jaw_r": (True, False),
    "jaw_mae": (False, True),
    "speech_r": (True, False),
    "closure_score": (True, False),
    "false_closure_rate": (False, False),
    "cpu_ms": (False, False),
}


@dataclass(frozen=True)
class TakeTruth:
    """One take's ground truth on the frames a system was scored on.

    Attributes:
        blendshapes: (N, 52) true weights, ARKit order.
        closure: (N,) bool, the frame is a /p b m/ closure (:func:`closure_frames`).
        take: a name for the take (pooling centres each take apart).
    """

    blendshapes: npt.NDArray[np.float64]
    closure: npt.NDArray[np.bool_]
    take: str = ""

    def subset(self, rows: npt.ArrayLike) -> TakeTruth:
        r = np.asarray(rows)
        return TakeTruth(self.blendshapes[r], self.closure[r], self.take)


@dataclass(frozen=True)
class Scores:
    """One system on one take (or pooled takes); rates in [0, 1], NaN where undefined."""

    frames: int
    jaw_r: float
    jaw_mae: float
    speech_r: float
    moving_controls: int
    closure_frames: int
    open_frames: int
    hit_rate: float
    false_closure_rate: float
    closure_score: float
    cpu_ms: float = float("nan")

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def closure_frames(
    truth_blendshapes: npt.ArrayLike,
    times_s: npt.ArrayLike,
    phones: Sequence[tuple[float, float, str]],
    leads_s: float | npt.ArrayLike,
) -> npt.NDArray[np.bool_]:
    """Frames inside a /p b m/ closure: marked by the phones (each shifted by its lead) and
    with the true lips closed. ``times_s`` are the frames' times in seconds from audio sample
    0 (the phones' time base)."""
    marked = bilabial_frames(times_s, phones, leads_s)
    return marked & lips_closed(truth_blendshapes)


def pearson(pred: npt.ArrayLike, truth: npt.ArrayLike) -> float:
    """Pearson's r; 0 when the prediction is flat, NaN when the truth is."""
    p = np.asarray(pred, np.float64)
    y = np.asarray(truth, np.float64)
    p, y = p - p.mean(), y - y.mean()
    ey, ep = float(np.sum(y * y)), float(np.sum(p * p))
    if ey == 0.0:
        return float("nan")
    if ep == 0.0:
        return 0.0
    return float(np.sum(p * y) / np.sqrt(ep * ey))


def _centred(x: npt.NDArray[np.float64], groups: npt.NDArray[Any]) -> npt.NDArray[np.float64]:
    out = x.astype(np.float64).copy()
    for g in np.unique(groups):
        m = groups == g
        out[m] -= out[m].mean(axis=0)
    return out


def _score(
    pred: npt.NDArray[np.float64],
    truth: npt.NDArray[np.float64],
    closure: npt.NDArray[np.bool_],
    groups: npt.NDArray[Any],
    cpu_ms: float,
) -> Scores:
    if pred.shape != truth.shape or pred.ndim != 2 or pred.shape[1] != 52:
        raise ValueError(f"pred {pred.shape} and truth {truth.shape} must both be (N, 52)")
    # r per control with each take's mean removed: pooling never rewards a take's offset
    pc, yc = _centred(pred, groups), _centred(truth, groups)
    speech = list(SPEECH_INDICES)
    moving = [k for k in speech if yc[:, k].std() >= MOVING_STD]
    rs = [pearson(pc[:, k], yc[:, k]) for k in moving]
    # the experiment's closure measure: hits on the closure frames, false closures on every
    # frame whose true lips are open (``closure`` is already closed in the truth)
    cs = closure_stats(pred, truth, closure)
    n_close, n_open = int(cs["frames"]), int(cs["open_frames"])
    hit, false = float(cs["hit_rate"]), float(cs["false_closure_rate"])
    return Scores(
        frames=len(pred),
        jaw_r=pearson(pc[:, _JAW], yc[:, _JAW]),
        jaw_mae=float(np.abs(pred[:, _JAW] - truth[:, _JAW]).mean()) if len(pred) else float("nan"),
        speech_r=float(np.mean(rs)) if rs else float("nan"),
        moving_controls=len(moving),
        closure_frames=n_close,
        open_frames=n_open,
        hit_rate=hit,
        false_closure_rate=false,
        closure_score=hit - false,
        cpu_ms=cpu_ms,
    )


def score_take(pred: npt.ArrayLike, truth: TakeTruth, cpu_ms: float = float("nan")) -> Scores:
    """One system's (N, 52) output against one take's truth (same rows)."""
    p = np.asarray(pred, np.float64)
    return _score(p, truth.blendshapes, truth.closure, np.zeros(len(p), int), cpu_ms)


def score_pooled(
    preds: Sequence[npt.ArrayLike], truths: Sequence[TakeTruth], cpu_ms: float = float("nan")
) -> Scores:
    """Several takes' frames pooled: MAEs and rates over all frames, r with each take's mean
    removed from both signals, the moving controls judged on the pooled, centred truth."""
    if len(preds) != len(truths) or not preds:
        raise ValueError("one prediction per truth, at least one take")
    p = np.concatenate([np.asarray(x, np.float64) for x in preds])
    y = np.concatenate([t.blendshapes for t in truths])
    c = np.concatenate([t.closure for t in truths])
    g = np.concatenate([np.full(len(t.blendshapes), i) for i, t in enumerate(truths)])
    return _score(p, y, c, g, cpu_ms)


def floor_flags(scores: Mapping[str, Scores], floor: str = FLOOR) -> dict[str, set[str]]:
    """Per system, the MAE metrics the floor's MAE matches or beats (reported, not ranked)."""
    out: dict[str, set[str]] = {name: set() for name in scores}
    if floor not in scores:
        return out
    for metric, (_higher, is_mae) in METRICS.items():
        if not is_mae:
            continue
        f = getattr(scores[floor], metric)
        for name, s in scores.items():
            v = getattr(s, metric)
            if name != floor and np.isfinite(v) and np.isfinite(f) and f <= v:
                out[name].add(metric)
    return out


def rank(
    scores: Mapping[str, Scores], metric: str, floor: str = FLOOR
) -> tuple[list[str], str | None]:
    """Systems best first on ``metric`` (NaNs and floor-flagged MAEs left out), and why a
    system was left out (None if none was). The floor itself ranks like a system."""
    higher, _ = METRICS[metric]
    flags = floor_flags(scores, floor)
    ranked, left = [], []
    for name, s in scores.items():
        v = getattr(s, metric)
        if not np.isfinite(v):
            left.append(f"{name}: no value")
        elif metric in flags[name]:
            left.append(f"{name}: the floor beats its MAE")
        else:
            ranked.append(name)
    ranked.sort(key=lambda n: getattr(scores[n], metric), reverse=higher)
    return ranked, "; ".join(left) or None


def verdict(
    scores: Mapping[str, Scores], metric: str, a: str, b: str, tie_below: float = 0.0
) -> str:
    """One line: which of systems ``a`` and ``b`` wins ``metric``, by how much, or why it is
    not ranked; a difference under ``tie_below`` is a tie (below what a rerun moves)."""
    higher, _ = METRICS[metric]
    ranked, why = rank(scores, metric)
    va, vb = getattr(scores[a], metric), getattr(scores[b], metric)
    if a not in ranked or b not in ranked:
        return f"{metric}: not ranked ({why})"
    if abs(va - vb) <= tie_below:
        return f"{metric}: tie ({va:.3f} vs {vb:.3f}, within {tie_below:g})"
    win, lose = (a, b) if (va > vb) == higher else (b, a)
    d = abs(va - vb)
    return (
        f"{metric}: {win} beats {lose} by {d:.3f} ({getattr(scores[win], metric):.3f} vs "
        f"{getattr(scores[lose], metric):.3f})"
    )


__all__ = [
    "FLOOR",
    "LIPS_CLOSED_GAP",
    "METRICS",
    "MOVING_STD",
    "Scores",
    "TakeTruth",
    "closure_frames",
    "floor_flags",
    "pearson",
    "rank",
    "score_pooled",
    "score_take",
    "verdict",
]
