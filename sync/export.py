"""Reviewing a take: what it holds (``avrig inspect``) and an MP4 of it (``avrig export``).

:func:`inspect_take` adds to the reader's summary what a reviewer asks first: how much of the
take's time span each stream covers (a camera that started late, a microphone that dropped
out), the loss accounting and the clock models, as one JSON-able report.

:func:`export_mp4` writes H.264 video with the audio aligned by the clock model.

The MP4 has one timeline, starting (time 0) at the host time of the take's first RGB frame:

* **Video** is constant frame rate (the take's RGB rate, 60 fps from an OAK-D), each
  recorded frame placed in the slot nearest its host time (mid-exposure, through its clock
  segment's final model, ``SessionReader.take_frames``, as the audio is; not the online log
  time): ``slot = round((t_host - t0) * fps)``. A slot no frame falls into (a dropped frame) repeats
  the previous frame; two frames in one slot (never with a fitted clock) keep the first.
  Constant rate was chosen over variable rate because every player, editor and ``ffmpeg``
  filter handles it, and the placement error is at most half a frame (8.3 ms at 60 fps).
  The JPEGs go to ``ffmpeg`` as they were recorded (an ``image2pipe`` MJPEG stream, no
  decoding here).
* **Audio** is placed by host time: sample ``k`` of the recorded timeline is at
  ``model.to_host(k)`` through the take's fitted audio clock model (``avrig.clocks``), so
  the microphone's drift is taken out (it is resampled onto the host clock at the nominal
  rate). A take whose microphone was reopened has one model per session
  (``avrig.segments``): each block goes through its own session's model, and the outage
  between them is silence. Without a usable model (none stored, a clock reset during the take, or one that
  disagrees with the recorded times) each block is placed at its ``/audio`` log time, which
  is the host time of its first sample as mapped while recording. Audio before the first
  video frame is trimmed, a late start is padded with silence, and samples lost in the
  take (gaps, overflows) are silence.

``ffmpeg`` (the Debian binary) does the encoding; it is found on ``PATH``.
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from capture.errors import AvrigError, ConfigError, MissingBackend
from capture.messages import NS_PER_S, AudioBlock, VideoFrame
from sync.clock import ClockModel, ClockSegment, segment_at
from sync.session_reader import SessionReader, SessionTruncatedWarning
from sync.session_schema import TOPIC_AUDIO, TOPIC_DEPTH, TOPIC_RGB, SessionFormatError

AudioSource = Literal["clock_model", "log_times", "none"]

_MODEL_AGREEMENT_NS = 20_000_000
"""A stored audio model is used only if it maps blocks within this of their log times
(median): further off means it belongs to another epoch or the file was edited."""


class ExportError(AvrigError):
    """``ffmpeg`` failed to write the MP4."""


@dataclass(frozen=True, slots=True)
class ExportConfig:
    """How a take is exported.

    Attributes:
        fps: output frame rate; ``None`` takes the take's RGB rate (rounded to a whole
            number when within 1% of one).
        crf: x264 quality (0-51, lower is better; 18-23 is visually lossless to good).
        preset: x264 speed preset.
        audio_bitrate_kbps: AAC bit rate.
        overwrite: replace an existing output file.
        ffmpeg: the ffmpeg executable (a name on ``PATH`` or a path).
    """

    fps: float | None = None
    crf: int = 20
    preset: str = "veryfast"
    audio_bitrate_kbps: int = 128
    overwrite: bool = False
    ffmpeg: str = "ffmpeg"

    def __post_init__(self) -> None:
        if self.fps is not None and not 1.0 <= self.fps <= 240.0:
            raise ConfigError(f"fps must be in 1..240, got {self.fps}", hint="Use e.g. 60.")
        if not 0 <= self.crf <= 51:
            raise ConfigError(f"crf must be in 0..51, got {self.crf}", hint="Use 18-23.")
        if not 16 <= self.audio_bitrate_kbps <= 512:
            raise ConfigError(
                f"audio_bitrate_kbps must be in 16..512, got {self.audio_bitrate_kbps}",
                hint="Use 128.",
            )


@dataclass(frozen=True, slots=True)
class ExportResult:
    """What :func:`export_mp4` wrote.

    Attributes:
        path: the MP4.
        t0_host_ns: host time of MP4 time 0 (the first RGB frame).
        fps: the video frame rate.
        frames_in: RGB frames read from the take.
        frames_out: video frames written (slots).
        repeated: slots filled with the previous frame (dropped frames).
        collisions: frames that fell into an already filled slot (not shown).
        max_placement_error_ns: largest distance between a shown frame's host time and its slot.
        audio_source: how audio was placed (``clock_model``, ``log_times``, or ``none``).
        audio_start_s: MP4 time of the first recorded audio sample (negative: trimmed).
        audio_missing_s: silence put in for samples the take lacks inside its audio span.
        duration_s: length of the MP4.
    """

    path: Path
    t0_host_ns: int
    fps: float
    frames_in: int
    frames_out: int
    repeated: int
    collisions: int
    max_placement_error_ns: int
    audio_source: AudioSource
    audio_start_s: float
    audio_missing_s: float
    duration_s: float


def coverage_s(times_ns: npt.NDArray[np.int64]) -> tuple[float, float]:
    """(seconds covered, median period in s) of a frame stream: each frame covers the time
    to the next one, up to 1.5 median periods (a longer step is a gap), the last one a
    median period."""
    if times_ns.size < 2:
        return 0.0, 0.0
    steps = np.diff(times_ns).astype(np.float64)
    period = float(np.median(steps))
    covered = float(np.sum(np.minimum(steps, 1.5 * period))) + period
    return covered / NS_PER_S, period / NS_PER_S


def inspect_take(path: str | os.PathLike[str]) -> dict[str, Any]:
    """What ``avrig inspect`` reports about a take, as a JSON-able dict.

    Keys: ``path``, ``complete`` (false: the file lost its end; run ``avrig recover``),
    ``file_bytes``, ``chunks``, ``session`` (the ``avrig.session`` record), ``span`` (first and
    last host ns over all streams, and seconds), ``streams`` (per topic: count, duration,
    rate, sequence gaps, the largest step, and ``coverage``: the share of the span the stream
    covers), ``loss`` (``avrig.loss``) and ``clocks`` (``avrig.clocks``, with drift in ppm).

    Raises:
        SessionFormatError: not a readable take. FileNotFoundError.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SessionTruncatedWarning)
        reader = SessionReader(path)
    with reader:
        summary = reader.summary()
        times: dict[str, list[int]] = {TOPIC_RGB: [], TOPIC_DEPTH: []}
        for _, channel, msg in reader.raw_messages([TOPIC_RGB, TOPIC_DEPTH]):
            times[channel.topic].append(msg.log_time)
    info = summary.info
    media = [s for t, s in summary.streams.items() if t in (TOPIC_RGB, TOPIC_DEPTH, TOPIC_AUDIO)]
    lo = min((s.first_ns for s in media), default=0)
    hi = max((s.last_ns for s in media), default=0)
    span_s = (hi - lo) / NS_PER_S
    streams: dict[str, Any] = {}
    for topic, s in summary.streams.items():
        entry: dict[str, Any] = {
            "count": s.count,
            "first_ns": s.first_ns,
            "last_ns": s.last_ns,
            "duration_s": s.duration_s,
            "rate_hz": s.rate_hz,
            "seq_gaps": s.seq_gaps,
            "max_step_ms": s.max_gap_ns / 1e6,
        }
        if topic in times:
            covered, period = coverage_s(np.array(times[topic], np.int64))
            entry["coverage"] = min(covered / span_s, 1.0) if span_s > 0 else 0.0
            entry["median_period_ms"] = period * 1e3
            entry["start_offset_s"] = (s.first_ns - lo) / NS_PER_S
        if topic == TOPIC_AUDIO:
            rate = s.sample_rate_hz
            entry.update(
                samples=s.samples,
                sample_rate_hz=rate,
                sample_gaps=s.sample_gaps,
                overflows=s.overflows,
                coverage=min(s.samples / rate / span_s, 1.0) if rate > 0 and span_s > 0 else 0.0,
                start_offset_s=(s.first_ns - lo) / NS_PER_S,
            )
        segs = info.segments.get(topic.lstrip("/"), [])
        if len(segs) > 1:
            # a device that was reopened: rates over its sessions, not across the gaps
            inside_s = sum((g.t_last_host_ns - g.t_first_host_ns) / NS_PER_S for g in segs)
            if inside_s > 0:
                entry["rate_hz"] = (s.count - len(segs)) / inside_s
            if topic == TOPIC_AUDIO:
                n = sum(g.n_messages for g in segs)
                rate = sum(g.model.rate_hz * g.n_messages for g in segs) / n
                entry["sample_rate_hz"] = rate
                if span_s > 0:
                    entry["coverage"] = min(s.samples / rate / span_s, 1.0)
        streams[topic] = entry
    return {
        "path": str(info.path),
        "complete": info.complete,
        "file_bytes": summary.file_bytes,
        "chunks": summary.chunks,
        "max_chunk_span_s": summary.max_chunk_span_ns / NS_PER_S,
        "session": dict(info.session),
        "span": {"first_ns": lo, "last_ns": hi, "seconds": span_s},
        "streams": streams,
        "loss": info.loss,
        "clocks": info.clocks,
        "segments": {
            stream: [_segment_summary(seg) for seg in segs]
            for stream, segs in info.segments.items()
        },
        "gaps": list(info.gaps),
    }


def _segment_summary(seg: ClockSegment) -> dict[str, Any]:
    m = seg.model
    return {
        "index": seg.index,
        "began": seg.began,
        "first_ns": seg.t_first_host_ns,
        "last_ns": seg.t_last_host_ns,
        "seconds": (seg.t_last_host_ns - seg.t_first_host_ns) / NS_PER_S,
        "messages": seg.n_messages,
        "drift_ppm": m.drift_ppm,
        "source": m.source,
        "host_jitter_ns": m.host_jitter_ns,
    }


def find_ffmpeg(name: str = "ffmpeg") -> str:
    """The path of the ffmpeg binary.

    Raises:
        MissingBackend: it is not installed.
    """
    path = shutil.which(name)
    if path is None:
        raise MissingBackend(
            "ffmpeg",
            hint="Install it (Debian/Ubuntu: `sudo apt-get install ffmpeg`) and run again.",
        )
    return path


def _take_fps(times_ns: npt.NDArray[np.int64]) -> float:
    steps = np.diff(times_ns)
    steps = steps[steps > 0]
    if steps.size == 0:
        return 30.0
    fps = NS_PER_S / float(np.median(steps))
    whole = round(fps)
    return float(whole) if whole > 0 and abs(fps - whole) <= 0.01 * whole else round(fps, 3)


def place_frames(
    times_ns: npt.NDArray[np.int64], fps: float
) -> tuple[npt.NDArray[np.int64], int, int, int]:
    """How many output slots each frame fills on the constant-rate grid from ``times_ns[0]``.

    Returns ``(repeat, collisions, max_error_ns, n_slots)``: frame ``i`` is written
    ``repeat[i]`` times in a row (0: it shared a slot with an earlier frame and is skipped;
    more than 1: the slots after it had no frame of their own).
    """
    n = len(times_ns)
    repeat = np.zeros(n, np.int64)
    if n == 0:
        return repeat, 0, 0, 0
    rel = (times_ns - times_ns[0]).astype(np.float64)
    slots = np.rint(rel * fps / NS_PER_S).astype(np.int64)
    first_in_slot = np.ones(n, bool)
    # frames are in host-time order, so a repeated slot is one equal to its predecessor's
    first_in_slot[1:] = slots[1:] > slots[:-1]
    shown = np.flatnonzero(first_in_slot)
    n_slots = int(slots[-1]) + 1
    ends = np.append(slots[shown[1:]], n_slots)
    repeat[shown] = ends - slots[shown]
    err = np.abs(rel[shown] - slots[shown] * (NS_PER_S / fps))
    return repeat, int(n - shown.size), int(err.max()), n_slots


def _audio_model(info_clocks: dict[str, Any], loss: dict[str, Any]) -> ClockModel | None:
    d = info_clocks.get("audio")
    if not isinstance(d, dict):
        return None
    try:
        model = ClockModel.from_dict(d)
    except (ValueError, TypeError):
        return None
    if model.unit != "sample":
        return None
    audio_loss = loss.get("audio")
    if isinstance(audio_loss, dict) and int(audio_loss.get("clock_resets", 0) or 0) > 0:
        return None  # the model covers only the last epoch
    return model


def _audio_segments(info: Any) -> list[ClockSegment] | ClockModel | None:
    """The audio's clock segments (one model per microphone session), or the one model of a
    take without segments, or None."""
    segs = info.segments.get("audio")
    if segs and all(s.model.unit == "sample" for s in segs):
        return list(segs)
    return _audio_model(info.clocks, info.loss)


def audio_track(
    blocks: list[tuple[int, AudioBlock]],
    model: ClockModel | list[ClockSegment] | None,
    t0_host_ns: int,
    n_out: int,
) -> tuple[npt.NDArray[np.int16], AudioSource, float, float]:
    """The audio resampled onto the output timeline: ``n_out`` samples at the recorded
    nominal rate, output sample ``m`` at host time ``t0_host_ns + m / rate``.

    ``blocks`` are ``(log_time_ns, block)`` in order; ``model`` is one clock model, or the
    take's audio segments (each block through the model of the session its log time falls
    in). Returns the samples, how they were placed, the MP4 time of the first recorded
    sample, and the seconds of silence put in for samples the take lacks.
    """
    if not blocks or n_out <= 0:
        return np.zeros(max(n_out, 0), np.int16), "none", 0.0, 0.0
    rate = blocks[0][1].rate_hz
    firsts = np.array([b.first_sample for _, b in blocks], np.int64)
    logs = np.array([t for t, _ in blocks], np.int64)
    source: AudioSource = "log_times"
    ns_per_sample = NS_PER_S / rate
    host_starts = logs
    per_block: npt.NDArray[np.float64] | None = None
    if isinstance(model, list):
        segs = [segment_at(model, int(t)) for t in logs]
        mapped = np.array([s.model.to_host(int(f)) for s, f in zip(segs, firsts, strict=True)])
        if float(np.median(np.abs(mapped - logs))) <= _MODEL_AGREEMENT_NS:
            source, host_starts = "clock_model", mapped.astype(np.int64)
            per_block = np.array([s.model.ns_per_tick for s in segs], np.float64)
    elif model is not None:
        mapped = np.asarray(model.to_host(firsts), np.int64)
        if float(np.median(np.abs(mapped - logs))) <= _MODEL_AGREEMENT_NS:
            source, ns_per_sample, host_starts = "clock_model", model.ns_per_tick, mapped
    # sample times relative to t0, in float64 ns (exact: far below 2**53 ns, 104 days)
    starts = (host_starts - t0_host_ns).astype(np.float64)
    counts = np.array([b.n_samples for _, b in blocks], np.int64)
    values = np.concatenate([b.samples for _, b in blocks]).astype(np.float64)
    offs = np.arange(values.size, dtype=np.float64) - np.repeat(
        np.cumsum(counts) - counts, counts
    ).astype(np.float64)
    if per_block is not None:
        ns_per_sample = float(np.median(per_block))
        t = np.repeat(starts, counts) + offs * np.repeat(per_block, counts)
    else:
        t = np.repeat(starts, counts) + offs * ns_per_sample
    # A hole between blocks (lost samples) must be silence, not a straight line across it:
    # pin zeros one sample inside each side of every hole.
    step = np.diff(t)
    holes = np.flatnonzero(step > 1.5 * ns_per_sample)
    if not bool(np.all(step > 0)):
        keep = np.concatenate([[True], step > 0])
        t, values = t[keep], values[keep]
        step = np.diff(t)
        holes = np.flatnonzero(step > 1.5 * ns_per_sample)
    missing_s = float(np.sum(step[holes] - ns_per_sample)) / NS_PER_S if holes.size else 0.0
    if holes.size:
        t_in = np.concatenate([t[holes] + ns_per_sample, t[holes + 1] - ns_per_sample])
        t = np.concatenate([t, t_in])
        values = np.concatenate([values, np.zeros(t_in.size)])
        order = np.argsort(t, kind="stable")
        t, values = t[order], values[order]
    out_t = np.arange(n_out, dtype=np.float64) * (NS_PER_S / rate)
    out = np.interp(out_t, t, values, left=0.0, right=0.0)
    return (
        np.clip(np.rint(out), -32768, 32767).astype(np.int16),
        source,
        float(t[0]) / NS_PER_S,
        missing_s,
    )


def export_mp4(
    take: str | os.PathLike[str],
    out: str | os.PathLike[str],
    config: ExportConfig | None = None,
) -> ExportResult:
    """Write ``take`` as an MP4 (H.264 + AAC) at ``out``, audio aligned by the clock model.

    Raises:
        MissingBackend: ffmpeg is not installed.
        SessionFormatError: the take is unreadable or has no RGB frames.
        ExportError: the output exists (without ``overwrite``) or ffmpeg failed.
        FileNotFoundError: the take does not exist.
    """
    cfg = config or ExportConfig()
    ffmpeg = find_ffmpeg(cfg.ffmpeg)
    out_path = Path(out)
    if out_path.exists() and not cfg.overwrite:
        raise ExportError(
            f"{out_path} already exists", hint="Choose another --mp4 path or remove the file."
        )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SessionTruncatedWarning)
        reader = SessionReader(take)
    with reader:
        info = reader.info
        # host times through each camera session's final model, in the messages' order
        times = reader.take_frames("rgb").t_host_ns
        if times.size == 0:
            raise SessionFormatError(
                f"{reader.path} has no RGB frames", hint="Only takes with video can be exported."
            )
        fps = cfg.fps if cfg.fps is not None else _take_fps(times)
        repeat, collisions, max_err, n_slots = place_frames(times, fps)
        t0 = int(times[0])
        blocks = [
            (rec.t_host_ns, rec.message)
            for rec in reader.messages([TOPIC_AUDIO])
            if isinstance(rec.message, AudioBlock)
        ]
        rate = blocks[0][1].rate_hz if blocks else 16_000
        n_audio = math.ceil(n_slots / fps * rate)
        samples, source, audio_start_s, missing_s = audio_track(
            blocks, _audio_segments(info), t0, n_audio
        )
        del blocks
        with tempfile.TemporaryDirectory(prefix="avrig-export-") as tmp:
            pcm = Path(tmp) / "audio.s16le"
            samples.astype("<i2").tofile(pcm)
            log = Path(tmp) / "ffmpeg.log"
            cmd = [
                ffmpeg, "-hide_banner", "-nostdin", "-loglevel", "error", "-y",
                "-f", "image2pipe", "-framerate", f"{fps:g}", "-c:v", "mjpeg", "-i", "pipe:0",
                "-f", "s16le", "-ar", str(rate), "-ac", "1", "-i", str(pcm),
                "-map", "0:v:0", "-map", "1:a:0",
                "-c:v", "libx264", "-preset", cfg.preset, "-crf", str(cfg.crf),
                "-pix_fmt", "yuv420p", "-r", f"{fps:g}",
                "-c:a", "aac", "-b:a", f"{cfg.audio_bitrate_kbps}k",
                "-metadata", f"comment=avrig take {info.subject}/{info.take}; "
                f"t=0 is host time {t0} ns (first RGB frame); audio by {source}",
                "-movflags", "+faststart", str(out_path),
            ]  # fmt: skip
            _run_ffmpeg(cmd, log, reader, repeat)
    return ExportResult(
        path=out_path,
        t0_host_ns=t0,
        fps=fps,
        frames_in=int(times.size),
        frames_out=n_slots,
        repeated=int(np.sum(np.maximum(repeat - 1, 0))),
        collisions=collisions,
        max_placement_error_ns=max_err,
        audio_source=source,
        audio_start_s=audio_start_s,
        audio_missing_s=missing_s,
        duration_s=n_slots / fps,
    )


def _run_ffmpeg(
    cmd: list[str], log: Path, reader: SessionReader, repeat: npt.NDArray[np.int64]
) -> None:
    """Run ffmpeg, feeding it each recorded JPEG ``repeat[i]`` times on stdin."""
    with open(log, "wb") as err:
        proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=err)
        assert proc.stdin is not None
        broken = False
        try:
            for i, rec in enumerate(reader.messages([TOPIC_RGB])):
                frame = rec.message
                if repeat[i] == 0 or not isinstance(frame, VideoFrame) or frame.jpeg is None:
                    continue
                try:
                    for _ in range(int(repeat[i])):
                        proc.stdin.write(frame.jpeg)
                except BrokenPipeError:
                    broken = True
                    break
        finally:
            try:
                proc.stdin.close()
            except BrokenPipeError:
                broken = True
            rc = proc.wait()
    if rc != 0 or broken:
        tail = log.read_text(errors="replace").strip().splitlines()[-5:]
        raise ExportError(
            f"ffmpeg failed (exit {rc}): {' | '.join(tail) or 'no message'}",
            hint="Check the output folder is writable and has space; run with -v for details.",
        )
