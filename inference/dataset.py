"""The dataset builder: recorded takes + labels -> training shards (``inference/shards.py``).

Per RGB frame of a take, in data-flow order:

1. **Crop.** The JPEG is decoded and fed to :class:`inference.face_track.FaceTracker`, the same
   tracker (and config) live inference uses, one tracker per take, frames in order. Its 128 x
   128 grey crop is stored as it is; frames where the tracker has no face are left out (the
   clip breaks there). Jitter augmentation (``face_track.jitter_box``) is *not* baked into
   the shards: it needs the full frame, and ``inference.train`` has no augmentation stage, so
   the stored crop is exactly the live framing (see docs/experiments.md).
2. **Audio.** The take's audio blocks are laid on their sample timeline (``first_sample``);
   missing samples (dropped blocks, overflows) are zeros and remembered. The frame's host time
   (mid-exposure, through its clock segment's final model: ``SessionReader.take_frames``,
   not the online log time, which is a quarter of a millisecond off in a device session's
   first seconds) maps to a fractional sample index through the take's fitted audio clock
   model (``sync.clock.audio_sample_index``), never ``index / fps``; the log-mel
   window around it (``features.extract_window``) is stored raw, 21 x 40 (the causal window is
   rows 0..10). A frame whose window leaves the take or touches missing samples is left out.
   With ``context="causal"`` frames near the take's end whose *future* frames are missing are
   kept, their rows 11..20 filled with the log floor: such a dataset trains causal models only.
3. **Targets** from the labels sidecar ``<take>.labels.mcap`` (``fitting.labels``), matched by
   the frame's log time (unique in the take; its sequence number must agree: it repeats
   after a camera reset, so it is no key): 52 blendshapes in ARKit order (the network's heads split them into
   ``fitting.arkit.SPEECH_INDICES`` (31) and ``OTHER_INDICES`` (21)), head pose, landmarks
   converted from RGB pixels to crop-normalised coordinates ``(p - box_origin) / box_side``.
   A frame whose label is untrusted is kept with ``valid = 0`` (the losses mask it, the clip
   stays whole for the temporal terms); a frame with no label at all breaks the clip.
   ``targets="truth"`` takes the labels from a sim take's ``<take>.truth.npz`` instead, via
   :func:`truth_to_labels` (source ``"sim-truth"``), written into the dataset folder: for
   tests and for experiments that must not depend on the labeller's accuracy.

Each take becomes one part of the dataset (``shards.PartWriter``: its own WebDataset tar
shards, written to a temporary folder and renamed when complete), so takes build in parallel:
one Ray task per take with ``ray`` set (``avrig dataset build --ray``, see docs/cluster.md),
else one after the other here. The index is merged at the end (``shards.merge_parts``).
A row's ``frame`` is the frame's number on the take's frame grid (``TakeFrames.frame``: the
sequence number in a take without a camera reset), so it is unique in the take and a clip
never spans a reset. Per row it also holds, beside the shards' fields, ``t_host_ns`` (the
frame's log time: its key in the take and its labels), ``audio_sample``
(fractional, on the take's audio timeline), ``audio_s`` (seconds from audio sample 0 in host
time, through the fitted rate: the time base of the truth's phones) and ``bilabial`` (the frame
shows a /p b m/ phone, each shifted by its own lip lead from the truth, see
:func:`bilabial_frames`; false without phones).
``DS/dataset.json`` holds the build config, the subject split and per take its condition,
lead, counts of frames kept and dropped by reason, and the node and version that built it.
Utterances (the shards' ``utterance`` field) come from the phones too: runs of phones between
pauses longer than ``UTTERANCE_PAUSE_S``; -1 outside speech or without phones.

Subject split: ``holdout`` names the held-out subjects; otherwise ``shards.split_subjects``
holds out a deterministic fraction. ``avrig train`` reads the split from ``dataset.json``.
"""

from __future__ import annotations

import functools
import json
import math
import os
import shutil
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from capture.errors import AvrigError, ConfigError
from fitting.arkit import OTHER_INDICES, SPEECH_INDICES
from inference.face_track import FaceTrackConfig
from inference.features import (
    CONTEXT_FRAMES,
    HOP_SAMPLES,
    LOG_FLOOR,
    N_MELS,
    SAMPLE_RATE_HZ,
    WIN_SAMPLES,
    log_mel,
    window_bounds,
)
from inference.shards import (
    CROP_PX,
    N_LANDMARKS,
    PartWriter,
    made_by,
    merge_parts,
    part_name,
    split_subjects,
)

DATASET_FORMAT = "avrig.dataset"
DATASET_VERSION = 2
CONTEXTS = ("both", "causal")
TARGETS = ("labels", "truth")
BILABIALS = ("p", "b", "m")
PAUSE_LABELS = ("pau", "sil", "#", "h#")
UTTERANCE_PAUSE_S = 0.3  # a pause at least this long separates two utterances
DEFAULT_LEAD_MS = 80.0  # the sim's default speech.lead_ms (lips lead the sound)
TRUTH_SOURCE = "sim-truth"


class DatasetError(AvrigError):
    """A take cannot become training data (no audio, no labels, no face, ...)."""


@dataclass(frozen=True)
class DatasetConfig:
    """One dataset build.

    Attributes:
        takes: take files (``DIR/SUBJECT/TAKE.mcap``).
        out_dir: the dataset folder (must not hold shards yet).
        context: "both" (21-frame windows; trains causal and non-causal models) or "causal"
            (11 frames needed; keeps frames up to the take's end).
        targets: "labels" (``<take>.labels.mcap``) or "truth" (a sim take's truth sidecar).
        holdout: held-out subject names; empty: ``holdout_fraction`` of the subjects.
        holdout_fraction, split_seed: the deterministic split when ``holdout`` is empty.
        lead_ms: lips-lead-sound shift for the /p b m/ frames of takes whose truth has no
            per-phone leads (``phone_lead_s``, recorded since 17 Dec); None: the take's sim
            config ``speech.lead_ms`` when it can be read, else ``DEFAULT_LEAD_MS``.
        apply_av_offset: shift each take's audio by its measured A/V offset (``av_offset``
            in the take's labels, from ``avrig label``), so a frame's window is the sound
            its lips made; a take without a reliable measurement is an error.
        face: the tracker config (keep the live default unless live inference uses another).
        frames_per_shard: rows per shard file.
        progress: a tqdm bar over frames.
        ray: None builds here, take after take; else the address of a Ray cluster
            ("auto": the one ``ray start`` made on this machine, or ``RAY_ADDRESS``): one task
            per take. ``out_dir`` must then be a folder every node sees.

    Raises:
        ConfigError: for an unknown context/targets, no takes, or a fraction out of range.
    """

    takes: tuple[Path, ...]
    out_dir: Path
    context: str = "both"
    targets: str = "labels"
    holdout: tuple[str, ...] = ()
    holdout_fraction: float = 0.34
    split_seed: int = 0
    lead_ms: float | None = None
    apply_av_offset: bool = False
    face: FaceTrackConfig = field(default_factory=FaceTrackConfig)
    frames_per_shard: int = 4096
    progress: bool = True
    ray: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "takes", tuple(Path(t) for t in self.takes))
        object.__setattr__(self, "out_dir", Path(self.out_dir))
        object.__setattr__(self, "holdout", tuple(self.holdout))
        if not self.takes:
            raise ConfigError("no takes given", hint="Pass one or more DIR/SUBJECT/TAKE.mcap.")
        if self.context not in CONTEXTS:
            raise ConfigError(f"context must be one of {CONTEXTS}, got {self.context!r}")
        if self.targets not in TARGETS:
            raise ConfigError(f"targets must be one of {TARGETS}, got {self.targets!r}")
        if not 0.0 <= self.holdout_fraction < 1.0:
            raise ConfigError(f"holdout_fraction must be in [0, 1), got {self.holdout_fraction}")
        if self.lead_ms is not None and not -50.0 <= self.lead_ms <= 300.0:
            raise ConfigError(f"lead_ms must be within -50..300, got {self.lead_ms}")


@dataclass(frozen=True)
class TakeStats:
    """What one take gave: frames kept, and frames left out by reason."""

    path: str
    subject: str
    take: str
    condition: str
    lead_ms: float
    rgb_frames: int
    kept: int
    untrusted: int
    no_face: int
    no_label: int
    audio_outside: int
    audio_missing: int
    clips: int
    utterances: int
    made_by: dict[str, str] = field(default_factory=dict)
    audio_shift_ms: float = 0.0  # the A/V offset applied (apply_av_offset)

    @property
    def face_found_frac(self) -> float:
        return 1.0 - self.no_face / self.rgb_frames if self.rgb_frames else 0.0


@dataclass(frozen=True)
class DatasetSummary:
    """The result of :func:`build_dataset`."""

    out_dir: Path
    n_frames: int
    train_subjects: tuple[str, ...]
    held_out_subjects: tuple[str, ...]
    takes: tuple[TakeStats, ...]


# ---- sim truth -> labels ------------------------------------------------------------------


def truth_path(take: Path | str) -> Path:
    """``DIR/S/T.mcap`` -> ``DIR/S/T.truth.npz`` (the sim's ground-truth sidecar)."""
    p = Path(take)
    return p.with_name(p.name.removesuffix(".mcap") + ".truth.npz")


def load_truth(path: Path | str) -> dict[str, Any]:
    """A truth sidecar as a dict of arrays (``np.load`` without pickle).

    Raises:
        DatasetError: if the file is missing.
    """
    p = Path(path)
    if not p.is_file():
        raise DatasetError(
            f"No sim truth sidecar at {p}.",
            hint="--targets truth works for sim takes only; for others label the take "
            "(`avrig label TAKE`) and use --targets labels.",
        )
    with np.load(p, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def truth_rows(truth: dict[str, Any]) -> dict[tuple[int, int], int]:
    """The truth's row of each RGB frame, keyed as labels name frames: ``(segment, seq)``.

    A frame's clock segment is its device session (``rgb_session``) and its sequence number
    the device's (``rgb_device_seq``, which starts again after a camera reset); a truth file
    without them has one session numbered as the grid. Frames never exposed (session < 0)
    have no key.
    """
    n = len(truth["rgb_seq"])
    session = truth.get("rgb_session", np.zeros(n, np.int64)).tolist()
    device_seq = truth.get("rgb_device_seq", truth["rgb_seq"]).tolist()
    return {
        (int(a), int(b)): i for i, (a, b) in enumerate(zip(session, device_seq, strict=True))
        if a >= 0
    }  # fmt: skip


def truth_to_labels(
    truth: Path | str,
    out_path: Path | str,
    frame_times_ns: dict[tuple[int, int], int] | None = None,
) -> Path:
    """Write a labels sidecar from a sim truth file, every frame trusted, source "sim-truth".

    ``frame_times_ns`` maps the take's RGB frames, ``(clock segment, sequence number)``, to
    their log times, the time labels are stamped with (the truth's device sessions are the
    take's segments: ``rgb_session``, ``rgb_device_seq``; a truth file without them has one
    session numbered as the grid); without it the true render times are used. Frames the
    sim dropped in transport or never exposed (the camera was down) get no label.

    Raises:
        DatasetError: if the truth file is missing.
    """
    from fitting.labels import FrameLabel, LabelsWriter

    t = load_truth(truth)
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    dropped = t.get("rgb_dropped", np.zeros(len(t["rgb_seq"]), bool))
    writer = LabelsWriter(out, {"source": TRUTH_SOURCE, "truth": str(truth)})
    try:
        for key, i in truth_rows(t).items():  # in row order; never-exposed frames have none
            if dropped[i]:
                continue
            if frame_times_ns is not None and key not in frame_times_ns:
                continue
            t_ns = frame_times_ns[key] if frame_times_ns is not None else int(t["rgb_t_true_ns"][i])
            writer.write(
                FrameLabel(
                    t_host_ns=int(t_ns),
                    rgb_seq=int(key[1]),
                    rgb_segment=int(key[0]),
                    blendshapes=t["blendshapes"][i].astype(np.float32),
                    head_pose=t["head_pose"][i].astype(np.float64),
                    landmarks_px=t["landmarks_2d"][i].astype(np.float64),
                    trusted=True,
                    source=TRUTH_SOURCE,
                )
            )
    except BaseException:
        writer.abort()
        raise
    return writer.close()


# ---- phones: utterances and bilabial closures ----------------------------------------------


def utterance_spans(
    phones: Sequence[tuple[float, float, str]], pause_s: float = UTTERANCE_PAUSE_S
) -> list[tuple[float, float]]:
    """(start_s, end_s) of each utterance: runs of phones between pauses >= ``pause_s``."""
    spans: list[tuple[float, float]] = []
    cur: list[float] | None = None
    for s, e, label in phones:
        is_pause = str(label) in PAUSE_LABELS
        if is_pause and e - s >= pause_s:
            if cur is not None:
                spans.append((cur[0], cur[1]))
                cur = None
            continue
        if is_pause:
            continue
        if cur is None:
            cur = [float(s), float(e)]
        else:
            cur[1] = float(e)
    if cur is not None:
        spans.append((cur[0], cur[1]))
    return spans


def utterance_of(
    times_s: npt.ArrayLike, spans: Sequence[tuple[float, float]]
) -> npt.NDArray[np.int32]:
    """Utterance number of each time (seconds from audio sample 0), -1 outside them."""
    t = np.asarray(times_s, np.float64)
    out = np.full(t.shape, -1, np.int32)
    for i, (s, e) in enumerate(spans):
        out[(t >= s) & (t < e)] = i
    return out


def bilabial_frames(
    times_s: npt.ArrayLike,
    phones: Sequence[tuple[float, float, str]],
    lead_s: float | npt.ArrayLike,
) -> npt.NDArray[np.bool_]:
    """Whether each video time (seconds from audio sample 0) shows a /p b m/ phone.

    The lips lead the sound: the mouth shape of a phone appears ``lead_s`` before the phone
    is heard, so a video frame at ``t`` shows phone ``k`` when ``t + lead_s[k]`` falls in it.
    ``lead_s`` is one lead for every phone, or one per phone (a sim take's truth records how
    far the lips led each, ``phone_lead_s``: the lead depends on the phone and its context).
    Evaluation counts a closure frame where this holds *and* the true lips are closed
    (``inference.evaluate.lips_closed``), which leaves out the ramps into and out of it.
    """
    t = np.asarray(times_s, np.float64)
    leads = np.broadcast_to(np.asarray(lead_s, np.float64), (len(phones),))
    out = np.zeros(t.shape, bool)
    for (s, e, label), lead in zip(phones, leads, strict=True):
        if str(label) in BILABIALS:
            out |= (t + lead >= s) & (t + lead < e)
    return out


def _phone_leads_s(truth: dict[str, Any], n_phones: int, lead_ms: float) -> npt.NDArray[np.float64]:
    """Each phone's lip lead: the truth's own (``phone_lead_s``) where the take has it, else
    the one ``lead_ms`` (takes recorded before the truth kept it)."""
    lead = truth.get("phone_lead_s")
    if lead is not None and np.shape(lead) == (n_phones,):
        return np.asarray(lead, np.float64)
    return np.full(n_phones, lead_ms / 1000.0)


def _phones_list(truth: dict[str, Any]) -> list[tuple[float, float, str]]:
    ph = truth.get("phones")
    if ph is None:
        return []
    return [(float(p["start_s"]), float(p["end_s"]), str(p["label"])) for p in ph]


# ---- one take ------------------------------------------------------------------------------


@dataclass
class _TakeAudio:
    samples: npt.NDArray[np.int16]
    present: npt.NDArray[np.bool_]  # per sample: recorded (not a gap)


def _read_audio(reader: Any, path: Path) -> _TakeAudio:
    from capture.messages import AudioBlock

    blocks: list[AudioBlock] = []
    for _t, block in reader.take_audio().blocks:  # one timeline across a reopened microphone
        assert isinstance(block, AudioBlock)
        blocks.append(block)
    if not blocks:
        raise DatasetError(
            f"{path} has no audio.",
            hint="The network needs the take's audio: record with a microphone (check "
            "`avrig inspect TAKE` shows an /audio stream).",
        )
    rates = {b.rate_hz for b in blocks}
    if rates != {SAMPLE_RATE_HZ}:
        raise DatasetError(
            f"{path} has audio at {sorted(rates)} Hz; the features need {SAMPLE_RATE_HZ} Hz.",
            hint="Record at 16 kHz (the microphone's default mode).",
        )
    n = max(b.first_sample + b.n_samples for b in blocks)
    samples = np.zeros(n, np.int16)
    present = np.zeros(n, bool)
    for b in blocks:
        samples[b.first_sample : b.first_sample + b.n_samples] = b.samples
        present[b.first_sample : b.first_sample + b.n_samples] = True
    return _TakeAudio(samples, present)


def _condition(info: Any) -> str:
    for d in info.devices:
        if isinstance(d, dict):
            c = (d.get("details") or {}).get("condition")
            if c:
                return str(c)
    return "real" if info.backend != "sim" else "clean"


def _take_lead_ms(info: Any, override: float | None) -> float:
    """The lead from the sim config the take names (read as TOML; ``sim/`` is not imported)."""
    if override is not None:
        return override
    p = info.session.get("sim_config", "")
    if p and Path(p).is_file():
        try:
            data = tomllib.loads(Path(p).read_text())
            return float(data.get("speech", {}).get("lead_ms", DEFAULT_LEAD_MS))
        except (tomllib.TOMLDecodeError, OSError, ValueError):
            pass
    return DEFAULT_LEAD_MS


def av_shift_ns(take: Path) -> int:
    """The take's measured A/V offset (``av_offset.audio_late_ms`` in its labels' metadata)
    in ns: how much later than its frame a frame's sound lies on the audio timeline.

    Raises:
        DatasetError: no labels, or no reliable measurement (too few release/burst pairs,
            or a reading marked uncertain).
    """
    from fitting.av_offset import AvOffset
    from fitting.labels import labels_path, read_labels

    lp = labels_path(take)
    if not lp.is_file():
        raise DatasetError(f"{take} has no labels, so no measured A/V offset.",
                           hint="Run `avrig label TAKE` first, or build without "
                           "--apply-av-offset.")  # fmt: skip
    rec = read_labels(lp).metadata.get("av_offset")
    try:
        av = AvOffset.from_dict(json.loads(rec)) if rec else None
    except ValueError:
        av = None
    if av is None or not av.reliable:  # an uncertain reading moved audio by a guess
        why = av.note if av is not None else "no measurement in its labels"
        raise DatasetError(f"{take}: no reliable A/V offset to apply ({why}).",
                           hint="Relabel it (`avrig label --force TAKE`) or leave it out; "
                           "--apply-av-offset needs takes with clear /p/ and /b/ releases "
                           "in them.")  # fmt: skip
    return round(av.audio_late_ms * 1e6)


class _Rows:
    """Per-frame arrays of the clip being collected."""

    def __init__(self) -> None:
        self.cols: dict[str, list[Any]] = {}

    def add(self, **values: Any) -> None:
        for k, v in values.items():
            self.cols.setdefault(k, []).append(v)

    def __len__(self) -> int:
        return len(self.cols.get("frame", []))

    def take(self) -> dict[str, npt.NDArray[Any]]:
        out = {k: np.asarray(v) for k, v in self.cols.items()}
        self.cols = {}
        return out


def _take_key(path: Path) -> str:
    """``SUBJECT/TAKE`` of a take file, as the session metadata names it."""
    from sync.session_reader import SessionReader

    with SessionReader(path) as reader:
        info = reader.info
        return f"{info.subject or path.parent.name}/{info.take or path.name.removesuffix('.mcap')}"


def build_take_part(
    path: Path, cfg: DatasetConfig, tick: Callable[[int, int], None] | None = None
) -> TakeStats:
    """Build one take's part of the dataset (``out_dir/parts/NAME``); safe to retry.

    ``tick(done, total)`` reports RGB frames read. A part finished by an earlier attempt is
    rebuilt (a retried task may not know whether its predecessor got that far).

    Raises:
        DatasetError: see :func:`build_dataset`.
    """
    from sync.session_reader import SessionReader

    with SessionReader(path) as reader:
        total = sum(1 for _ in reader.raw_messages(["/rgb"]))
    done = [0]

    def step(n: int) -> None:
        done[0] += n
        if tick is not None:
            tick(done[0], total)

    return _build_take(path, cfg, step)


def _build_take(path: Path, cfg: DatasetConfig, tick: Callable[[int], None]) -> TakeStats:
    from fitting.labels import labels_path, read_labels
    from inference.face_track import FaceTracker
    from sync.clock import ClockModel, audio_sample_index
    from sync.session_reader import SessionReader

    if not path.is_file():
        raise DatasetError(f"No take at {path}.", hint="Pass DIR/SUBJECT/TAKE.mcap files.")
    with SessionReader(path) as reader:
        info = reader.info
        subject = info.subject or path.parent.name
        take = info.take or path.name.removesuffix(".mcap")
        take_key = f"{subject}/{take}"
        audio = _read_audio(reader, path)
        if "audio" not in info.clocks:
            raise DatasetError(
                f"{path} has no fitted audio clock model (avrig.clocks).",
                hint="The take was not closed properly: run `avrig recover` on it.",
            )
        clock = reader.take_audio().model or ClockModel.from_dict(info.clocks["audio"])
        frames = reader.take_frames("rgb")
        frame_row = frames.by_log_time()
        truth: dict[str, Any] = {}
        tp = truth_path(path)
        if tp.is_file():
            truth = load_truth(tp)
        if cfg.targets == "truth":
            if not truth:
                load_truth(tp)  # raises the explanatory DatasetError
            times = {
                (int(g), int(q)): int(t)
                for g, q, t in zip(frames.segment, frames.seq, frames.log_ns, strict=True)
            }
            lp = truth_to_labels(
                tp, cfg.out_dir / "labels" / subject / f"{take}.labels.mcap", times
            )
        else:
            lp = labels_path(path)
            if not lp.is_file():
                raise DatasetError(
                    f"{path} has no labels ({lp.name} is missing).",
                    hint="Label it first (`avrig label TAKE`), or for a sim take use "
                    "--targets truth.",
                )
        labels = read_labels(lp)
        label_row = labels.row_of()
        lead_ms = _take_lead_ms(info, cfg.lead_ms)
        shift_ns = av_shift_ns(path) if cfg.apply_av_offset else 0
        phones = _phones_list(truth)
        spans = utterance_spans(phones)
        leads_s = _phone_leads_s(truth, len(phones), lead_ms)

        logmel = log_mel(audio.samples)
        # Frames touching a gap: a frame k covers samples [160k, 160k + 400).
        gap = ~audio.present
        gap_frames = np.zeros(logmel.shape[0], bool)
        if gap.any():
            c = np.concatenate([[0], np.cumsum(gap)])
            starts = np.arange(logmel.shape[0]) * HOP_SAMPLES
            gap_frames = (c[np.minimum(starts + WIN_SAMPLES, gap.size)] - c[starts]) > 0
        gap_cum = np.concatenate([[0], np.cumsum(gap_frames)])
        # Phones are in seconds from audio sample 0 in host time: the fitted rate converts.
        host_rate_hz = clock.rate_hz
        need = "causal" if cfg.context == "causal" else "noncausal"

        stats = dict(rgb_frames=0, kept=0, untrusted=0, no_face=0, no_label=0,
                     audio_outside=0, audio_missing=0, clips=0)  # fmt: skip
        rows = _Rows()
        prev_frame: int | None = None
        writer = PartWriter(cfg.out_dir / "parts", subject, take_key, cfg.frames_per_shard)

        def flush() -> None:
            if len(rows) == 0:
                return
            r = rows.take()
            writer.append_clip(
                crop=r["crop"],
                logmel=r["logmel"],
                blendshapes=r["blendshapes"],
                head_pose=r["head_pose"],
                landmarks=r["landmarks"],
                valid=r["valid"],
                frame=r["frame"],
                utterance=r["utterance"],
                t_host_ns=r["t_host_ns"],
                audio_sample=r["audio_sample"],
                audio_s=r["audio_s"],
                bilabial=r["bilabial"],
            )
            stats["clips"] += 1

        try:
            with FaceTracker(cfg.face) as tracker:
                from capture.messages import VideoFrame

                for rec in reader.messages(["/rgb"]):
                    frame = rec.message
                    assert isinstance(frame, VideoFrame)
                    stats["rgb_frames"] += 1
                    tick(1)
                    fi = frame_row[rec.t_host_ns]
                    number = int(frames.frame[fi])
                    # The tracker sees every frame, kept or not, as it would live.
                    track = tracker.update(frame.bgr(), rec.t_host_ns)
                    if prev_frame is not None and number != prev_frame + 1:
                        flush()
                    prev_frame = number
                    reason = None
                    li = label_row.get(rec.t_host_ns)
                    if li is not None and int(labels.rgb_seq[li]) != frame.stamp.seq:
                        raise DatasetError(
                            f"{lp.name} labels the frame at log time {rec.t_host_ns} as "
                            f"sequence {int(labels.rgb_seq[li])}, but {path.name} has "
                            f"{frame.stamp.seq} there: the labels are of another take.",
                            hint="Relabel the take (`avrig label --force TAKE`).",
                        )
                    t_frame = int(frames.t_host_ns[fi])
                    s = audio_sample_index(clock, t_frame + shift_ns)
                    first, stop = window_bounds(s, need)
                    if not track.found or track.crop is None or track.box is None:
                        reason = "no_face"
                    elif li is None:
                        reason = "no_label"
                    elif first < 0 or stop > logmel.shape[0]:
                        reason = "audio_outside"
                    elif gap_cum[stop] - gap_cum[first] > 0:
                        reason = "audio_missing"
                    if reason is not None:
                        stats[reason] += 1
                        flush()
                        continue
                    assert li is not None and track.box is not None
                    window = np.full((CONTEXT_FRAMES["noncausal"], N_MELS), math.log(LOG_FLOOR))
                    have = logmel[first : min(first + CONTEXT_FRAMES["noncausal"], logmel.shape[0])]
                    window[: have.shape[0]] = have
                    x0, y0, x1, _ = track.box
                    side = x1 - x0
                    lm = (labels.landmarks_px[li] - np.array([x0, y0])) / side
                    trusted = bool(labels.trusted[li])
                    stats["untrusted"] += int(not trusted)
                    t_s = s / host_rate_hz
                    rows.add(
                        crop=track.crop,
                        logmel=window.astype(np.float16),
                        blendshapes=labels.blendshapes[li],
                        head_pose=labels.head_pose[li].astype(np.float32),
                        landmarks=lm.astype(np.float32),
                        valid=np.uint8(7 if trusted else 0),
                        frame=number,
                        utterance=int(utterance_of([t_s], spans)[0]),
                        t_host_ns=rec.t_host_ns,
                        audio_sample=s,
                        audio_s=t_s,
                        bilabial=bool(bilabial_frames([t_s], phones, leads_s)[0])
                        if phones
                        else False,
                    )
                    stats["kept"] += 1
                flush()
            if stats["rgb_frames"] == 0:
                raise DatasetError(f"{path} has no RGB frames.", hint="Check `avrig inspect TAKE`.")
            if stats["no_face"] == stats["rgb_frames"]:
                raise DatasetError(
                    f"No face found in any of the {stats['rgb_frames']} frames of {path}.",
                    hint="Check the framing (`avrig export TAKE` to look at it): the face should "
                    "be frontal, lit and at least ~120 px tall.",
                )
            result = TakeStats(
                path=str(path),
                subject=subject,
                take=take_key,
                condition=_condition(info),
                lead_ms=lead_ms,
                utterances=len(spans),
                audio_shift_ms=shift_ns / 1e6,
                made_by=made_by(),
                **stats,
            )
            writer.info["stats"] = dict(vars(result))
        except BaseException:
            writer.abort()
            raise
        writer.close()
    return result


def _for_workers(cfg: DatasetConfig) -> DatasetConfig:
    """The config as a task sees it: absolute paths (workers start in other folders)."""
    import dataclasses

    return dataclasses.replace(
        cfg, takes=tuple(p.resolve() for p in cfg.takes), out_dir=cfg.out_dir.resolve(),
        progress=False,
    )  # fmt: skip


def _build_task(path: Path, progress: Callable[[int, int], None], cfg: DatasetConfig) -> TakeStats:
    return build_take_part(path, cfg, progress)


def build_dataset(cfg: DatasetConfig) -> DatasetSummary:
    """Build one part per take (here, or one Ray task each), merge the index, ``dataset.json``.

    Raises:
        DatasetError: a take without audio, labels, RGB frames or any face found.
        ConfigError: an output folder that already holds shards; held-out subjects not in
            the takes; no Ray cluster at ``cfg.ray``.
        MissingBackend: ``cfg.ray`` set without Ray installed.
    """
    from fitting.cluster import ClusterConfig, Task, run_tasks
    from fitting.labels import labels_path

    out = cfg.out_dir
    if (out / "index.json").exists():
        raise ConfigError(f"{out} already holds a dataset.", hint="Choose an empty --out folder.")
    # The cheap checks first, so a missing file does not surface after an hour of tracking.
    for p in cfg.takes:
        if not p.is_file():
            raise DatasetError(f"No take at {p}.", hint="Pass DIR/SUBJECT/TAKE.mcap files.")
        if cfg.targets == "labels" and not labels_path(p).is_file():
            raise DatasetError(
                f"{p} has no labels ({labels_path(p).name} is missing).",
                hint="Label it first (`avrig label TAKE`), or for a sim take use --targets truth.",
            )
        if cfg.targets == "truth":
            load_truth(truth_path(p))  # raises the explanatory error when it is missing
    names = [part_name(_take_key(p)) for p in cfg.takes]
    if len(set(names)) != len(names):
        raise ConfigError("a take is given twice", hint="Pass each take once.")
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    # One task per take: the tracker runs single-threaded, the take's audio and log-mel
    # are held whole (about 10x the file's audio share; the file size bounds it).
    tasks = [Task(p.resolve(), num_cpus=1.0, memory_bytes=800_000_000 + 4 * p.stat().st_size)
             for p in cfg.takes]  # fmt: skip
    cluster = ClusterConfig(address=cfg.ray, desc="dataset", unit="frame", progress=cfg.progress)
    try:
        stats: list[TakeStats] = run_tasks(
            functools.partial(_build_task, cfg=_for_workers(cfg)), tasks, cluster
        )
        merge_parts(out, names)
    except BaseException:
        # Leave nothing that looks like a dataset.
        if created:
            shutil.rmtree(out, ignore_errors=True)
        else:
            (out / "index.json").unlink(missing_ok=True)
        raise
    subjects = sorted({s.subject for s in stats})
    if cfg.holdout:
        unknown = sorted(set(cfg.holdout) - set(subjects))
        if unknown:
            raise ConfigError(
                f"held-out subjects {unknown} are not among the takes' subjects {subjects}.",
                hint="Check --holdout.",
            )
        held = sorted(cfg.holdout)
        train_s = [s for s in subjects if s not in held]
    else:
        train_s, held = split_subjects(subjects, cfg.holdout_fraction, cfg.split_seed)
    n = sum(s.kept for s in stats)
    meta = {
        "format": DATASET_FORMAT,
        "version": DATASET_VERSION,
        "context": cfg.context,
        "targets": cfg.targets,
        "crop_px": CROP_PX,
        "n_landmarks": N_LANDMARKS,
        "landmarks": "crop-normalised: (p_px - box_origin_px) / box_side_px",
        "augmentation": "none stored (the live tracker's crop as it is)",
        "face_track": {k: str(v) for k, v in vars(cfg.face).items()},
        "speech_indices": list(SPEECH_INDICES),
        "other_indices": list(OTHER_INDICES),
        "split": {
            "train": train_s,
            "held_out": held,
            "seed": cfg.split_seed,
            "fraction": None if cfg.holdout else cfg.holdout_fraction,
        },
        "n_frames": n,
        "takes": [dict(vars(s)) for s in stats],
        "built_with": "ray" if cfg.ray else "local",
        "merged_by": made_by(),
    }
    tmp = out / "dataset.json.tmp"
    tmp.write_text(json.dumps(meta, indent=1))
    os.replace(tmp, out / "dataset.json")
    return DatasetSummary(out, n, tuple(train_s), tuple(held), tuple(stats))


def read_dataset_meta(data_dir: Path | str) -> dict[str, Any]:
    """``DS/dataset.json`` (split, takes, conditions).

    Raises:
        ConfigError: if it is missing or of another format.
    """
    p = Path(data_dir) / "dataset.json"
    if not p.is_file():
        raise ConfigError(
            f"No dataset.json in {data_dir}.",
            hint="Build the data with `avrig dataset build` (synthetic shards have none).",
        )
    meta: dict[str, Any] = json.loads(p.read_text())
    if meta.get("format") != DATASET_FORMAT or meta.get("version") != DATASET_VERSION:
        raise ConfigError(f"{p} is not {DATASET_FORMAT} v{DATASET_VERSION}.", hint="Rebuild it.")
    return meta
