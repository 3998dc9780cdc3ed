"""The training loss: weights, masks under modality dropout, temporal terms, normalisation."""

from __future__ import annotations

import pytest
import torch

from fitting.arkit import INDEX, OTHER_INDICES, SPEECH_INDICES
from inference.evaluate import LIPS_CLOSED_GAP, lips_closed
from inference.losses import (
    CLOSURE,
    LOSS_WEIGHTS,
    closure_term,
    loss_terms,
    loss_weights,
    total_loss,
)

ALL = 1 | 2 | 4


def batch(b: int = 4, t: int = 2, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "blendshapes": torch.rand(b, t, 52, generator=g),
        "head_pose": torch.randn(b, t, 6, generator=g) * torch.tensor([0.2, 0.2, 0.2, 30, 30, 30]),
        "landmarks": torch.rand(b, t, 68, 2, generator=g),
    }


def test_weights_are_the_papers():
    assert LOSS_WEIGHTS == {
        "blendshape": 1.0,
        "rotation": 1e-5,
        "translation": 1e-5,
        "blendshape_temp": 20.0,
        "rotation_temp": 10.0,
        "translation_temp": 0.001,
        "landmarks": 5.0,
    }


def test_perfect_prediction_costs_nothing_and_errors_cost_their_squares():
    y = batch()
    valid = torch.full((4, 2), ALL)
    video = torch.ones(4, dtype=torch.bool)
    assert float(total_loss(loss_terms(y, y, valid, video))) == 0.0
    p = {k: v.clone() for k, v in y.items()}
    p["blendshapes"] = p["blendshapes"] + 0.1  # a constant offset: absolute error only
    terms = loss_terms(p, y, valid, video)
    assert float(terms["blendshape"]) == pytest.approx(0.01, rel=1e-4)
    assert float(terms["blendshape_temp"]) == pytest.approx(0.0, abs=1e-10)
    assert float(total_loss(terms)) == pytest.approx(0.01, rel=1e-4)


def test_temporal_term_sees_motion_errors_the_absolute_one_misses_little():
    y = batch()
    p = {k: v.clone() for k, v in y.items()}
    p["head_pose"][:, 1, 3] += 10.0  # second frame's tx 10 mm off: a motion error too
    terms = loss_terms(p, y, torch.full((4, 2), ALL), torch.ones(4, dtype=torch.bool))
    assert float(terms["translation"]) == pytest.approx(100.0 / (2 * 3), rel=1e-5)
    assert float(terms["translation_temp"]) == pytest.approx(100.0 / 3, rel=1e-5)
    assert float(terms["rotation"]) == 0.0


def test_dropped_video_trains_only_the_speech_blendshapes():
    y = batch()
    p = {k: v + 0.5 for k, v in y.items()}
    valid = torch.full((4, 2), ALL)
    video = torch.tensor([False, False, False, False])
    terms = loss_terms(p, y, valid, video)
    for k in ("rotation", "translation", "rotation_temp", "translation_temp", "landmarks"):
        assert float(terms[k]) == 0.0, k
    # only 31 of 52 channels count, normalised by the nominal 52
    assert float(terms["blendshape"]) == pytest.approx(0.25 * 31 / 52, rel=1e-5)
    # and gradients reach only the speech controls
    pb = p["blendshapes"].clone().requires_grad_(True)
    total_loss(loss_terms({**p, "blendshapes": pb}, y, valid, video)).backward()
    g = pb.grad.abs().sum(dim=(0, 1))
    assert torch.all(g[list(SPEECH_INDICES)] > 0) and torch.all(g[list(OTHER_INDICES)] == 0)


def test_validity_flags_mask_each_label_kind():
    y = batch(b=1)
    p = {k: v + 0.5 for k, v in y.items()}
    video = torch.ones(1, dtype=torch.bool)
    no_pose = loss_terms(p, y, torch.tensor([[1 | 4, 1 | 4]]), video)
    assert float(no_pose["rotation"]) == 0.0 and float(no_pose["landmarks"]) > 0
    one_frame = loss_terms(p, y, torch.tensor([[ALL, 4]]), video)
    assert float(one_frame["blendshape"]) == pytest.approx(0.25 / 2, rel=1e-5)
    assert float(one_frame["blendshape_temp"]) == 0.0  # a pair needs both frames labelled


def test_the_mean_over_a_split_batch_is_the_mean_of_the_halves():
    # Nominal normalisation: what DDP's gradient averaging relies on, even with masks.
    y, p = batch(b=8, seed=1), batch(b=8, seed=2)
    valid = torch.full((8, 2), ALL)
    valid[1, 0] = 0
    video = torch.tensor([True, False, True, True, False, True, True, True])
    whole = total_loss(loss_terms(p, y, valid, video))
    halves = [
        total_loss(
            loss_terms(
                {k: v[s] for k, v in p.items()}, {k: v[s] for k, v in y.items()}, valid[s], video[s]
            )
        )
        for s in (slice(0, 4), slice(4, 8))
    ]
    assert float(whole) == pytest.approx(float(sum(halves) / 2), rel=1e-6)


# ---- the closure hinge (on the labels' lips only) --------------------------------------------


def lips(jaw: float, close: float, b: int = 1, t: int = 2) -> torch.Tensor:
    bs = torch.zeros(b, t, 52)
    bs[..., INDEX["jawOpen"]], bs[..., INDEX["mouthClose"]] = jaw, close
    return bs


def test_closure_term_is_zero_on_the_label_and_not_one_of_the_papers_weights():
    y = batch()
    y["blendshapes"][0, :, INDEX["mouthClose"]] = y["blendshapes"][0, :, INDEX["jawOpen"]]  # sealed
    valid, video = torch.full((4, 2), ALL), torch.ones(4, dtype=torch.bool)
    terms = loss_terms(y, y, valid, video)
    assert float(terms[CLOSURE]) == 0.0
    assert CLOSURE not in LOSS_WEIGHTS and loss_weights(0.0) == LOSS_WEIGHTS
    assert loss_weights(2.0) == {**LOSS_WEIGHTS, CLOSURE: 2.0}


def test_a_closed_label_predicted_open_costs_its_squared_excess_gap():
    m = torch.ones(1, 2)
    y = lips(0.30, 0.30)  # sealed: gap 0
    assert float(closure_term(lips(0.40, 0.30), y, m)) == pytest.approx(0.01, rel=1e-5)
    assert float(closure_term(lips(0.30, 0.35), y, m)) == 0.0  # more closed than the label: free
    assert float(closure_term(lips(0.40, 0.30), y, torch.zeros(1, 2))) == 0.0  # invalid frames
    # an open label (gap 0.3) predicted closed costs the gap it lacks, up to 2 x the threshold
    open_y = lips(0.40, 0.10)
    want = (2 * LIPS_CLOSED_GAP) ** 2
    assert float(closure_term(lips(0.10, 0.10), open_y, m)) == pytest.approx(want, rel=1e-5)
    assert float(closure_term(lips(0.25, 0.10), open_y, m)) == 0.0  # open enough: no MSE there


def test_closure_gradient_closes_the_lips_of_a_closed_label():
    pb = lips(0.40, 0.30).requires_grad_()
    closure_term(pb, lips(0.30, 0.30), torch.ones(1, 2)).backward()
    g = pb.grad[..., [INDEX["jawOpen"], INDEX["mouthClose"]]]
    assert (g[..., 0] > 0).all() and (g[..., 1] < 0).all()  # descent: jaw down, mouthClose up
    assert int((pb.grad != 0).sum()) == 4  # those two controls only
    # and a training step along it reaches the closure that evaluate counts
    step = (pb - 0.6 * pb.grad).detach()
    assert bool(lips_closed(step.numpy()).all())
