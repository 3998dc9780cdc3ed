"""The paper's training loss: absolute, temporal and landmark terms, with its weights.

Each training sample is a clip of ``T`` consecutive video frames (``T = 2`` by default), so
predictions and targets carry a (B, T) lead. The terms, all squared errors (the paper does not
name the norm; squared error follows the position/motion terms of Karras et al. 2017, which the
paper's temporal loss builds on):

====================  =========================================================  ======
term                  error                                                      weight
====================  =========================================================  ======
``blendshape``        ``p - y`` on the 52 blendshapes                            1.0
``rotation``          ``p - y`` on the rotation (rx ry rz, rad)                  1e-5
``translation``       ``p - y`` on the translation (tx ty tz, mm)                1e-5
``blendshape_temp``   ``(p[t+1] - p[t]) - (y[t+1] - y[t])`` on the blendshapes   20
``rotation_temp``     the same on the rotation                                   10
``translation_temp``  the same on the translation                                0.001
``landmarks``         ``p - y`` on the 68 x 2 landmarks (normalised crop coords) 5.0
====================  =========================================================  ======

Masks. A term counts an element only where its label is valid (per-frame flags; a temporal
term needs both frames valid) and, when the sample's video was dropped, only the 31 speech
blendshapes count (their absolute and temporal terms): pose, landmarks and the 21 other
blendshapes are not learnable from audio, so their terms are zero for that sample.

Closure (optional, ``closure_weight`` in training; not one of the paper's terms). The lips are
closed where ``jawOpen - mouthClose <= LIPS_CLOSED_GAP`` (the rule of ``inference.evaluate``'s
``lips_closed``), and this term reads that rule on the TARGET blendshapes only, never on any
phone or bilabial flag of a simulator's truth: a studio has only labels. With the gap
``g = jawOpen - mouthClose`` of prediction ``p`` and target ``y``, on each blendshape-valid frame

* target closed: ``relu(g_p - g_y)^2``, the prediction no more open than the target;
* target open: ``relu(min(g_y, 2 * LIPS_CLOSED_GAP) - g_p)^2``, no false closure: the prediction
  no more closed than the target, and only near closure (under twice the threshold), so that
  the term does not turn into an MSE on every open frame.

Both sides count alike per frame, so the network trades misses against false closures. The
two controls are speech controls, so the term counts under video dropout too.

Normalisation. Each term is a sum over its masked elements divided by the NOMINAL element
count (B * T * dims, or B * (T - 1) * dims), not by the number of unmasked ones. A masked sample
therefore contributes zero rather than re-weighting the rest, and the mean over a batch split
across DDP ranks equals the mean over the whole batch exactly (DDP averages gradients).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

from fitting.arkit import INDEX, N_BLENDSHAPES, SPEECH_MASK
from inference.evaluate import LIPS_CLOSED_GAP

LOSS_WEIGHTS: dict[str, float] = {
    "blendshape": 1.0,
    "rotation": 1e-5,
    "translation": 1e-5,
    "blendshape_temp": 20.0,
    "rotation_temp": 10.0,
    "translation_temp": 0.001,
    "landmarks": 5.0,
}

# Bits of the per-frame validity flags stored with each sample (shards.py).
VALID_BLENDSHAPES = 1
VALID_HEAD_POSE = 2
VALID_LANDMARKS = 4


CLOSURE = "closure"
_JAW, _CLOSE = INDEX["jawOpen"], INDEX["mouthClose"]


def loss_weights(closure_weight: float = 0.0) -> dict[str, float]:
    """The paper's weights, plus the closure term's when ``closure_weight > 0``."""
    if closure_weight == 0.0:
        return dict(LOSS_WEIGHTS)
    return {**LOSS_WEIGHTS, CLOSURE: closure_weight}


def lip_gap(blendshapes: torch.Tensor) -> torch.Tensor:
    """``jawOpen - mouthClose`` of ``(..., 52)`` blendshapes; closed at or below
    ``LIPS_CLOSED_GAP``."""
    return blendshapes[..., _JAW] - blendshapes[..., _CLOSE]


def closure_term(p_bs: torch.Tensor, y_bs: torch.Tensor, m_bs: torch.Tensor) -> torch.Tensor:
    """The closure hinge (module docstring) over the (B, T) frames where ``m_bs`` is 1,
    normalised by B * T."""
    g_p, g_y = lip_gap(p_bs), lip_gap(y_bs)
    closed = g_y <= LIPS_CLOSED_GAP
    under = torch.relu(g_p - g_y)
    over = torch.relu(torch.clamp(g_y, max=2.0 * LIPS_CLOSED_GAP) - g_p)
    return _masked_sq(torch.where(closed, under, over), m_bs)


def _masked_sq(err: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """sum(mask * err^2) / err.numel(); mask broadcasts over err."""
    return (err.square() * mask).sum() / err.numel()


def loss_terms(
    pred: Mapping[str, torch.Tensor],
    target: Mapping[str, torch.Tensor],
    valid: torch.Tensor,
    video_present: torch.Tensor,
) -> dict[str, torch.Tensor]:
    """The seven unweighted terms of the paper and the closure term (``CLOSURE``).

    Args:
        pred, target: ``blendshapes`` (B, T, 52), ``head_pose`` (B, T, 6), ``landmarks``
            (B, T, 68, 2).
        valid: (B, T) integer validity flags (``VALID_*`` bits).
        video_present: (B,) bool, False where modality dropout removed the video.
    """
    p_bs, y_bs = pred["blendshapes"], target["blendshapes"]
    p_pose, y_pose = pred["head_pose"], target["head_pose"]
    p_lm, y_lm = pred["landmarks"], target["landmarks"]
    dtype = p_bs.dtype
    v = video_present.to(dtype)[:, None]  # (B, 1)
    valid = valid.to(torch.int64)
    m_bs = ((valid & VALID_BLENDSHAPES) > 0).to(dtype)  # (B, T)
    m_pose = ((valid & VALID_HEAD_POSE) > 0).to(dtype) * v
    m_lm = ((valid & VALID_LANDMARKS) > 0).to(dtype) * v
    speech = torch.as_tensor(SPEECH_MASK, device=p_bs.device).to(dtype)  # (52,)
    # (B, 1, 52): speech controls always; the other ones only with video.
    bs_channels = torch.maximum(speech[None, None, :], v[:, :, None].expand(-1, 1, N_BLENDSHAPES))
    m_bs3 = m_bs[:, :, None] * bs_channels

    def diff(x: torch.Tensor) -> torch.Tensor:
        return x[:, 1:] - x[:, :-1]

    pair = lambda m: m[:, 1:] * m[:, :-1]  # noqa: E731 - both frames of a pair valid
    e_bs, e_pose = p_bs - y_bs, p_pose - y_pose
    d_bs, d_pose = diff(p_bs) - diff(y_bs), diff(p_pose) - diff(y_pose)
    m_pose3 = m_pose[:, :, None]
    m_pose_pair = pair(m_pose)[:, :, None]
    return {
        "blendshape": _masked_sq(e_bs, m_bs3),
        "rotation": _masked_sq(e_pose[..., :3], m_pose3),
        "translation": _masked_sq(e_pose[..., 3:], m_pose3),
        "blendshape_temp": _masked_sq(d_bs, pair(m_bs)[:, :, None] * bs_channels),
        "rotation_temp": _masked_sq(d_pose[..., :3], m_pose_pair),
        "translation_temp": _masked_sq(d_pose[..., 3:], m_pose_pair),
        "landmarks": _masked_sq(p_lm - y_lm, m_lm[:, :, None, None]),
        CLOSURE: closure_term(p_bs, y_bs, m_bs),
    }


def total_loss(
    terms: Mapping[str, torch.Tensor], weights: Mapping[str, float] = LOSS_WEIGHTS
) -> torch.Tensor:
    """Weighted sum of the terms that ``weights`` names (the paper's by default; see
    :func:`loss_weights`)."""
    return sum((weights[k] * terms[k] for k in weights), start=torch.zeros(()))
