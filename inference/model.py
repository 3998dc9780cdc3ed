"""The paper's audiovisual network (Abdelaziz et al., ICMI 2020, section 4, Tables 1 and 2).

Video branch (Table 1): a 128x128 grey crop through six 3x3 stride-2 convolutions without
padding, 128 -> 63 -> 31 -> 15 -> 7 -> 3 -> 1, with 64, 128, 128, 256, 256, 256 filters; the
1x1x256 output is the video embedding.

Audio branch (Table 2), non-causal: 21x40 (time x mel) -> 3x3 stride 2 -> 10x19x32 -> three
3x3 stride-1 convolutions -> 8x17x64 -> 6x15x64 -> 4x13x64 -> dense 256. The causal variant
(11 frames: 10 past and the current one) uses stride 1 in time and 2 in frequency in its first
convolution, so 11x40 -> 9x19x32 -> 7x17x64 -> 5x15x64 -> 3x13x64 -> dense 256: every later
layer keeps the same kernel and the frequency axis matches the non-causal branch; only the
dense layer's input (3*13*64 instead of 4*13*64) differs.

Heads: the 31 speech-related controls (``fitting.arkit.SPEECH_INDICES``) come from one affine
layer on ``[video 256, audio 256]``; the 21 others, the head pose (rx ry rz in rad, tx ty tz in
mm) and 68 2-D landmarks (normalised crop coordinates, x right, y down, [0, 1] inside the crop)
from the video embedding alone. The ``video_only`` baseline drops the audio branch and predicts
everything from the video embedding.

Choices the tables leave open, stated: ReLU after every convolution and after the audio dense
layer; no batch normalisation (the tables list none, and batch statistics would mix the zeroed
inputs of modality dropout with real ones); blendshapes through a sigmoid so they are in
(0, 1) with a gradient everywhere (a clamp would stop gradients at the bounds); pose and
landmark heads linear, the pose head scaled by the training set's pose mean and std (buffers).

Two more choices, both about starting well rather than about the architecture:

* The crop is standardised inside the network, ``(crop - crop_mean) / crop_std`` with the
  training set's grey level statistics (buffers, so the ONNX graph has them and callers keep
  feeding [0, 1]). A raw [0, 1] crop has a mean near 0.4: every first-layer filter then sees
  a large common offset, which slows the video branch down at the paper's learning rate.
  The black crop of modality dropout maps to ``-crop_mean / crop_std``, the same in training
  and at run time.
* :meth:`AVNet.init_output_biases` starts the blendshape heads at the logit of the training
  set's mean weights and the landmark head at the mean landmarks, so the first steps learn
  the variation instead of spending hundreds of Adam steps (each moves a bias by about the
  learning rate) walking the sigmoid from 0.5 to the mostly small weights of speech.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import nn

from fitting.arkit import N_BLENDSHAPES, OTHER_INDICES, SPEECH_INDICES
from inference.features import N_MELS, context_frames

CROP_PX = 128
N_LANDMARKS = 68
POSE_DIMS = 6
EMBED_DIMS = 256
VIDEO_FILTERS = (64, 128, 128, 256, 256, 256)
AUDIO_FILTERS = (32, 64, 64, 64)
OUTPUT_NAMES = ("blendshapes", "head_pose", "landmarks")


@dataclass(frozen=True)
class NetConfig:
    """Which variant of the network: audio context and the video-only baseline.

    Raises:
        ValueError: for an unknown context.
    """

    context: str = "noncausal"
    video_only: bool = False

    def __post_init__(self) -> None:
        context_frames(self.context)

    @property
    def audio_frames(self) -> int:
        return context_frames(self.context)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _conv_out(n: int, k: int = 3, s: int = 1) -> int:
    return (n - k) // s + 1


class VideoBranch(nn.Module):
    """Table 1: (B, 1, 128, 128) in [0, 1] -> (B, 256)."""

    def __init__(self) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 1
        for c_out in VIDEO_FILTERS:
            layers += [nn.Conv2d(c_in, c_out, 3, stride=2), nn.ReLU(inplace=True)]
            c_in = c_out
        self.convs = nn.Sequential(*layers)

    def forward(self, crop: torch.Tensor) -> torch.Tensor:
        return self.convs(crop).flatten(1)


class AudioBranch(nn.Module):
    """Table 2: (B, 1, T, 40) normalised log-mel, T = 21 or 11 -> (B, 256)."""

    def __init__(self, context: str) -> None:
        super().__init__()
        t = context_frames(context)
        first_stride = (2, 2) if context == "noncausal" else (1, 2)
        layers: list[nn.Module] = []
        c_in = 1
        for i, c_out in enumerate(AUDIO_FILTERS):
            layers += [
                nn.Conv2d(c_in, c_out, 3, stride=first_stride if i == 0 else 1),
                nn.ReLU(inplace=True),
            ]
            c_in = c_out
        self.convs = nn.Sequential(*layers)
        t_out, f_out = _conv_out(t, 3, first_stride[0]), _conv_out(N_MELS, 3, 2)
        for _ in AUDIO_FILTERS[1:]:
            t_out, f_out = _conv_out(t_out), _conv_out(f_out)
        self.out_shape = (AUDIO_FILTERS[-1], t_out, f_out)
        self.dense = nn.Linear(AUDIO_FILTERS[-1] * t_out * f_out, EMBED_DIMS)
        self.relu = nn.ReLU(inplace=True)

    def forward(self, logmel: torch.Tensor) -> torch.Tensor:
        return self.relu(self.dense(self.convs(logmel).flatten(1)))


class AVNet(nn.Module):
    """The whole network. ``forward(crop, logmel)`` returns the three outputs as a dict.

    Inputs: ``crop`` (B, 1, 128, 128) float in [0, 1]; ``logmel`` (B, 1, T, 40) normalised
    (``NormStats.apply``), T from the config. Outputs: ``blendshapes`` (B, 52) in ARKit
    order, ``head_pose`` (B, 6), ``landmarks`` (B, 68, 2).
    """

    arkit_order: torch.Tensor
    pose_mean: torch.Tensor
    pose_std: torch.Tensor

    def __init__(self, cfg: NetConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg or NetConfig()
        self.video = VideoBranch()
        self.audio = None if self.cfg.video_only else AudioBranch(self.cfg.context)
        speech_in = EMBED_DIMS if self.cfg.video_only else 2 * EMBED_DIMS
        self.speech_head = nn.Linear(speech_in, len(SPEECH_INDICES))
        self.other_head = nn.Linear(EMBED_DIMS, len(OTHER_INDICES))
        self.pose_head = nn.Linear(EMBED_DIMS, POSE_DIMS)
        self.landmark_head = nn.Linear(EMBED_DIMS, N_LANDMARKS * 2)
        # cat([speech, other]) -> ARKit order: a gather by the inverse permutation.
        order = list(SPEECH_INDICES) + list(OTHER_INDICES)
        inverse = [order.index(i) for i in range(N_BLENDSHAPES)]
        self.register_buffer(
            "arkit_order", torch.tensor(inverse, dtype=torch.long), persistent=False
        )
        # Head pose comes out as mean + std * head output: translations are hundreds of mm,
        # which a linear head would take Adam at lr 1e-4 millions of steps to reach. The
        # training set's statistics are stored in the state dict (and so in the ONNX graph).
        self.register_buffer("pose_mean", torch.zeros(POSE_DIMS))
        self.register_buffer("pose_std", torch.ones(POSE_DIMS))
        self.register_buffer("crop_mean", torch.zeros(()))
        self.register_buffer("crop_std", torch.ones(()))

    def set_crop_stats(self, mean: float, std: float) -> None:
        """Set the crop standardisation from the training crops' grey level (in [0, 1]).

        Raises:
            ValueError: for a mean outside [0, 1] or a std that is not positive.
        """
        if not (0.0 <= mean <= 1.0 and std > 0.0):
            raise ValueError(f"crop stats need a mean in [0, 1] and a std > 0, got {mean}, {std}")
        self.crop_mean.fill_(float(mean))
        self.crop_std.fill_(float(std))

    def init_output_biases(self, blendshape_mean: Any, landmark_mean: Any) -> None:
        """Start the heads at the training targets' means (52 weights in ARKit order, 68x2).

        The weights are clipped to [0.005, 0.995] before the logit, so a shape that never
        fires starts near 0 with a gradient left.

        Raises:
            ValueError: for wrong shapes.
        """
        bs = torch.as_tensor(blendshape_mean, dtype=torch.float32).reshape(-1)
        lm = torch.as_tensor(landmark_mean, dtype=torch.float32).reshape(-1)
        if bs.numel() != N_BLENDSHAPES or lm.numel() != N_LANDMARKS * 2:
            raise ValueError(f"need {N_BLENDSHAPES} blendshape and {N_LANDMARKS}x2 landmark means")
        logit = torch.logit(bs.clamp(0.005, 0.995))
        with torch.no_grad():
            self.speech_head.bias.copy_(logit[list(SPEECH_INDICES)])
            self.other_head.bias.copy_(logit[list(OTHER_INDICES)])
            self.landmark_head.bias.copy_(lm)

    def set_pose_stats(self, mean: Any, std: Any) -> None:
        """Set the head-pose output scaling from the training targets (6 means, 6 stds > 0).

        Raises:
            ValueError: for a wrong length or a std that is not positive.
        """
        m = torch.as_tensor(mean, dtype=torch.float32).reshape(-1)
        s = torch.as_tensor(std, dtype=torch.float32).reshape(-1)
        if m.numel() != POSE_DIMS or s.numel() != POSE_DIMS or not bool((s > 0).all()):
            raise ValueError(f"pose stats need {POSE_DIMS} means and {POSE_DIMS} positive stds")
        self.pose_mean.copy_(m)
        self.pose_std.copy_(s)

    def forward(self, crop: torch.Tensor, logmel: torch.Tensor) -> dict[str, torch.Tensor]:
        v = self.video((crop - self.crop_mean) / self.crop_std)
        if self.audio is None:
            speech_in = v
        else:
            speech_in = torch.cat([v, self.audio(logmel)], dim=1)
        logits = torch.cat([self.speech_head(speech_in), self.other_head(v)], dim=1)
        return {
            "blendshapes": torch.sigmoid(logits.index_select(1, self.arkit_order)),
            "head_pose": self.pose_head(v) * self.pose_std + self.pose_mean,
            "landmarks": self.landmark_head(v).view(-1, N_LANDMARKS, 2),
        }


# Buffers added after the first checkpoints were written; their defaults are the identity.
_LATER_BUFFERS = frozenset({"crop_mean", "crop_std"})


def load_weights(net: AVNet, state: dict[str, Any]) -> None:
    """``net.load_state_dict(state)``, accepting a state from before the crop statistics.

    Raises:
        RuntimeError: for any other missing or unexpected key, or a shape that does not fit.
    """
    missing = set(net.state_dict()) - set(state)
    if missing and missing <= _LATER_BUFFERS:
        net.load_state_dict(state, strict=False)
        unexpected = set(state) - set(net.state_dict())
        if unexpected:
            raise RuntimeError(f"unexpected keys in state dict: {sorted(unexpected)}")
        return
    net.load_state_dict(state)


@dataclass(frozen=True)
class LayerInfo:
    """One layer of the network as counted: its name, output shape (C, H, W) or (N,), cost."""

    name: str
    out_shape: tuple[int, ...]
    params: int
    macs: int


def layer_table(net: AVNet) -> list[LayerInfo]:
    """Every conv/dense layer with its output shape and MACs per frame, from layer shapes.

    Shapes come from running one zero frame through the network with hooks, MACs from the
    analytic count (``out_h * out_w * k_h * k_w * c_in * c_out`` for a convolution,
    ``in * out`` for a dense layer); biases are counted as parameters, not MACs.
    """
    rows: list[LayerInfo] = []
    hooks = []

    def hook(name: str):
        def fn(mod: nn.Module, inp: Any, out: torch.Tensor) -> None:
            shape = tuple(out.shape[1:])
            params = sum(p.numel() for p in mod.parameters())
            if isinstance(mod, nn.Conv2d):
                kh, kw = mod.kernel_size
                macs = shape[1] * shape[2] * kh * kw * mod.in_channels * mod.out_channels
            else:
                assert isinstance(mod, nn.Linear)
                macs = mod.in_features * mod.out_features
            rows.append(LayerInfo(name, shape, params, macs))

        return fn

    for name, mod in net.named_modules():
        if isinstance(mod, nn.Conv2d | nn.Linear):
            hooks.append(mod.register_forward_hook(hook(name)))
    try:
        with torch.no_grad():
            net(
                torch.zeros(1, 1, CROP_PX, CROP_PX),
                torch.zeros(1, 1, net.cfg.audio_frames, N_MELS),
            )
    finally:
        for h in hooks:
            h.remove()
    return rows


def count_params(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())


def count_macs(net: AVNet) -> dict[str, int]:
    """MACs per frame by part: ``video``, ``audio``, ``heads`` and ``total``."""
    out = {"video": 0, "audio": 0, "heads": 0}
    for row in layer_table(net):
        part = row.name.split(".")[0]
        out[part if part in ("video", "audio") else "heads"] += row.macs
    out["total"] = sum(out.values())
    return out
