"""Training samples on disk: memory-mapped numpy shards, the subject split, synthetic data.

Layout of a data directory::

    DATA/index.json            format, version, shapes, subjects, takes, shards
    DATA/shard-00000/crop.npy  one .npy per field, rows = RGB frames
    DATA/shard-00000/...

Fields, one row per labelled RGB frame (``FIELDS``):

===============  ============  =============  ==================================================
field            dtype         per frame      meaning
===============  ============  =============  ==================================================
``crop``         uint8         128 x 128      grey face crop
``logmel``       float16       21 x 40        raw (un-normalised) log-mel window, non-causal;
                                              the causal window is rows 0..10 of it
``blendshapes``  float32       52             ARKit order, in [0, 1]
``head_pose``    float32       6              rx ry rz (rad, axis-angle), tx ty tz (mm)
``landmarks``    float32       68 x 2         normalised crop coordinates (x right, y down)
``valid``        uint8                        bits: 1 blendshapes, 2 head pose, 4 landmarks
``subject``      int32                        index into ``index.json["subjects"]``
``take``         int32                        index into ``index.json["takes"]``
``utterance``    int32                        utterance number within the take, -1 if none
``frame``        int64                        the RGB frame's sequence number in its take
``clip``         int64                        run of consecutive frames (unique per data dir)
===============  ============  =============  ==================================================

Rows of one clip are consecutive video frames, in order, inside one shard; a training sample
is ``T`` consecutive rows of one clip (``T = 2``: the pair the temporal loss needs). The writer
gets clips from the dataset builder, which starts a new clip wherever a frame is missing or
unlabelled.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from capture.errors import ConfigError
from fitting.arkit import INDEX, N_BLENDSHAPES
from inference.features import CONTEXT_FRAMES, N_MELS, context_frames

SHARD_FORMAT = "avrig.shards"
SHARD_VERSION = 1
CROP_PX = 128
N_LANDMARKS = 68
LOGMEL_FRAMES = CONTEXT_FRAMES["noncausal"]

FIELDS: dict[str, tuple[np.dtype[Any], tuple[int, ...]]] = {
    "crop": (np.dtype(np.uint8), (CROP_PX, CROP_PX)),
    "logmel": (np.dtype(np.float16), (LOGMEL_FRAMES, N_MELS)),
    "blendshapes": (np.dtype(np.float32), (N_BLENDSHAPES,)),
    "head_pose": (np.dtype(np.float32), (6,)),
    "landmarks": (np.dtype(np.float32), (N_LANDMARKS, 2)),
    "valid": (np.dtype(np.uint8), ()),
    "subject": (np.dtype(np.int32), ()),
    "take": (np.dtype(np.int32), ()),
    "utterance": (np.dtype(np.int32), ()),
    "frame": (np.dtype(np.int64), ()),
    "clip": (np.dtype(np.int64), ()),
}
# The fields a clip carries per frame (the rest the writer fills in).
FRAME_FIELDS = ("crop", "logmel", "blendshapes", "head_pose", "landmarks", "valid", "frame")
VALID_ALL = 1 | 2 | 4


class ShardWriter:
    """Writes clips into shards of about ``frames_per_shard`` rows; ``index.json`` on close.

    Use as a context manager. A clip is never split across shards (a shard closes after the
    clip that fills it).

    Raises:
        ConfigError: if ``out_dir`` already holds an index (no silent overwrite).
    """

    def __init__(self, out_dir: Path | str, frames_per_shard: int = 4096) -> None:
        self.out_dir = Path(out_dir)
        if (self.out_dir / "index.json").exists():
            raise ConfigError(
                f"{self.out_dir} already holds shards.", hint="Choose an empty output directory."
            )
        if frames_per_shard < 1:
            raise ConfigError(f"frames_per_shard must be >= 1, got {frames_per_shard}")
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.frames_per_shard = frames_per_shard
        self.subjects: list[str] = []
        self.takes: list[str] = []
        self.shards: list[dict[str, Any]] = []
        self._buf: dict[str, list[npt.NDArray[Any]]] = {k: [] for k in FIELDS}
        self._buffered = 0
        self._next_clip = 0

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _id(self, table: list[str], name: str) -> int:
        if name not in table:
            table.append(name)
        return table.index(name)

    def append_clip(
        self,
        subject: str,
        take: str,
        *,
        crop: npt.ArrayLike,
        logmel: npt.ArrayLike,
        blendshapes: npt.ArrayLike,
        head_pose: npt.ArrayLike,
        landmarks: npt.ArrayLike,
        valid: npt.ArrayLike,
        frame: npt.ArrayLike,
        utterance: npt.ArrayLike | None = None,
    ) -> int:
        """Append ``n`` consecutive frames of one take as one clip; returns the clip id.

        Raises:
            ConfigError: for an array of the wrong shape or frame numbers that do not step by 1.
        """
        arrays = dict(
            crop=crop,
            logmel=logmel,
            blendshapes=blendshapes,
            head_pose=head_pose,
            landmarks=landmarks,
            valid=valid,
            frame=frame,
        )
        n = int(np.shape(frame)[0])
        rows: dict[str, npt.NDArray[Any]] = {}
        for name, a in arrays.items():
            dtype, shape = FIELDS[name]
            arr = np.asarray(a)
            if arr.shape != (n, *shape):
                raise ConfigError(f"clip field {name!r} has shape {arr.shape}, need {(n, *shape)}")
            rows[name] = arr.astype(dtype, copy=False)
        if n > 1 and not np.all(np.diff(rows["frame"]) == 1):
            raise ConfigError("a clip's frame numbers must be consecutive (step 1)")
        rows["utterance"] = (
            np.full(n, -1, np.int32) if utterance is None else np.asarray(utterance, np.int32)
        )
        rows["subject"] = np.full(n, self._id(self.subjects, subject), np.int32)
        rows["take"] = np.full(n, self._id(self.takes, take), np.int32)
        clip = self._next_clip
        self._next_clip += 1
        rows["clip"] = np.full(n, clip, np.int64)
        for name, arr in rows.items():
            self._buf[name].append(arr)
        self._buffered += n
        if self._buffered >= self.frames_per_shard:
            self._flush()
        return clip

    def _flush(self) -> None:
        if self._buffered == 0:
            return
        name = f"shard-{len(self.shards):05d}"
        shard_dir = self.out_dir / name
        shard_dir.mkdir(exist_ok=True)
        for field, parts in self._buf.items():
            np.save(shard_dir / f"{field}.npy", np.concatenate(parts))
            parts.clear()
        self.shards.append({"name": name, "n_frames": self._buffered})
        self._buffered = 0

    def close(self) -> None:
        self._flush()
        index = {
            "format": SHARD_FORMAT,
            "version": SHARD_VERSION,
            "fields": {k: {"dtype": d.str, "shape": list(s)} for k, (d, s) in FIELDS.items()},
            "subjects": self.subjects,
            "takes": self.takes,
            "shards": self.shards,
        }
        (self.out_dir / "index.json").write_text(json.dumps(index, indent=1))


class ShardSet:
    """All shards of a data directory, memory-mapped (read-only).

    Raises:
        ConfigError: if there is no index, or it is of another format/version or field layout.
    """

    def __init__(self, data_dir: Path | str) -> None:
        self.data_dir = Path(data_dir)
        index_path = self.data_dir / "index.json"
        if not index_path.is_file():
            raise ConfigError(
                f"No shard index at {index_path}.",
                hint="Build the dataset first (or make_synthetic_shards for a test).",
            )
        index = json.loads(index_path.read_text())
        if index.get("format") != SHARD_FORMAT or index.get("version") != SHARD_VERSION:
            raise ConfigError(
                f"{index_path} is not {SHARD_FORMAT} v{SHARD_VERSION}.",
                hint="Rebuild the dataset with this version of avrig.",
            )
        want = {k: {"dtype": d.str, "shape": list(s)} for k, (d, s) in FIELDS.items()}
        if index.get("fields") != want:
            raise ConfigError(
                f"{index_path} has another field layout.", hint="Rebuild the dataset."
            )
        self.subjects: list[str] = index["subjects"]
        self.takes: list[str] = index["takes"]
        self.fields: list[dict[str, npt.NDArray[Any]]] = []
        for shard in index["shards"]:
            d = self.data_dir / shard["name"]
            self.fields.append({k: np.load(d / f"{k}.npy", mmap_mode="r") for k in FIELDS})
        counts = [int(f["frame"].shape[0]) for f in self.fields]
        self.offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)

    @property
    def n_frames(self) -> int:
        return int(self.offsets[-1])

    def column(self, field: str) -> npt.NDArray[Any]:
        """A whole small field (subject, clip, ...) as one in-memory array."""
        return np.concatenate([np.asarray(f[field]) for f in self.fields])

    def sample_starts(
        self, clip_len: int = 2, subjects: Sequence[str] | None = None
    ) -> npt.NDArray[np.int64]:
        """Global rows ``i`` where rows ``i .. i + clip_len - 1`` are one clip's consecutive frames.

        ``subjects`` restricts to those subjects' rows (names from ``self.subjects``).
        """
        clip = self.column("clip")
        subject = self.column("subject")
        shard_of = np.repeat(np.arange(len(self.fields)), np.diff(self.offsets))
        n = clip.size - clip_len + 1
        if n <= 0:
            return np.zeros(0, np.int64)
        ok = np.ones(n, bool)
        for j in range(1, clip_len):
            ok &= (clip[j : j + n] == clip[:n]) & (shard_of[j : j + n] == shard_of[:n])
        if subjects is not None:
            ids = [self.subjects.index(s) for s in subjects]
            ok &= np.isin(subject[:n], ids)
        return np.flatnonzero(ok).astype(np.int64)

    def gather(self, field: str, rows: npt.NDArray[np.int64]) -> npt.NDArray[Any]:
        """``field`` at global ``rows`` (any shape), copied out of the memory maps."""
        rows = np.asarray(rows, np.int64)
        flat = rows.reshape(-1)
        shard = np.searchsorted(self.offsets, flat, side="right") - 1
        dtype, shape = FIELDS[field]
        out = np.empty((flat.size, *shape), dtype)
        for s in np.unique(shard):
            sel = shard == s
            local = flat[sel] - self.offsets[s]
            order = np.argsort(local)  # sorted reads are kinder to the page cache
            out[np.flatnonzero(sel)[order]] = self.fields[s][field][local[order]]
        return out.reshape(*rows.shape, *shape)


@dataclass(frozen=True)
class ClipBatch:
    """A batch of ``B`` clips of ``T`` frames as numpy arrays, ready for the network.

    ``crop`` (B, T, 128, 128) uint8; ``logmel`` (B, T, t, 40) float32 raw (t = 21 or 11);
    ``blendshapes`` (B, T, 52); ``head_pose`` (B, T, 6); ``landmarks`` (B, T, 68, 2);
    ``valid`` (B, T) uint8; ``start`` (B,) the global row of each clip's first frame.
    """

    crop: npt.NDArray[np.uint8]
    logmel: npt.NDArray[np.float32]
    blendshapes: npt.NDArray[np.float32]
    head_pose: npt.NDArray[np.float32]
    landmarks: npt.NDArray[np.float32]
    valid: npt.NDArray[np.uint8]
    start: npt.NDArray[np.int64]


class ClipDataset:
    """Samples of ``clip_len`` consecutive frames from a :class:`ShardSet` (numpy, no torch).

    Indexable by sample number (``0 .. len - 1``) so torch's ``DistributedSampler`` can
    split it; :meth:`batch` gathers many samples with one vectorised read per field.
    """

    def __init__(
        self,
        shards: ShardSet,
        *,
        subjects: Sequence[str] | None = None,
        clip_len: int = 2,
        context: str = "noncausal",
    ) -> None:
        self.shards = shards
        self.clip_len = clip_len
        self.audio_frames = context_frames(context)
        self.starts = shards.sample_starts(clip_len, subjects)
        if self.starts.size == 0:
            raise ConfigError(
                f"No {clip_len}-frame clips in {shards.data_dir} for subjects {subjects}.",
                hint="Check the subject split and that the dataset has consecutive labelled frames.",
            )

    def __len__(self) -> int:
        return int(self.starts.size)

    def batch(self, sample_ids: Sequence[int] | npt.NDArray[np.int64]) -> ClipBatch:
        start = self.starts[np.asarray(sample_ids, np.int64)]
        rows = start[:, None] + np.arange(self.clip_len)[None, :]
        g = self.shards.gather
        return ClipBatch(
            crop=g("crop", rows),
            logmel=g("logmel", rows)[:, :, : self.audio_frames].astype(np.float32),
            blendshapes=g("blendshapes", rows),
            head_pose=g("head_pose", rows),
            landmarks=g("landmarks", rows),
            valid=g("valid", rows),
            start=start,
        )

    def field_sample(self, field: str, max_rows: int = 20_000) -> npt.NDArray[Any]:
        """``field`` at up to ``max_rows`` evenly spaced clip starts (for training statistics)."""
        n = min(max_rows, self.starts.size)
        rows = np.unique(np.linspace(0, self.starts.size - 1, n).astype(np.int64))
        return self.shards.gather(field, self.starts[rows])


def split_subjects(
    subjects: Sequence[str], held_out_fraction: float = 0.2, seed: int = 0
) -> tuple[list[str], list[str]]:
    """Split subject names into (train, held_out); at least one of each when possible.

    Held-out subjects never appear in training, so the test error is the error on new people.
    Deterministic for a given seed and set of names (order of ``subjects`` does not matter).

    Raises:
        ConfigError: for a fraction outside [0, 1).
    """
    if not 0.0 <= held_out_fraction < 1.0:
        raise ConfigError(f"held_out_fraction must be in [0, 1), got {held_out_fraction}")
    names = sorted(set(subjects))
    rng = np.random.default_rng(seed)
    order = [names[i] for i in rng.permutation(len(names))]
    n_out = math.ceil(held_out_fraction * len(names)) if held_out_fraction > 0 else 0
    n_out = min(n_out, max(len(names) - 1, 0))
    return sorted(order[n_out:]), sorted(order[:n_out])


# ---- synthetic data for tests and benchmarks ------------------------------------------------

_JAW = INDEX["jawOpen"]
_FUNNEL = INDEX["mouthFunnel"]
_SMILE = (INDEX["mouthSmileLeft"], INDEX["mouthSmileRight"])
_BLINK = (INDEX["eyeBlinkLeft"], INDEX["eyeBlinkRight"])
_BROW = INDEX["browInnerUp"]


def _smooth_walk(rng: np.random.Generator, n: int, period_frames: float) -> npt.NDArray[np.float64]:
    """A smooth random signal in [0, 1]: sum of a few random sines."""
    t = np.arange(n)
    x = np.zeros(n)
    for _ in range(3):
        f = rng.uniform(0.5, 1.5) / period_frames
        x += rng.uniform(0.5, 1.0) * np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
    return np.clip(0.5 + 0.5 * x / 2.0, 0.0, 1.0)


def _landmark_template() -> npt.NDArray[np.float64]:
    """68 points in normalised crop coordinates, grouped like iBUG-68 (outline, brows, ...)."""
    pts = []
    a = np.linspace(np.pi * 0.05, np.pi * 0.95, 17)
    pts += list(zip(0.5 - 0.36 * np.cos(a), 0.45 + 0.42 * np.sin(a), strict=True))  # jaw line
    for cx in (0.33, 0.67):  # brows, 5 each
        pts += [(cx + dx, 0.30) for dx in np.linspace(-0.1, 0.1, 5)]
    pts += [(0.5, y) for y in np.linspace(0.38, 0.55, 4)]  # nose bridge
    pts += [(0.5 + dx, 0.58) for dx in np.linspace(-0.06, 0.06, 5)]  # nostrils
    for cx in (0.35, 0.65):  # eyes, 6 each
        e = np.linspace(0, 2 * np.pi, 6, endpoint=False)
        pts += list(zip(cx + 0.07 * np.cos(e), 0.40 + 0.03 * np.sin(e), strict=True))
    m = np.linspace(0, 2 * np.pi, 12, endpoint=False)  # outer lips
    pts += list(zip(0.5 + 0.14 * np.cos(m), 0.72 + 0.04 * np.sin(m), strict=True))
    m = np.linspace(0, 2 * np.pi, 8, endpoint=False)  # inner lips
    pts += list(zip(0.5 + 0.09 * np.cos(m), 0.72 + 0.02 * np.sin(m), strict=True))
    out = np.asarray(pts)
    assert out.shape == (N_LANDMARKS, 2)
    return out


def make_synthetic_shards(
    out_dir: Path | str,
    n_subjects: int = 4,
    n_frames: int = 240,
    seed: int = 0,
    *,
    frames_per_take: int = 60,
    frames_per_shard: int = 4096,
) -> Path:
    """Write a learnable synthetic dataset: ``n_subjects`` x ``n_frames`` frames, in takes.

    Each frame has hidden controls, smooth over time: mouth opening ``m`` (speech, fast),
    lip rounding ``f``, smile ``s``, blink ``b``, brow raise ``r`` and a head offset. The crop is
    a drawn face (subject-specific skin and background grey) whose mouth ellipse is ``m`` tall
    and ``1 - f`` wide, eyes ``1 - b`` open, brows raised by ``r``, shifted by the head offset.
    The log-mel window holds band energies that follow ``m`` (mid bands) and ``f`` (low
    bands) over the window's 210 ms, plus noise. Targets: jawOpen = m, mouthFunnel = f, the
    smiles = s, the blinks = b, browInnerUp = r, other blendshapes 0; head pose from the
    offset; landmarks from a template moved the same way. So jawOpen and mouthFunnel are
    learnable from either modality, the others from video only.

    Returns:
        ``out_dir`` as a Path.
    """
    import cv2

    rng = np.random.default_rng(seed)
    template = _landmark_template()
    bands = np.arange(N_MELS)
    mid_profile = np.exp(-0.5 * ((bands - 20) / 6.0) ** 2)
    low_profile = np.exp(-0.5 * ((bands - 5) / 3.0) ** 2)
    video_fps = 30.0
    audio_offsets_s = (np.arange(LOGMEL_FRAMES) - 10) * 0.010
    with ShardWriter(out_dir, frames_per_shard) as writer:
        for si in range(n_subjects):
            skin = rng.uniform(90, 200)
            background = rng.uniform(20, 80) if skin > 140 else rng.uniform(160, 230)
            voice_gain = rng.uniform(4.0, 7.0)
            for take_i, t0 in enumerate(range(0, n_frames, frames_per_take)):
                n = min(frames_per_take, n_frames - t0)
                m, f, s = (_smooth_walk(rng, n, p) for p in (8.0, 20.0, 40.0))
                r = _smooth_walk(rng, n, 50.0)
                b = (_smooth_walk(rng, n, 15.0) > 0.8).astype(np.float64)
                dx, dy = (
                    (_smooth_walk(rng, n, 60.0) - 0.5) * 0.2,
                    (_smooth_walk(rng, n, 60.0) - 0.5) * 0.1,
                )
                crop = np.empty((n, CROP_PX, CROP_PX), np.uint8)
                lms = np.empty((n, N_LANDMARKS, 2), np.float32)
                logmel = np.empty((n, LOGMEL_FRAMES, N_MELS), np.float32)
                frame_t = np.arange(n) / video_fps
                for i in range(n):
                    img = np.full((CROP_PX, CROP_PX), background, np.float64)
                    c = (64 + dx[i] * 128, 60 + dy[i] * 128)
                    P = lambda u, v, c=c: (round(c[0] + u * 128), round(c[1] + v * 128))  # noqa: E731
                    cv2.ellipse(img, P(0, 0.05), (46, 58), 0, 0, 360, skin, -1)
                    for ex in (-0.15, 0.15):
                        cv2.ellipse(
                            img, P(ex, -0.08), (9, max(1, int(4 * (1 - b[i])))), 0, 0, 360, 250, -1
                        )
                        cv2.line(
                            img,
                            P(ex - 0.1, -0.20 - 0.05 * r[i]),
                            P(ex + 0.1, -0.20 - 0.05 * r[i]),
                            30,
                            2,
                        )
                    cv2.ellipse(
                        img,
                        P(0, 0.22),
                        (int(8 + 10 * (1 - f[i]) + 4 * s[i]), int(1 + 12 * m[i])),
                        0,
                        0,
                        360,
                        40,
                        -1,
                    )
                    img += rng.normal(0, 4, img.shape)
                    crop[i] = np.clip(img, 0, 255).astype(np.uint8)
                    lm = template.copy()
                    lm[48:, 1] = 0.72 + (lm[48:, 1] - 0.72) * (1 + 4 * m[i])
                    lm[48:, 0] = 0.5 + (lm[48:, 0] - 0.5) * (1 - 0.4 * f[i] + 0.2 * s[i])
                    lm[17:27, 1] -= 0.05 * r[i]
                    lms[i] = lm + np.array([dx[i], dy[i] - 0.04])
                    at = frame_t[i] + audio_offsets_s
                    m_a = np.interp(at, frame_t, m)
                    f_a = np.interp(at, frame_t, f)
                    logmel[i] = (
                        -9.0
                        + voice_gain * m_a[:, None] * mid_profile[None, :]
                        + voice_gain * f_a[:, None] * low_profile[None, :]
                        + rng.normal(0, 0.3, (LOGMEL_FRAMES, N_MELS))
                    )
                bs = np.zeros((n, N_BLENDSHAPES), np.float32)
                bs[:, _JAW], bs[:, _FUNNEL], bs[:, _BROW] = m, f, r
                for k in _SMILE:
                    bs[:, k] = s
                for k in _BLINK:
                    bs[:, k] = b
                pose = np.zeros((n, 6), np.float32)
                pose[:, 1] = dx * 1.5  # yaw (rad) follows the horizontal offset
                pose[:, 3], pose[:, 4] = dx * 300.0, dy * 300.0  # mm
                pose[:, 5] = 600.0
                writer.append_clip(
                    f"synth-{si:02d}",
                    f"synth-{si:02d}/take-{take_i:02d}",
                    crop=crop,
                    logmel=logmel,
                    blendshapes=bs,
                    head_pose=pose,
                    landmarks=lms,
                    valid=np.full(n, VALID_ALL, np.uint8),
                    frame=np.arange(n),
                )
    return Path(out_dir)
