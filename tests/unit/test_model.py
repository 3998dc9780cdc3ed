"""The network against the paper's Tables 1 and 2, its counts, and which inputs drive what."""

from __future__ import annotations

import pytest
import torch

from fitting.arkit import OTHER_INDICES, SPEECH_INDICES
from inference.model import AVNet, NetConfig, count_macs, count_params, layer_table

VIDEO_TABLE_1 = [(64, 63, 63), (128, 31, 31), (128, 15, 15), (256, 7, 7), (256, 3, 3), (256, 1, 1)]
AUDIO_TABLE_2 = {
    # (channels, time, mel) after each layer, then the dense 256
    "noncausal": [(32, 10, 19), (64, 8, 17), (64, 6, 15), (64, 4, 13), (256,)],
    "causal": [(32, 9, 19), (64, 7, 17), (64, 5, 15), (64, 3, 13), (256,)],
}
HEADS = [(31,), (21,), (6,), (136,)]


@pytest.mark.parametrize("context", ["noncausal", "causal"])
def test_every_layer_shape_matches_tables_1_and_2(context):
    rows = layer_table(AVNet(NetConfig(context)))
    assert [r.out_shape for r in rows] == VIDEO_TABLE_1 + AUDIO_TABLE_2[context] + HEADS
    assert [r.name.split(".")[0] for r in rows] == ["video"] * 6 + ["audio"] * 5 + [
        "speech_head",
        "other_head",
        "pose_head",
        "landmark_head",
    ]


def test_parameters_and_macs_match_the_architecture_notes():
    net = AVNet()
    params = count_params(net)
    macs = count_macs(net)
    print(
        f"\nparams {params:,}  MACs/frame {macs['total']:,}  video share {macs['video'] / macs['total']:.1%}"
    )
    assert 2.65e6 < params < 2.75e6  # "2.7 M"
    assert 133e6 < macs["total"] < 137e6  # "135 M MACs per frame"
    assert 0.93 < macs["video"] / macs["total"] < 0.95  # "video branch 94%"
    # analytic check of one layer: 31*31 outputs x 3*3*64 inputs x 128 filters
    assert layer_table(net)[1].macs == 31 * 31 * 9 * 64 * 128


def test_speech_controls_hear_the_audio_the_others_do_not():
    torch.manual_seed(0)
    net = AVNet().eval()
    crop = torch.rand(2, 1, 128, 128)
    a, b = torch.randn(2, 1, 21, 40), torch.randn(2, 1, 21, 40)
    with torch.no_grad():
        out_a, out_b = net(crop, a), net(crop, b)
    speech_change = (out_a["blendshapes"] - out_b["blendshapes"])[:, list(SPEECH_INDICES)].abs()
    other_change = (out_a["blendshapes"] - out_b["blendshapes"])[:, list(OTHER_INDICES)].abs()
    assert speech_change.max() > 1e-4
    assert other_change.max() == 0
    for k in ("head_pose", "landmarks"):
        assert torch.equal(out_a[k], out_b[k])


def test_outputs_have_their_shapes_and_blendshapes_stay_in_unit_range():
    net = AVNet(NetConfig("causal")).eval()
    with torch.no_grad():
        out = net(torch.rand(3, 1, 128, 128) * 50, torch.randn(3, 1, 11, 40) * 50)
    assert out["blendshapes"].shape == (3, 52) and out["head_pose"].shape == (3, 6)
    assert out["landmarks"].shape == (3, 68, 2)
    assert float(out["blendshapes"].min()) >= 0 and float(out["blendshapes"].max()) <= 1


def test_video_only_baseline_has_no_audio_branch():
    net = AVNet(NetConfig(video_only=True)).eval()
    assert net.audio is None
    assert count_params(net) < count_params(AVNet()) - 900_000  # the audio branch's weights
    crop = torch.rand(1, 1, 128, 128)
    with torch.no_grad():
        a, b = net(crop, torch.randn(1, 1, 21, 40)), net(crop, torch.randn(1, 1, 21, 40))
    assert torch.equal(a["blendshapes"], b["blendshapes"])


def test_pose_stats_scale_the_pose_head_and_live_in_the_state_dict():
    net = AVNet().eval()
    crop, mel = torch.rand(1, 1, 128, 128), torch.zeros(1, 1, 21, 40)
    with torch.no_grad():
        raw = net(crop, mel)["head_pose"]
        net.set_pose_stats([0, 0, 0, 0, 0, 600.0], [1, 1, 1, 10, 10, 20.0])
        scaled = net(crop, mel)["head_pose"]
    assert torch.allclose(scaled[0, 5], raw[0, 5] * 20 + 600)
    assert "pose_mean" in net.state_dict() and "pose_std" in net.state_dict()
    with pytest.raises(ValueError):
        net.set_pose_stats([0] * 6, [0] * 6)
