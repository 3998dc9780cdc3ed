"""Training: modality dropout, the loop, checkpoints that resume exactly, and DDP.

One step takes ``batch_size`` clips of ``clip_len`` consecutive frames per process, draws the
modality dropout for each clip, runs the network on every frame and minimises
``losses.total_loss`` with Adam (lr 1e-4, batch 32 in the paper), plus the closure hinge
(``losses.closure_term``) at ``closure_weight`` when that is above 0 (off by default).

Modality dropout (per clip, the paper builds batches that mix audio-only, video-only and
audiovisual samples): one uniform number ``u`` per clip decides; ``u < audio_drop`` drops the
audio, ``audio_drop <= u < audio_drop + video_drop`` drops the video, else both stay. So the
two are never dropped together and each happens with exactly its probability (the config
requires ``audio_drop + video_drop <= 1``). All frames of a clip share the decision. Dropped
audio is a zero normalised log-mel (the training mean), dropped video a zero (black) crop; with
the video gone only the 31 speech blendshapes are trained (``losses`` masks the rest).

Determinism. Everything random is a function of ``(seed, step, sample id)`` or
``(seed, epoch)``: the initial weights (``torch.manual_seed(seed)``), the sample order
(``DistributedSampler(seed=seed)``, ``set_epoch``) and the dropout draw (a counter-based draw
per sample id). So a run resumed from a checkpoint (weights + Adam state + step) continues
exactly as the uninterrupted one, and a DDP run with ``W`` ranks of batch ``B`` sees the same
samples, with the same dropout, as one process with batch ``W * B``.

DDP: start with ``TORCH_DISABLE_SHARE_RDZV_TCP_STORE=1 torchrun --nnodes N --nproc-per-node G --rdzv-backend c10d --rdzv-endpoint
HOST:PORT --max-restarts R -m avrig train ...`` (or ``-m inference.train``, or any launcher that
sets ``RANK``, ``LOCAL_RANK``, ``WORLD_SIZE``, ``MASTER_ADDR``, ``MASTER_PORT``); ``train``
joins the process group: NCCL when the run is on CUDA, gloo on the CPU. ``batch_size`` is per
process. Rank 0 writes checkpoints and the plot into ``out_dir``, which all ranks must see (a
shared folder), so that after a lost node torchrun's restart resumes every rank from the same
checkpoint (docs/cluster.md).

Devices. ``device="auto"`` puts a process on ``cuda:LOCAL_RANK`` when CUDA is there, else on
the CPU. On CUDA the forward pass and the losses run under bf16 autocast (``amp="auto"``);
the CPU path stays fp32, bit for bit what it was.

Data. The batches of the steps to come are read by a ``DataLoader`` (``loader_workers``
processes, ``prefetch`` batches each) from the tar shards by offset. A step's samples depend
only on ``(seed, epoch, rank, world size)`` and the step number, never on the workers, so the
loader changes the speed, not the result, and a resume at step ``k`` starts the loader at
``k``: exact mid-epoch resume on any number of nodes and workers.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from capture.errors import ConfigError
from fitting.cluster import made_by
from inference.features import NormStats
from inference.losses import (
    CLOSURE,
    LOSS_WEIGHTS,
    VALID_BLENDSHAPES,
    VALID_HEAD_POSE,
    VALID_LANDMARKS,
    loss_terms,
    loss_weights,
    total_loss,
)
from inference.model import AVNet, NetConfig, load_weights
from inference.runtime import ModelError
from inference.shards import ClipBatch, ClipDataset, ShardSet

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "avrig.checkpoint"
CHECKPOINT_VERSION = 1
# Config fields that must agree between a checkpoint and the run resuming from it.
_RESUME_KEYS = (
    "audio_drop",
    "video_drop",
    "context",
    "batch_size",
    "lr",
    "seed",
    "video_only",
    "clip_len",
    "held_out_subjects",
    "jitter_shift",
    "jitter_scale",
    "lr_schedule",
    "warmup_steps",
    "grad_clip",
    "closure_weight",
)
# A checkpoint written before a key existed was trained with this value of it.
_RESUME_DEFAULTS: dict[str, Any] = {
    "jitter_shift": 0.0,
    "jitter_scale": 0.0,
    "lr_schedule": "constant",
    "warmup_steps": 0,
    "grad_clip": 0.0,
    "closure_weight": 0.0,
}
LR_SCHEDULES = ("constant", "cosine")
DEVICES = ("auto", "cpu", "cuda")
AMP_MODES = ("auto", "bf16", "off")


@dataclass(frozen=True)
class TrainConfig:
    """One training run.

    Attributes:
        data_dir: shard directory (``shards.ShardSet``).
        out_dir: where checkpoints (``checkpoints/``), ``losses.png`` and ``final.*`` go.
        audio_drop, video_drop: modality dropout probabilities per clip (sum <= 1).
        context: "noncausal" (21 audio frames) or "causal" (11).
        steps: total optimiser steps (a resumed run continues up to this many).
        batch_size: clips per step per process.
        lr: Adam's peak learning rate.
        lr_schedule: "constant" (``lr`` throughout) or "cosine" (``lr`` decayed to 0 at
            ``steps`` along half a cosine, after the warm-up); see :func:`lr_at`.
        warmup_steps: steps of linear warm-up from ``lr / warmup_steps`` to ``lr`` (0: none).
        grad_clip: the gradients' global L2 norm is clipped to this before each step (0: off).
        closure_weight: weight of the closure hinge (``losses.closure_term``: lips no more
            open than the label's where the label's are closed, no more closed where they are
            open); 0, the paper's loss, by default.
        seed: initial weights, sample order and dropout draws.
        video_only: the paper's baseline, no audio branch.
        num_threads: torch intra-op threads.
        log_every, checkpoint_every: in steps.
        clip_len: consecutive frames per sample (2 for the temporal loss).
        held_out_subjects: subjects kept out of training (see ``shards.split_subjects``).
        jitter_shift, jitter_scale: framing augmentation per clip (``jitter_crops``): the
            crop's centre moves by up to ``jitter_shift`` of its side, its side by a factor in
            ``[1 - jitter_scale, 1 + jitter_scale]``, as ``face_track.jitter_box`` draws a
            box; 0 and 0 train on the tracker's framing as stored.
        channels_last: run the convolutions in NHWC memory layout (faster with oneDNN).
        fused_adam: Adam's fused kernel.
        progress: show a tqdm bar (rank 0).
        device: "auto" (``cuda:LOCAL_RANK`` when CUDA is there, else the CPU), "cpu" or
            "cuda".
        amp: "auto" (bf16 autocast on CUDA, none on the CPU), "bf16" or "off".
        loader_workers: DataLoader processes reading batches ahead (0: in this process).
        prefetch: batches each loader worker reads ahead.

    Raises:
        ConfigError: for values out of range.
    """

    data_dir: Path
    out_dir: Path
    audio_drop: float = 0.0
    video_drop: float = 0.0
    context: str = "noncausal"
    steps: int = 1000
    batch_size: int = 32
    lr: float = 1e-4
    lr_schedule: str = "constant"
    warmup_steps: int = 0
    grad_clip: float = 0.0
    closure_weight: float = 0.0
    seed: int = 0
    video_only: bool = False
    num_threads: int = 2
    log_every: int = 10
    checkpoint_every: int = 500
    clip_len: int = 2
    held_out_subjects: tuple[str, ...] = ()
    jitter_shift: float = 0.05
    jitter_scale: float = 0.05
    channels_last: bool = True
    fused_adam: bool = True
    progress: bool = True
    device: str = "auto"
    amp: str = "auto"
    loader_workers: int = 0
    prefetch: int = 2

    def __post_init__(self) -> None:
        object.__setattr__(self, "data_dir", Path(self.data_dir))
        object.__setattr__(self, "out_dir", Path(self.out_dir))
        object.__setattr__(self, "held_out_subjects", tuple(self.held_out_subjects))
        for name in ("audio_drop", "video_drop"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ConfigError(f"{name} must be in [0, 1], got {p}")
        if self.audio_drop + self.video_drop > 1.0 + 1e-12:
            raise ConfigError(
                f"audio_drop + video_drop = {self.audio_drop + self.video_drop} > 1.",
                hint="The two are never dropped together, so their probabilities must sum to <= 1.",
            )
        if self.video_only and (self.video_drop > 0 or self.audio_drop > 0):
            raise ConfigError("the video_only baseline has no audio branch: set both drops to 0")
        if self.context not in ("causal", "noncausal"):
            raise ConfigError(f"context must be 'causal' or 'noncausal', got {self.context!r}")
        for name in ("steps", "batch_size", "num_threads", "log_every", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.clip_len < 2:
            raise ConfigError("clip_len must be >= 2 (the temporal loss needs pairs)")
        if not self.lr > 0:
            raise ConfigError(f"lr must be > 0, got {self.lr}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ConfigError(
                f"lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}"
            )
        if not 0 <= self.warmup_steps < self.steps:
            raise ConfigError(
                f"warmup_steps must be in [0, steps), got {self.warmup_steps} of {self.steps}",
                hint="Warm up over a small part of the run (e.g. 5 %) or use 0.",
            )
        if not self.grad_clip >= 0.0:
            raise ConfigError(f"grad_clip must be >= 0 (0: off), got {self.grad_clip}")
        if not 0.0 <= self.closure_weight <= 1e3:
            raise ConfigError(
                f"closure_weight must be in [0, 1000] (0: off), got {self.closure_weight}",
                hint="e.g. 1.0: per frame, the lip gap then weighs as much as the 52 blendshapes.",
            )
        if self.device not in DEVICES:
            raise ConfigError(f"device must be one of {DEVICES}, got {self.device!r}")
        if self.amp not in AMP_MODES:
            raise ConfigError(f"amp must be one of {AMP_MODES}, got {self.amp!r}")
        if self.loader_workers < 0 or self.prefetch < 1:
            raise ConfigError(
                f"loader_workers must be >= 0 and prefetch >= 1, got {self.loader_workers}, "
                f"{self.prefetch}"
            )
        if not (0.0 <= self.jitter_shift <= 0.25 and 0.0 <= self.jitter_scale <= 0.25):
            raise ConfigError(
                f"jitter_shift and jitter_scale must be in [0, 0.25], got "
                f"{self.jitter_shift}, {self.jitter_scale}",
                hint="Use the defaults (0.05, 0.05: the tracker's framing error) or 0 to disable.",
            )

    @property
    def net_config(self) -> NetConfig:
        return NetConfig(context=self.context, video_only=self.video_only)

    def to_json_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["data_dir"], d["out_dir"] = str(self.data_dir), str(self.out_dir)
        d["held_out_subjects"] = list(self.held_out_subjects)
        return d


@dataclass(frozen=True)
class RunResult:
    """What a run did. ``history`` rows: step, loss (mean since the last row), each term."""

    steps: int
    resumed_from: int
    final_loss: float
    history: tuple[dict[str, float], ...]
    checkpoint: Path | None
    plot: Path | None
    frames_per_s: float
    out_dir: Path = field(default=Path("."))


def draw_dropout(
    seed: int, step: int, sample_ids: npt.NDArray[np.int64], audio_drop: float, video_drop: float
) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.bool_]]:
    """(audio_present, video_present) per clip, a pure function of (seed, step, sample id)."""
    u = np.array(
        [np.random.default_rng([seed, step, int(i), 0x6D64]).random() for i in sample_ids],
        dtype=np.float64,
    )
    drop_audio = u < audio_drop
    drop_video = (u >= audio_drop) & (u < audio_drop + video_drop)
    return ~drop_audio, ~drop_video


def draw_jitter(
    seed: int, step: int, sample_ids: npt.NDArray[np.int64], shift: float, scale: float
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """(centre shifts (B, 2) as fractions of the side, side factors (B,)) per clip.

    A pure function of (seed, step, sample id), like the dropout draw, so resumed and DDP runs
    see the same augmentation.
    """
    draws = np.array(
        [np.random.default_rng([seed, step, int(i), 0x6A74]).random(3) for i in sample_ids],
        dtype=np.float64,
    ).reshape(-1, 3)
    shifts = (2.0 * draws[:, :2] - 1.0) * shift
    factors = 1.0 + (2.0 * draws[:, 2] - 1.0) * scale
    return shifts, factors


def jitter_crops(
    crop: torch.Tensor,
    landmarks: torch.Tensor,
    shifts: npt.NDArray[np.float64],
    factors: npt.NDArray[np.float64],
) -> tuple[torch.Tensor, torch.Tensor]:
    """Re-frame each clip as if the tracker's box had been shifted and scaled.

    ``crop`` (B, T, H, W) float, ``landmarks`` (B, T, 68, 2) in crop-normalised coordinates
    (``[0, 1]`` across the box). The new box has its centre at ``c + shift * side`` and side
    ``factor * side``; pixels outside the stored crop repeat its border (the stored crop is
    all there is of the frame). All frames of a clip share one box, so the temporal losses see
    the same framing on both frames. Landmarks move with the box: ``l' = (l - 0.5 - shift) /
    factor + 0.5``.
    """
    import torch.nn.functional as F

    b, t, h, w = crop.shape
    theta = torch.zeros(b, 2, 3, dtype=crop.dtype, device=crop.device)
    f = torch.as_tensor(factors, dtype=crop.dtype, device=crop.device)
    sh = torch.as_tensor(shifts, dtype=crop.dtype, device=crop.device)
    theta[:, 0, 0] = f
    theta[:, 1, 1] = f
    theta[:, :, 2] = 2.0 * sh  # grid coordinates span 2 per side
    grid = F.affine_grid(theta, [b, 1, h, w], align_corners=False)
    grid = grid.repeat_interleave(t, dim=0)
    out = F.grid_sample(
        crop.reshape(b * t, 1, h, w),
        grid,
        mode="bilinear",
        padding_mode="border",
        align_corners=False,
    ).reshape(b, t, h, w)
    lm = (landmarks - 0.5 - sh.view(b, 1, 1, 2)) / f.view(b, 1, 1, 1) + 0.5
    return out, lm


def target_means(
    dataset: ClipDataset,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Mean blendshapes (52) and landmarks (68, 2) of the valid rows of ``dataset``; 0 and the
    crop centre where there are none."""
    valid = dataset.field_sample("valid")
    bs = dataset.field_sample("blendshapes").astype(np.float64)
    lm = dataset.field_sample("landmarks").astype(np.float64)
    vb, vl = (valid & VALID_BLENDSHAPES) > 0, (valid & VALID_LANDMARKS) > 0
    bs_mean = bs[vb].mean(axis=0) if vb.any() else np.zeros(bs.shape[-1])
    lm_mean = lm[vl].mean(axis=0) if vl.any() else np.full(lm.shape[-2:], 0.5)
    return bs_mean, lm_mean


def crop_stats(dataset: ClipDataset, max_rows: int = 512) -> tuple[float, float]:
    """Mean and std (floored at 0.05) of the grey level, in [0, 1], of up to ``max_rows`` crops."""
    crops = dataset.field_sample("crop", max_rows=max_rows).astype(np.float64) / 255.0
    return float(crops.mean()), max(float(crops.std()), 0.05)


def pose_stats(dataset: ClipDataset) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Mean and std (floored at 1e-3 rad / 1 mm) of the valid head poses in ``dataset``."""
    pose = dataset.field_sample("head_pose").astype(np.float64)
    valid = (dataset.field_sample("valid") & VALID_HEAD_POSE) > 0
    if not valid.any():
        return np.zeros(6), np.ones(6)
    pose = pose[valid]
    return pose.mean(axis=0), np.maximum(pose.std(axis=0), [1e-3, 1e-3, 1e-3, 1.0, 1.0, 1.0])


def _dist_env() -> tuple[int, int]:
    return int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))


def pick_device(name: str = "auto") -> torch.device:
    """``cuda:LOCAL_RANK`` for "auto" when CUDA is there (or for "cuda"), else the CPU.

    Raises:
        ConfigError: "cuda" asked for without a CUDA build or GPU.
    """
    if name == "cpu" or (name == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise ConfigError(
            "device 'cuda' asked for, but torch sees no CUDA GPU.",
            hint="Install a CUDA build of torch on GPU machines, or use --device cpu.",
        )
    local = int(os.environ.get("LOCAL_RANK", "0")) % torch.cuda.device_count()
    torch.cuda.set_device(local)
    return torch.device("cuda", local)


class StepBatches:
    """The batches of steps ``k``, as a map-style dataset for a ``DataLoader``.

    Item ``k`` is ``(k, sample ids, ClipBatch)``: this rank's ``batch_size`` samples of step
    ``k``, taken from the ``DistributedSampler`` order of its epoch. The order is a function
    of the sampler's seed, rank, world size and epoch only, so any number of loader workers
    (each holding a copy) give the same batches.
    """

    def __init__(self, dataset: ClipDataset, sampler: Any, batch_size: int) -> None:
        self.dataset, self.sampler, self.batch_size = dataset, sampler, batch_size
        self.steps_per_epoch = len(sampler) // batch_size
        self._epoch: tuple[int, list[int]] | None = None

    def sample_ids(self, step: int) -> npt.NDArray[np.int64]:
        epoch, k = divmod(step, self.steps_per_epoch)
        if self._epoch is None or self._epoch[0] != epoch:
            self.sampler.set_epoch(epoch)
            self._epoch = (epoch, list(self.sampler))
        b = self.batch_size
        return np.asarray(self._epoch[1][k * b : (k + 1) * b], np.int64)

    def __getitem__(self, step: int) -> tuple[int, npt.NDArray[np.int64], ClipBatch]:
        ids = self.sample_ids(step)
        return step, ids, self.dataset.batch(ids)

    def __len__(self) -> int:  # a DataLoader asks; the steps are unbounded (epochs repeat)
        return 2**62


def _as_is(item: Any) -> Any:
    return item


# ---- checkpoints ---------------------------------------------------------------------------


def _checkpoint_dir(out_dir: Path) -> Path:
    return out_dir / "checkpoints"


def latest_checkpoint(out_dir: Path | str) -> Path | None:
    """The newest complete checkpoint (``.pt`` with its ``.json`` sidecar) in ``out_dir``."""
    d = _checkpoint_dir(Path(out_dir))
    done = sorted(p for p in d.glob("step-*.json") if p.with_suffix(".pt").is_file())
    return done[-1].with_suffix(".pt") if done else None


def save_checkpoint(path: Path, tensors: dict[str, Any], meta: dict[str, Any]) -> None:
    """Tensors via ``torch.save`` (state dicts only), meta as JSON; the JSON lands last."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".pt.tmp")
    torch.save(tensors, tmp)
    os.replace(tmp, path)
    tmp_json = path.with_suffix(".json.tmp")
    tmp_json.write_text(json.dumps(meta, indent=1))
    os.replace(tmp_json, path.with_suffix(".json"))


def read_checkpoint(path: Path | str) -> tuple[dict[str, Any], dict[str, Any]]:
    """(tensors, meta) of a checkpoint; loads with ``weights_only=True`` (no unpickling).

    Raises:
        ModelError: if a file is missing, unreadable or of another format.
    """
    path = Path(path)
    sidecar = path.with_suffix(".json")
    hint = "Pass a checkpoint written by `inference.train` (step-*.pt with its .json beside it)."
    if not path.is_file() or not sidecar.is_file():
        raise ModelError(f"Checkpoint {path} or its sidecar {sidecar.name} is missing.", hint=hint)
    try:
        meta = json.loads(sidecar.read_text())
        tensors = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for a corrupt file
        raise ModelError(f"Checkpoint {path} cannot be read ({e}).", hint=hint) from e
    if meta.get("format") != CHECKPOINT_FORMAT or meta.get("version") != CHECKPOINT_VERSION:
        raise ModelError(f"{sidecar} is not {CHECKPOINT_FORMAT} v{CHECKPOINT_VERSION}.", hint=hint)
    return tensors, meta


def load_model(path: Path | str) -> tuple[AVNet, NormStats, dict[str, Any]]:
    """The trained network (eval mode), its normalisation statistics and the sidecar.

    Raises:
        ModelError: for an unreadable checkpoint or weights that do not fit the config.
    """
    tensors, meta = read_checkpoint(path)
    net = AVNet(NetConfig(**meta["net_config"]))
    try:
        load_weights(net, tensors["model"])
    except (RuntimeError, KeyError) as e:
        raise ModelError(
            f"Weights in {path} do not fit the network its sidecar describes ({e}).",
            hint="The checkpoint is damaged or was written by another version; retrain or re-export.",
        ) from e
    net.eval()
    return net, NormStats.from_json(json.dumps(meta["norm_stats"])), meta


# ---- the loss plot (OpenCV; matplotlib is not installed) ------------------------------------


def plot_losses(
    history: Sequence[dict[str, float]], path: Path, *, width: int = 800, height: int = 480
) -> Path:
    """Total loss against step on a log10 axis, as a PNG drawn with OpenCV."""
    import cv2

    img = np.full((height, width, 3), 255, np.uint8)
    left, right, top, bottom = 70, 20, 30, 50
    pw, ph = width - left - right, height - top - bottom
    cv2.rectangle(img, (left, top), (left + pw, top + ph), (0, 0, 0), 1)
    cv2.putText(
        img, "training loss (log10)", (left, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1
    )
    if len(history) >= 1:
        steps = np.array([h["step"] for h in history], np.float64)
        y = np.log10(np.maximum([h["loss"] for h in history], 1e-12))
        s0, s1 = steps.min(), max(steps.max(), steps.min() + 1)
        y0, y1 = math.floor(y.min() * 2) / 2, math.ceil(y.max() * 2) / 2
        y1 = max(y1, y0 + 0.5)
        px = left + (steps - s0) / (s1 - s0) * pw
        py = top + (y1 - y) / (y1 - y0) * ph
        for v in np.arange(y0, y1 + 1e-9, 0.5):
            yy = int(top + (y1 - v) / (y1 - y0) * ph)
            cv2.line(img, (left, yy), (left + pw, yy), (225, 225, 225), 1)
            cv2.putText(img, f"{v:.1f}", (8, yy + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
        for s in np.linspace(s0, s1, 5):
            xx = int(left + (s - s0) / (s1 - s0) * pw)
            cv2.putText(
                img,
                f"{int(s)}",
                (xx - 10, top + ph + 18),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.4,
                (0, 0, 0),
                1,
            )
        pts = np.stack([px, py], 1).round().astype(np.int32)
        cv2.polylines(img, [pts], False, (200, 80, 0), 2, cv2.LINE_AA)
    cv2.putText(
        img, "step", (left + pw // 2 - 15, height - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img)
    return path


# ---- the loop ------------------------------------------------------------------------------


def lr_at(cfg: TrainConfig, step: int) -> float:
    """The learning rate of optimiser step ``step`` (0-based): linear warm-up over
    ``warmup_steps`` to ``lr``, then constant or half a cosine down to 0 at ``steps``. A pure
    function of the config and the step, so a resumed run continues on the same schedule."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    if cfg.lr_schedule == "constant":
        return cfg.lr
    span = max(cfg.steps - cfg.warmup_steps, 1)
    return cfg.lr * 0.5 * (1.0 + math.cos(math.pi * min(step - cfg.warmup_steps, span) / span))


class Trainer:
    """Holds the model, optimiser, data and step counter; :meth:`run` trains to ``cfg.steps``.

    Resumes from the newest checkpoint in ``cfg.out_dir`` if there is one. With
    ``world_size > 1`` the process group must already be initialised (``train`` does it).

    Raises:
        ConfigError: for a data directory without usable clips, or a checkpoint from an
            incompatible config.
        ModelError: for an unreadable checkpoint.
    """

    def __init__(self, cfg: TrainConfig, *, rank: int = 0, world_size: int = 1) -> None:
        from torch.utils.data import DistributedSampler

        self.cfg, self.rank, self.world_size = cfg, rank, world_size
        self.device = pick_device(cfg.device)
        self.amp = cfg.amp == "bf16" or (cfg.amp == "auto" and self.device.type == "cuda")
        torch.set_num_threads(cfg.num_threads)
        torch.manual_seed(cfg.seed)
        shards = ShardSet(cfg.data_dir)
        unknown = set(cfg.held_out_subjects) - set(shards.subjects)
        if unknown:
            raise ConfigError(f"held-out subjects {sorted(unknown)} are not in {cfg.data_dir}")
        train_subjects = [s for s in shards.subjects if s not in cfg.held_out_subjects]
        self.dataset = ClipDataset(
            shards, subjects=train_subjects, clip_len=cfg.clip_len, context=cfg.context
        )
        self.sampler: DistributedSampler[int] = DistributedSampler(
            range(len(self.dataset)),  # type: ignore[arg-type]
            num_replicas=world_size,
            rank=rank,
            shuffle=True,
            seed=cfg.seed,
            drop_last=True,
        )
        self.steps_per_epoch = len(self.sampler) // cfg.batch_size
        if self.steps_per_epoch < 1:
            raise ConfigError(
                f"{len(self.dataset)} clips cannot fill one batch of {cfg.batch_size} x {world_size} ranks.",
                hint="Use a smaller batch_size or more data.",
            )
        self.batches = StepBatches(self.dataset, self.sampler, cfg.batch_size)
        self.loss_weights = loss_weights(cfg.closure_weight)
        self.net = AVNet(cfg.net_config)
        self.step = 0
        self.history: list[dict[str, float]] = []
        self.resumed_from = 0
        ckpt = latest_checkpoint(cfg.out_dir)
        optimizer_state = None
        if ckpt is not None:
            optimizer_state = self._resume(ckpt)
        else:
            self.norm = NormStats.from_frames(self.dataset.field_sample("logmel"))
            self.net.set_pose_stats(*pose_stats(self.dataset))
            self.net.set_crop_stats(*crop_stats(self.dataset))
            self.net.init_output_biases(*target_means(self.dataset))
        self.net = self.net.to(self.device)
        if cfg.channels_last:
            self.net = self.net.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
        # fused: one kernel per parameter instead of ~10 elementwise passes (about 20 % of an
        # eager CPU step went to Adam's sqrt/addcmul/lerp before).
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=cfg.lr, fused=cfg.fused_adam)
        if optimizer_state is not None:
            self.optimizer.load_state_dict(optimizer_state)
        self.model: torch.nn.Module = self.net
        if world_size > 1:
            from torch.nn.parallel import DistributedDataParallel

            ids = [self.device.index] if self.device.type == "cuda" else None
            self.model = DistributedDataParallel(self.net, device_ids=ids)
        self._norm_mean = torch.tensor(self.norm.mean, dtype=torch.float32, device=self.device)
        self._norm_std = torch.tensor(self.norm.std, dtype=torch.float32, device=self.device)
        self._pending: list[dict[str, float]] = []

    def _resume(self, ckpt: Path) -> dict[str, Any]:
        """Weights, step, history and statistics from ``ckpt``; returns the optimiser state."""
        tensors, meta = read_checkpoint(ckpt)
        saved = meta["train_config"]
        now = self.cfg.to_json_dict()
        diff = {
            k: (saved.get(k, _RESUME_DEFAULTS.get(k)), now[k])
            for k in _RESUME_KEYS
            if saved.get(k, _RESUME_DEFAULTS.get(k)) != now[k]
        }
        if diff:
            raise ConfigError(
                f"{ckpt} was trained with another config: {diff} (saved, now).",
                hint="Use the same settings to resume, or a new out_dir for a new run.",
            )
        load_weights(self.net, tensors["model"])
        self.step = self.resumed_from = int(meta["step"])
        self.history = list(meta["history"])
        self.norm = NormStats.from_json(json.dumps(meta["norm_stats"]))
        log.info("resumed from %s at step %d", ckpt, self.step)
        state: dict[str, Any] = tensors["optimizer"]
        return state

    def _sample_ids(self, step: int) -> npt.NDArray[np.int64]:
        return self.batches.sample_ids(step)

    def _inputs(
        self,
        batch: ClipBatch,
        audio_present: npt.NDArray[np.bool_],
        video_present: npt.NDArray[np.bool_],
        landmarks: torch.Tensor,
        ids: npt.NDArray[np.int64],
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(crop, normalised log-mel, landmark targets) with dropout and framing jitter."""
        cfg = self.cfg
        dev = self.device
        b, t = batch.crop.shape[:2]
        crop = _to(batch.crop, dev).to(torch.float32).mul_(1.0 / 255.0)
        landmarks = landmarks.to(dev)
        if cfg.jitter_shift > 0 or cfg.jitter_scale > 0:
            shifts, factors = draw_jitter(
                cfg.seed, self.step, ids, cfg.jitter_shift, cfg.jitter_scale
            )
            crop, landmarks = jitter_crops(crop, landmarks, shifts, factors)
        crop = crop * _to(video_present.astype(np.float32), dev).view(b, 1, 1, 1)
        logmel = (_to(batch.logmel, dev) - self._norm_mean) / self._norm_std
        logmel = logmel * _to(audio_present.astype(np.float32), dev).view(b, 1, 1, 1)
        crop = crop.reshape(b * t, 1, *crop.shape[2:])
        logmel = logmel.reshape(b * t, 1, *logmel.shape[2:])
        if self.cfg.channels_last:
            crop = crop.contiguous(memory_format=torch.channels_last)
            logmel = logmel.contiguous(memory_format=torch.channels_last)
        return crop, logmel, landmarks

    def train_step(
        self, loaded: tuple[int, npt.NDArray[np.int64], ClipBatch] | None = None
    ) -> dict[str, float]:
        """One optimiser step; returns the total loss and the terms (unweighted) as floats.

        ``loaded``: this step's item from the loader (:class:`StepBatches`); None reads it here.
        """
        cfg = self.cfg
        if loaded is None:
            loaded = self.batches[self.step]
        step, ids, batch = loaded
        if step != self.step:
            raise RuntimeError(f"the loader is at step {step}, the trainer at {self.step}")
        audio_present, video_present = draw_dropout(
            cfg.seed, self.step, ids, cfg.audio_drop, cfg.video_drop
        )
        crop, logmel, landmarks = self._inputs(
            batch, audio_present, video_present, torch.from_numpy(batch.landmarks), ids
        )
        dev = self.device
        self.model.train()
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=self.amp):
            out = self.model(crop, logmel)
            b, t = batch.crop.shape[:2]
            pred = {k: v.float().reshape(b, t, *v.shape[1:]) for k, v in out.items()}
            target = {
                "blendshapes": _to(batch.blendshapes, dev),
                "head_pose": _to(batch.head_pose, dev),
                "landmarks": landmarks,
            }
            terms = loss_terms(pred, target, _to(batch.valid, dev), _to(video_present, dev))
            loss = total_loss(terms, self.loss_weights)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.net.parameters(), cfg.grad_clip)
        lr = lr_at(cfg, self.step)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        self.optimizer.step()
        self.step += 1
        row = {"loss": float(loss.detach())}
        row.update({k: float(v.detach()) for k, v in terms.items()})
        return row

    def _log_row(self) -> None:
        if not self._pending:
            return
        keys = ["loss", *LOSS_WEIGHTS, CLOSURE]
        row = {"step": float(self.step)}
        row.update({k: float(np.mean([p[k] for p in self._pending])) for k in keys})
        self.history.append(row)
        self._pending = []

    def save(self) -> Path:
        """Write ``checkpoints/step-NNNNNNN.pt`` + ``.json`` (rank 0 only); returns the path."""
        path = _checkpoint_dir(self.cfg.out_dir) / f"step-{self.step:07d}.pt"
        if self.rank == 0:
            meta = {
                "format": CHECKPOINT_FORMAT,
                "version": CHECKPOINT_VERSION,
                "step": self.step,
                "train_config": self.cfg.to_json_dict(),
                "net_config": self.cfg.net_config.to_dict(),
                "norm_stats": json.loads(self.norm.to_json()),
                "loss_weights": self.loss_weights,
                "history": self.history,
                "world_size": self.world_size,
                "device": str(self.device),
                "amp": "bf16" if self.amp else "off",
                "torch_version": torch.__version__,
                "made_by": made_by(),
            }
            cpu = {k: v.detach().cpu() for k, v in self.net.state_dict().items()}
            save_checkpoint(path, {"model": cpu, "optimizer": self.optimizer.state_dict()}, meta)
        return path

    def loader(self) -> Any:
        """The steps from here to ``cfg.steps`` as a DataLoader (workers, prefetch, pinning)."""
        from torch.utils.data import DataLoader

        cfg = self.cfg
        return DataLoader(
            self.batches,  # type: ignore[arg-type]
            batch_size=None,
            sampler=range(self.step, cfg.steps),
            num_workers=cfg.loader_workers,
            prefetch_factor=cfg.prefetch if cfg.loader_workers > 0 else None,
            collate_fn=_as_is,
            pin_memory=False,
        )

    def run(self, on_step: Callable[[int, dict[str, float]], bool] | None = None) -> RunResult:
        """Train to ``cfg.steps``; ``on_step(step, row)`` after each step (the step count
        reached and the loss terms) may stop the run early by returning True: the run then
        logs, checkpoints and plots at that step as at its last. One process only (a DDP
        rank stopping alone would leave the others waiting in the all-reduce)."""
        from tqdm import tqdm

        cfg = self.cfg
        if on_step is not None and self.world_size > 1:
            raise ConfigError("on_step stops one process: not for a DDP run")
        bar = tqdm(
            total=cfg.steps,
            initial=self.step,
            disable=not cfg.progress or self.rank != 0,
            desc="train",
            unit="step",
        )
        ckpt: Path | None = latest_checkpoint(cfg.out_dir)
        frames = 0
        t0 = time.perf_counter()
        for loaded in self.loader():
            row = self.train_step(loaded)
            frames += cfg.batch_size * cfg.clip_len * self.world_size
            self._pending.append(row)
            bar.update(1)
            stop = on_step is not None and on_step(self.step, row)
            if self.step % cfg.log_every == 0 or self.step == cfg.steps or stop:
                self._log_row()
                bar.set_postfix(loss=f"{self.history[-1]['loss']:.4g}")
            if self.step % cfg.checkpoint_every == 0 or self.step == cfg.steps or stop:
                ckpt = self.save()
            if stop:
                break
        bar.close()
        elapsed = time.perf_counter() - t0
        plot = None
        if self.rank == 0 and self.history:
            plot = plot_losses(self.history, cfg.out_dir / "losses.png")
        return RunResult(
            steps=self.step,
            resumed_from=self.resumed_from,
            final_loss=self.history[-1]["loss"] if self.history else float("nan"),
            history=tuple(self.history),
            checkpoint=ckpt,
            plot=plot,
            frames_per_s=frames / elapsed if elapsed > 0 else float("nan"),
            out_dir=cfg.out_dir,
        )


def _to(a: npt.NDArray[Any], device: torch.device) -> torch.Tensor:
    t = torch.from_numpy(a)
    return t if device.type == "cpu" else t.to(device, non_blocking=True)


def train(cfg: TrainConfig) -> RunResult:
    """Train (or resume) to ``cfg.steps``; joins a DDP process group when ``WORLD_SIZE > 1``.

    Raises:
        ConfigError: see :class:`Trainer`.
        ModelError: for an unreadable checkpoint in ``out_dir``.
    """
    rank, world_size = _dist_env()
    if world_size <= 1:
        return Trainer(cfg).run()
    import torch.distributed as dist

    own_group = not dist.is_initialized()
    if own_group:
        on_gpu = pick_device(cfg.device).type == "cuda"
        dist.init_process_group("nccl" if on_gpu else "gloo")
    try:
        return Trainer(cfg, rank=rank, world_size=world_size).run()
    finally:
        if own_group:
            dist.destroy_process_group()


def evaluate(
    net: AVNet,
    norm: NormStats,
    dataset: ClipDataset,
    *,
    audio: bool = True,
    video: bool = True,
    max_samples: int = 512,
) -> dict[str, Any]:
    """Mean absolute error per output on up to ``max_samples`` clips (first frame of each).

    ``audio``/``video`` False feed the zero input, as modality dropout does.
    """
    n = min(max_samples, len(dataset))
    batch = dataset.batch(np.arange(n))
    crop = torch.from_numpy(batch.crop[:, 0]).float().div(255.0)[:, None] * float(video)
    logmel = torch.from_numpy(norm.apply(batch.logmel[:, 0]))[:, None] * float(audio)
    net.eval()
    with torch.no_grad():
        out = net(crop, logmel)
    bs_err = (out["blendshapes"].numpy() - batch.blendshapes[:, 0]).__abs__()
    return {
        "blendshapes_mae": float(bs_err.mean()),
        "per_blendshape_mae": bs_err.mean(axis=0).tolist(),
        "head_pose_mae": float(np.abs(out["head_pose"].numpy() - batch.head_pose[:, 0]).mean()),
        "landmarks_mae": float(np.abs(out["landmarks"].numpy() - batch.landmarks[:, 0]).mean()),
    }


def _main(argv: Sequence[str] | None = None) -> int:
    """``python -m inference.train DATA OUT [--steps N ...]``, for torchrun; the CLI builds the same."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m inference.train")
    p.add_argument("data_dir", type=Path)
    p.add_argument("out_dir", type=Path)
    for f in fields(TrainConfig):
        if f.name in ("data_dir", "out_dir", "held_out_subjects"):
            continue
        flag = "--" + f.name.replace("_", "-")
        if f.type in ("bool", bool):
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=f.default)
        else:
            kind = {"int": int, "float": float, "str": str}.get(str(f.type), str)
            p.add_argument(flag, type=kind, default=f.default)
    p.add_argument("--held-out", nargs="*", default=[], help="subjects kept out of training")
    a = vars(p.parse_args(argv))
    held = tuple(a.pop("held_out"))
    cfg = TrainConfig(held_out_subjects=held, **a)
    result = train(cfg)
    if _dist_env()[0] == 0:
        print(
            json.dumps(
                {
                    "steps": result.steps,
                    "final_loss": result.final_loss,
                    "checkpoint": str(result.checkpoint),
                }
            )
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
