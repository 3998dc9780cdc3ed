"""Shards, modality dropout, checkpoints, exact resume, and that training learns."""

from __future__ import annotations

import json
from itertools import pairwise
from pathlib import Path

import numpy as np
import pytest
import torch

from capture.errors import ConfigError
from fitting.arkit import INDEX
from inference.runtime import ModelError
from inference.shards import (
    FIELDS,
    ClipDataset,
    ShardSet,
    ShardWriter,
    make_synthetic_shards,
    split_subjects,
)
from inference.train import (
    TrainConfig,
    Trainer,
    draw_dropout,
    draw_jitter,
    evaluate,
    jitter_crops,
    latest_checkpoint,
    load_model,
    lr_at,
    read_checkpoint,
    train,
)


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return make_synthetic_shards(
        tmp_path_factory.mktemp("synth") / "data", n_subjects=3, n_frames=120, seed=5
    )


def small(data: Path, out: Path, **kw) -> TrainConfig:
    args = dict(
        steps=4,
        batch_size=2,
        log_every=1,
        checkpoint_every=2,
        progress=False,
        audio_drop=0.3,
        video_drop=0.3,
    )
    args.update(kw)
    return TrainConfig(data, out, **args)


# ---- shards ---------------------------------------------------------------------------------


def test_shards_round_trip_every_field(tmp_path):
    rng = np.random.default_rng(0)
    clip = {
        "crop": rng.integers(0, 255, (5, 128, 128), dtype=np.uint8),
        "logmel": rng.normal(-5, 2, (5, 21, 40)).astype(np.float16),
        "blendshapes": rng.random((5, 52)).astype(np.float32),
        "head_pose": rng.normal(size=(5, 6)).astype(np.float32),
        "landmarks": rng.random((5, 68, 2)).astype(np.float32),
        "valid": np.array([7, 7, 1, 7, 7], np.uint8),
        "frame": np.arange(10, 15),
    }
    with ShardWriter(tmp_path / "d", frames_per_shard=4) as w:
        w.append_clip("alice", "alice/t0", **clip, utterance=np.arange(5))
        w.append_clip("bob", "bob/t0", **{k: v[:3] for k, v in clip.items()})
    s = ShardSet(tmp_path / "d")
    assert s.n_frames == 8 and s.n_shards == 2  # the first clip filled shard 0 on its own
    assert s.subjects == ["alice", "bob"]
    for name in ("crop", "logmel", "blendshapes", "head_pose", "landmarks", "valid", "frame"):
        assert np.array_equal(s.gather(name, np.arange(5)), clip[name]), name
        assert s.gather(name, np.arange(5)).dtype == FIELDS[name][0]
    assert s.gather("subject", np.arange(8)).tolist() == [0] * 5 + [1] * 3
    # pairs never cross a clip: 4 in alice's clip, 2 in bob's
    assert s.sample_starts(2).tolist() == [0, 1, 2, 3, 5, 6]
    assert s.sample_starts(2, subjects=["bob"]).tolist() == [5, 6]
    causal = ClipDataset(s, context="causal").batch([0])
    assert causal.logmel.shape == (1, 2, 11, 40)
    assert np.array_equal(causal.logmel[0, 0], clip["logmel"][0, :11].astype(np.float32))


def test_shard_writer_refuses_bad_input(tmp_path):
    with ShardWriter(tmp_path / "d") as w:
        with pytest.raises(ConfigError, match="consecutive"):
            w.append_clip(
                "a", "a/t", crop=np.zeros((2, 128, 128)), logmel=np.zeros((2, 21, 40)),
                blendshapes=np.zeros((2, 52)), head_pose=np.zeros((2, 6)),
                landmarks=np.zeros((2, 68, 2)), valid=np.ones(2), frame=np.array([0, 2]),
            )  # fmt: skip
        with pytest.raises(ConfigError, match="shape"):
            w.append_clip(
                "a", "a/t", crop=np.zeros((2, 64, 64)), logmel=np.zeros((2, 21, 40)),
                blendshapes=np.zeros((2, 52)), head_pose=np.zeros((2, 6)),
                landmarks=np.zeros((2, 68, 2)), valid=np.ones(2), frame=np.array([0, 1]),
            )  # fmt: skip
    with pytest.raises(ConfigError):
        ShardWriter(tmp_path / "d")  # holds an index now
    (tmp_path / "e").mkdir()
    with pytest.raises(ConfigError, match="No shard index"):
        ShardSet(tmp_path / "e")


def test_subject_split_holds_people_out_deterministically():
    names = [f"s{i}" for i in range(10)]
    train_a, held_a = split_subjects(names, 0.2, seed=1)
    train_b, held_b = split_subjects(list(reversed(names)), 0.2, seed=1)
    assert (train_a, held_a) == (train_b, held_b)
    assert (
        len(held_a) == 2
        and not set(train_a) & set(held_a)
        and set(train_a) | set(held_a) == set(names)
    )
    assert split_subjects(["only"], 0.5) == (["only"], [])


def test_synthetic_targets_follow_the_inputs(data):
    s = ShardSet(data)
    rows = np.arange(s.n_frames)
    jaw = s.gather("blendshapes", rows)[:, INDEX["jawOpen"]]
    mel = s.gather("logmel", rows).astype(np.float32)[:, 10, 15:25].mean(axis=1)  # mid bands, now
    crop = s.gather("crop", rows).astype(np.float32)
    mouth_dark = (crop[:, 78:100, 44:84] < 60).mean(axis=(1, 2))
    assert np.corrcoef(jaw, mel)[0, 1] > 0.9
    assert np.corrcoef(jaw, mouth_dark)[0, 1] > 0.8


# ---- modality dropout --------------------------------------------------------------------------


def test_dropout_never_drops_both_and_hits_its_rates():
    ids = np.arange(20_000)
    audio, video = draw_dropout(3, 7, ids, 0.3, 0.2)
    assert not np.any(~audio & ~video)
    assert (~audio).mean() == pytest.approx(0.3, abs=0.015)
    assert (~video).mean() == pytest.approx(0.2, abs=0.015)
    again = draw_dropout(3, 7, ids[::-1], 0.3, 0.2)
    assert np.array_equal(again[0], audio[::-1])  # a function of the sample id, not its position
    assert not np.array_equal(draw_dropout(3, 8, ids, 0.3, 0.2)[0], audio)
    with pytest.raises(ConfigError, match="sum"):
        TrainConfig("d", "o", audio_drop=0.6, video_drop=0.5)


def test_dropped_inputs_are_zero_for_every_frame_of_the_clip(data, tmp_path):
    tr = Trainer(small(data, tmp_path))
    batch = tr.dataset.batch(np.arange(3))
    lm = torch.from_numpy(batch.landmarks)
    crop, mel, _ = tr._inputs(
        batch, np.array([False, True, True]), np.array([True, False, True]), lm, np.arange(3)
    )
    crop, mel = crop.view(3, 2, 128, 128), mel.view(3, 2, 21, 40)
    assert torch.all(mel[0] == 0) and torch.all(crop[1] == 0)
    assert torch.all(crop[0] > 0) and torch.any(mel[1] != 0) and torch.any(crop[2] != 0)
    # normalised audio: zero is the training mean, so the kept windows average near zero
    assert abs(float(mel[1:].mean())) < 1.0


# ---- checkpoints and resume -------------------------------------------------------------------


def test_resume_continues_exactly_like_an_uninterrupted_run(data, tmp_path):
    straight = train(small(data, tmp_path / "a"))
    train(small(data, tmp_path / "b", steps=2))
    resumed = train(small(data, tmp_path / "b", steps=4))
    assert resumed.resumed_from == 2 and resumed.steps == 4
    wa, _ = read_checkpoint(straight.checkpoint)
    wb, _ = read_checkpoint(resumed.checkpoint)
    for k, v in wa["model"].items():
        assert torch.equal(v, wb["model"][k]), k
    assert [h["loss"] for h in straight.history] == [h["loss"] for h in resumed.history]


def test_checkpoint_carries_its_config_and_loads_without_pickle(data, tmp_path):
    r = train(small(data, tmp_path, steps=2, context="causal"))
    assert latest_checkpoint(tmp_path) == r.checkpoint
    meta = json.loads(r.checkpoint.with_suffix(".json").read_text())
    assert meta["train_config"]["context"] == "causal" and meta["step"] == 2
    assert meta["device"] == "cpu" and meta["made_by"]["host"] and meta["amp"] == "off"
    assert len(meta["norm_stats"]["mean"]) == 40
    torch.load(r.checkpoint, weights_only=True)  # plain tensors and containers only
    net, _, _ = load_model(r.checkpoint)
    assert net.cfg.context == "causal" and net.audio is not None
    # a resume with another config is refused, not silently mixed
    with pytest.raises(ConfigError, match="another config"):
        train(small(data, tmp_path, steps=3, context="noncausal"))
    r.checkpoint.write_bytes(b"not a checkpoint")
    with pytest.raises(ModelError):
        load_model(r.checkpoint)


def test_loss_plot_is_a_png_with_a_curve(data, tmp_path):
    import cv2

    r = train(small(data, tmp_path, steps=3))
    img = cv2.imread(str(r.plot))
    assert img.shape == (480, 800, 3)
    blue = (img[:, :, 0] > 150) & (img[:, :, 2] < 100)
    assert blue.sum() > 100  # the curve was drawn


# ---- learning -----------------------------------------------------------------------------------


@pytest.mark.sim  # about 100 optimiser steps: 30 s on two free cores, more on a busy machine
def test_training_learns_jaw_open_from_audio_alone_on_a_held_out_subject(tmp_path):
    data = make_synthetic_shards(tmp_path / "data", n_subjects=3, n_frames=180, seed=1)
    cfg = TrainConfig(
        data, tmp_path / "out", audio_drop=0.1, video_drop=0.5, steps=100, batch_size=2, lr=3e-4,
        log_every=10, checkpoint_every=1000, progress=False, held_out_subjects=("synth-02",),
    )  # fmt: skip
    r = train(cfg)
    # The heads start at the target means (init_output_biases), so the training loss starts
    # low and is noisy at batch 2: what has to improve is the held-out jaw from audio alone.
    assert all(np.isfinite(h["loss"]) for h in r.history)
    net, norm, _ = load_model(r.checkpoint)
    test = ClipDataset(ShardSet(data), subjects=["synth-02"])
    jaw = test.batch(np.arange(len(test))).blendshapes[:, 0, INDEX["jawOpen"]]
    baseline = float(np.abs(jaw - jaw.mean()).mean())  # predicting the mean
    audio_only = evaluate(net, norm, test, video=False)["per_blendshape_mae"][INDEX["jawOpen"]]
    assert audio_only < 0.75 * baseline


# ---- framing jitter and the starting point ---------------------------------------------------


def test_jitter_moves_the_landmarks_with_the_pixels():
    """A bright dot drawn at each landmark must still sit under its landmark after the jitter."""
    rng = np.random.default_rng(4)
    b, t = 6, 2
    lm = rng.uniform(0.25, 0.75, (b, t, 68, 2)).astype(np.float32)
    crop = torch.zeros(b, t, 128, 128)
    for i in range(b):
        for j in range(t):
            x, y = (lm[i, j, 0] * 128).astype(int)
            crop[i, j, y - 2 : y + 3, x - 2 : x + 3] = 1.0  # dot around landmark 0
    shifts, factors = draw_jitter(0, 1, np.arange(b), 0.1, 0.1)
    assert np.abs(shifts).max() <= 0.1 and np.abs(factors - 1).max() <= 0.1
    assert np.abs(shifts).max() > 0.03  # it does move
    out, lm2 = jitter_crops(crop, torch.from_numpy(lm), shifts, factors)
    for i in range(b):
        for j in range(t):
            img = out[i, j].numpy()
            yy, xx = np.mgrid[:128, :128]
            centre = np.array([(img * xx).sum(), (img * yy).sum()]) / img.sum()
            expect = lm2[i, j, 0].numpy() * 128 - 0.5  # pixel centres are at k + 0.5
            assert np.abs(centre - expect).max() < 1.0, (i, j, centre, expect)
    # No jitter is the identity.
    same, lm3 = jitter_crops(crop, torch.from_numpy(lm), np.zeros((b, 2)), np.ones(b))
    assert torch.allclose(same, crop, atol=1e-5) and torch.allclose(lm3, torch.from_numpy(lm))


def test_training_starts_at_the_target_means(data, tmp_path):
    """Before any step, the heads output the training set's mean weights and landmarks."""
    tr = Trainer(small(data, tmp_path, jitter_shift=0.0, jitter_scale=0.0))
    batch = tr.dataset.batch(np.arange(min(64, len(tr.dataset))))
    ids = np.arange(batch.crop.shape[0])
    present = np.ones(ids.size, bool)
    crop, mel, _ = tr._inputs(batch, present, present, torch.from_numpy(batch.landmarks), ids)
    torch.nn.init.zeros_(tr.net.speech_head.weight)
    torch.nn.init.zeros_(tr.net.other_head.weight)
    torch.nn.init.zeros_(tr.net.landmark_head.weight)
    with torch.no_grad():
        out = tr.net(crop, mel)
    from inference.train import target_means

    bs_mean, lm_mean = target_means(tr.dataset)
    assert np.allclose(out["blendshapes"][0].numpy(), np.clip(bs_mean, 0.005, 0.995), atol=1e-4)
    assert np.allclose(out["landmarks"][0].numpy(), lm_mean, atol=1e-5)
    # The crop is standardised inside the network with the training statistics.
    assert 0.0 < float(tr.net.crop_mean) < 1.0 and float(tr.net.crop_std) >= 0.05


def test_a_checkpoint_trained_without_jitter_resumes_only_without_it(data, tmp_path):
    train(small(data, tmp_path, steps=2, jitter_shift=0.0, jitter_scale=0.0))
    with pytest.raises(ConfigError, match="jitter"):
        Trainer(small(data, tmp_path, steps=4))


# ---- learning-rate schedule and clipping -------------------------------------------------------


def test_lr_schedule_warms_up_then_decays_along_a_cosine(data, tmp_path):
    cfg = small(data, tmp_path, steps=110, lr=1e-3, lr_schedule="cosine", warmup_steps=10)
    lrs = [lr_at(cfg, k) for k in range(110)]
    assert lrs[0] == pytest.approx(1e-4) and lrs[9] == pytest.approx(1e-3)
    assert all(a < b for a, b in pairwise(lrs[:10]))  # warm-up rises
    assert lrs[10] == pytest.approx(1e-3) and lrs[60] == pytest.approx(5e-4)  # half-way
    assert all(a >= b for a, b in pairwise(lrs[10:])) and 0 < lrs[-1] < 1e-6
    flat = small(data, tmp_path, steps=110, lr=1e-3)
    assert {lr_at(flat, k) for k in range(110)} == {1e-3}
    for bad in ({"lr_schedule": "step"}, {"warmup_steps": 4}, {"grad_clip": -1.0}):
        with pytest.raises(ConfigError):
            small(data, tmp_path, **bad)


def test_scheduled_clipped_run_resumes_exactly_and_uses_its_rate(data, tmp_path):
    kw = dict(lr=1e-3, lr_schedule="cosine", warmup_steps=1, grad_clip=1e-3)
    straight = train(small(data, tmp_path / "a", **kw))
    train(small(data, tmp_path / "b", steps=2, **kw))
    with pytest.raises(ConfigError, match="another config"):  # the schedule is part of a run
        train(small(data, tmp_path / "b", steps=4, **{**kw, "grad_clip": 1.0}))
    resumed = train(small(data, tmp_path / "b", steps=4, **kw))
    wa, _ = read_checkpoint(straight.checkpoint)
    wb, _ = read_checkpoint(resumed.checkpoint)
    for k, v in wa["model"].items():
        assert torch.equal(v, wb["model"][k]), k
    # the optimiser ran at the schedule's rate of its last step
    tr = Trainer(small(data, tmp_path / "a", steps=4, **kw))
    assert tr.optimizer.param_groups[0]["lr"] == pytest.approx(lr_at(tr.cfg, 3))
    unclipped = train(small(data, tmp_path / "c", **{**kw, "grad_clip": 0.0}))
    wc, _ = read_checkpoint(unclipped.checkpoint)
    assert any(not torch.equal(v, wc["model"][k]) for k, v in wa["model"].items())


# ---- the closure hinge --------------------------------------------------------------------------


def test_closure_weight_adds_the_hinge_to_the_loss_it_trains(data, tmp_path):
    loaded = Trainer(small(data, tmp_path / "x")).batches[0]
    bs = loaded[2].blendshapes  # label every frame sealed (the synthetic lips never close)
    bs[..., INDEX["mouthClose"]] = bs[..., INDEX["jawOpen"]]
    plain = Trainer(small(data, tmp_path / "a", steps=2)).train_step(loaded)
    hinged_tr = Trainer(small(data, tmp_path / "b", steps=2, closure_weight=5.0))
    hinged = hinged_tr.train_step(loaded)
    assert plain["closure"] > 1e-4 and hinged["closure"] == pytest.approx(plain["closure"])
    assert hinged["loss"] == pytest.approx(plain["loss"] + 5.0 * plain["closure"], rel=1e-5)
    hinged_tr.train_step()
    meta = json.loads(hinged_tr.save().with_suffix(".json").read_text())
    assert meta["loss_weights"]["closure"] == 5.0


def test_closure_weight_is_part_of_the_resume_identity(data, tmp_path):
    train(small(data, tmp_path, steps=2, closure_weight=5.0))
    with pytest.raises(ConfigError, match="closure_weight"):
        Trainer(small(data, tmp_path, steps=4, closure_weight=1.0))
    assert Trainer(small(data, tmp_path, steps=4, closure_weight=5.0)).resumed_from == 2
    with pytest.raises(ConfigError, match="closure_weight"):
        small(data, tmp_path, closure_weight=-1.0)


def test_a_checkpoint_from_before_the_closure_weight_resumes_at_zero(data, tmp_path):
    r = train(small(data, tmp_path, steps=2))
    side = r.checkpoint.with_suffix(".json")
    meta = json.loads(side.read_text())
    del meta["train_config"]["closure_weight"]
    side.write_text(json.dumps(meta))
    assert Trainer(small(data, tmp_path, steps=4)).resumed_from == 2
    with pytest.raises(ConfigError, match="closure_weight"):
        Trainer(small(data, tmp_path, steps=4, closure_weight=1.0))
