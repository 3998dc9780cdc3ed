"""Reading a take back: metadata, messages as avrig types, time ranges, summary, recovery.

The reader walks the file's top-level MCAP records itself (mcap's ``records`` classes parse
each one) instead of trusting the summary section, for two reasons:

* A take whose recording was killed, lost power or filled the disk has no summary and no
  footer. Walking the records reads it the same way, up to its last complete chunk, with a
  :class:`SessionTruncatedWarning`; :func:`recover` rewrites it as a proper file.
* A malformed or hostile file must give :class:`SessionFormatError`, never another exception,
  a huge allocation or a hang. Every length field is checked against the bytes really there
  before anything is read or allocated, chunk decompression is bounded by the size the chunk
  declares (itself capped), and every loop advances.

Chunks are found by the walk (cheap: one 9-byte record header per record, no decompression),
so random access by time range decompresses only the chunks that overlap the range.
"""

from __future__ import annotations

import heapq
import io
import json
import math
import mmap
import os
import struct
import warnings
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import numpy as np
import numpy.typing as npt

from capture.messages import (
    NS_PER_S,
    AudioBlock,
    CameraCalibration,
    DepthFrame,
    Stamp,
    VideoFrame,
)
from sync.clock import ClockModel, ClockSegment, segment_at
from sync.session_schema import (
    AUDIO_ENCODING,
    META_CLOCKS,
    META_LOSS,
    META_SEGMENTS,
    META_SESSION,
    TOPIC_AUDIO,
    TOPIC_CALIBRATION,
    TOPIC_DEPTH,
    TOPIC_RGB,
    TOPIC_SCHEMAS,
    SessionFormatError,
    message_class,
)

MAGIC = b"\x89MCAP0\r\n"
MAX_CHUNK_BYTES = 256 * 2**20
"""Largest uncompressed chunk the reader accepts (avrig writes at most ~16 MiB)."""

_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 1, 2, 3, 4, 5, 6
_OP_DATA_END, _OP_METADATA = 0x0F, 0x0C
_RECORD_HEAD = 9  # opcode (1) + length (8)
_FOOTER_LEN = 20
_HINT_DAMAGED = (
    "The file is damaged. `avrig recover FILE` rewrites what can be read into a proper file."
)


class SessionTruncatedWarning(UserWarning):
    """The take has no footer (recording interrupted); it is read up to its last complete
    chunk."""


Message = VideoFrame | DepthFrame | AudioBlock | CameraCalibration


@dataclass(frozen=True, slots=True)
class Recorded:
    """One message of a take with the host time it was recorded at (MCAP log_time)."""

    topic: str
    t_host_ns: int
    message: Message


@dataclass(frozen=True, slots=True)
class TakeAudio:
    """A take's audio blocks on one sample timeline (:meth:`SessionReader.take_audio`).

    ``blocks`` are ``(log_time_ns, block)`` in order, ``first_sample`` on the take's
    timeline; ``model`` maps that timeline to host ns (None: the take has no audio clock);
    ``offsets`` is what was added to each microphone session's ``first_sample``.
    """

    blocks: list[tuple[int, AudioBlock]]
    model: ClockModel | None
    offsets: tuple[int, ...]


_MODEL_AGREEMENT_NS = 20_000_000
"""A segment's model times a frame only if it maps it within this of its log time: further
off, the frame is of another clock epoch (a take written before segments, whose one model
covers only the last epoch) or the file was edited."""


@dataclass(frozen=True, slots=True)
class TakeFrames:
    """A take's video frames of one stream (``rgb`` or ``depth``), in recorded order, each
    with what identifies it and the best host time the take knows
    (:meth:`SessionReader.take_frames`).

    A frame is identified in the take by its **log time** (``log_ns``, the MCAP log_time:
    unique per stream, and the time its labels are stamped with in the sidecar) or by
    ``(segment, seq)``; the sequence number alone is not unique once a camera reset (its
    numbering starts again at 0 in the next segment).

    Attributes:
        stream: ``rgb`` or ``depth``.
        log_ns: MCAP log time: the online host time the recorder wrote.
        segment: the clock segment (device session) of each frame, 0 in a take without.
        seq: the device's sequence number (repeats across segments).
        t_device_ns: the device's timestamp (MCAP publish_time).
        t_host_ns: host ns through the frame's segment's final clock model: within a tenth
            of a millisecond where the online ``log_ns`` can be off by a quarter in a
            session's first seconds (docs/sync.md); the log time where the take has no
            usable model for the frame (``by_model`` false).
        frame: the frame's number on the take's frame grid: ``seq`` in segment 0, a later
            segment's numbers moved to where its frames fall after the first segment's at
            the first segment's frame rate (the outage a hole, never an overlap), so
            numbers are unique, increase, and step by 1 between consecutive frames of a
            session.
        by_model: whether ``t_host_ns`` came from the segment's model (else the log time).
    """

    stream: str
    log_ns: npt.NDArray[np.int64]
    segment: npt.NDArray[np.int64]
    seq: npt.NDArray[np.int64]
    t_device_ns: npt.NDArray[np.int64]
    t_host_ns: npt.NDArray[np.int64]
    frame: npt.NDArray[np.int64]
    by_model: npt.NDArray[np.bool_]

    def __len__(self) -> int:
        return int(self.log_ns.shape[0])

    def by_log_time(self) -> dict[int, int]:
        """Row of each frame by its log time."""
        return {int(t): i for i, t in enumerate(self.log_ns.tolist())}


def _frame_numbers(
    segment: npt.NDArray[np.int64], seq: npt.NDArray[np.int64], t_ns: npt.NDArray[np.int64]
) -> npt.NDArray[np.int64]:
    """Frame numbers on the take's grid (:attr:`TakeFrames.frame`). A run is a segment, or
    within one a stretch whose sequence numbers increase (a take written before segments
    whose camera reset numbers again from 0 in the same segment)."""
    if len(seq) == 0:
        return seq.copy()
    run = np.cumsum(np.concatenate([[0], (np.diff(segment) != 0) | (np.diff(seq) <= 0)]))
    frame = seq.copy()
    first = run == 0
    s0, t0 = seq[first], t_ns[first]
    period = (t0[-1] - t0[0]) / (s0[-1] - s0[0]) if len(s0) > 1 and s0[-1] > s0[0] else 0.0
    end = int(s0.max())
    for k in range(1, int(run[-1]) + 1):
        sel = run == k
        lo = int(np.argmax(sel))
        at = round(s0[0] + (t_ns[lo] - t0[0]) / period) if period > 0 else end + 1
        offset = max(at, end + 1) - int(seq[lo])
        frame[sel] = seq[sel] + offset
        end = int(frame[sel].max())
    return frame


@dataclass(frozen=True, slots=True)
class SessionInfo:
    """A take's metadata records, decoded.

    ``session`` is the raw ``avrig.session`` string map; ``devices`` is its ``devices``
    entry parsed from JSON. ``clocks`` and ``loss`` map stream names to the JSON values of
    the last ``avrig.clocks`` / ``avrig.loss`` records. ``complete`` is false for a file
    without a footer (read up to its last complete chunk).
    """

    path: Path
    session: dict[str, str]
    devices: list[Any]
    clocks: dict[str, Any]
    loss: dict[str, Any]
    calibration: CameraCalibration | None
    complete: bool
    segments: dict[str, list[ClockSegment]] = field(default_factory=dict)
    gaps: list[dict[str, Any]] = field(default_factory=list)

    def clock_segments(self, stream: str) -> list[ClockSegment]:
        """``stream``'s clock segments (one per device session, take order). A take written
        before segments existed has one, spanning the take, from ``avrig.clocks``.

        Raises:
            SessionFormatError: the take has no clock model for ``stream``.
        """
        segs = self.segments.get(stream)
        if segs:
            return segs
        d = self.clocks.get(stream)
        if not isinstance(d, dict):
            raise SessionFormatError(
                f"{self.path} has no clock model for {stream} (avrig.clocks).",
                hint="Run `avrig recover` on the take, or re-record it.",
            )
        try:
            model = ClockModel.from_dict(d)
        except ValueError as e:
            raise SessionFormatError(
                f"{self.path}: the {stream} clock model is unreadable: {e}",
                hint="Run `avrig recover` on the take.",
            ) from None
        lo, hi = -(2**63), 2**63 - 1
        return [ClockSegment(stream, 0, model, lo, hi, lo, hi, 0, "start")]

    def to_host(self, stream: str, tick: int, t_log_ns: int) -> int:
        """Host ns of a recorded message's ``tick`` (device ns, or first sample for audio)
        through the final model of the session it was recorded in (found by its log time):
        the best time the take knows, better than the online ``log_time`` in a session's
        first seconds.

        Raises:
            SessionFormatError: no clock model for ``stream``.
        """
        return int(segment_at(self.clock_segments(stream), t_log_ns).model.to_host(int(tick)))

    @property
    def subject(self) -> str:
        return self.session.get("subject", "")

    @property
    def take(self) -> str:
        return self.session.get("take", "")

    @property
    def backend(self) -> str:
        return self.session.get("backend", "")


@dataclass(slots=True)
class StreamSummary:
    """Counts and times of one topic, from the messages themselves."""

    topic: str
    count: int = 0
    first_ns: int = 0
    last_ns: int = 0
    seq_gaps: int = 0
    """Sequence numbers missing between consecutive messages (frames or blocks lost)."""
    max_gap_ns: int = 0
    """Largest step in host time between consecutive messages."""
    samples: int = 0
    sample_gaps: int = 0
    """Audio samples missing (first_sample jumps ahead of the previous block's end)."""
    overflows: int = 0

    @property
    def duration_s(self) -> float:
        return (self.last_ns - self.first_ns) / NS_PER_S if self.count > 1 else 0.0

    @property
    def rate_hz(self) -> float:
        """Messages per second of host time (for audio: blocks; see ``sample_rate_hz``)."""
        d = self.duration_s
        return (self.count - 1) / d if d > 0 else 0.0

    @property
    def sample_rate_hz(self) -> float:
        """Audio samples per second of host time between the first and last block starts."""
        d = self.duration_s
        return 0.0 if d <= 0 else (self.samples - self._last_block) / d

    _last_block: int = 0


@dataclass(frozen=True, slots=True)
class TakeSummary:
    """What ``avrig inspect`` prints about a take."""

    info: SessionInfo
    streams: dict[str, StreamSummary]
    chunks: int
    max_chunk_span_ns: int
    file_bytes: int

    def format(self) -> str:
        i = self.info
        lines = [
            f"{i.path}  ({self.file_bytes / 2**20:.1f} MiB, {self.chunks} chunks"
            f"{'' if i.complete else ', TRUNCATED: run `avrig recover`'})",
            f"subject {i.subject}  take {i.take}  backend {i.backend}  "
            f"avrig {i.session.get('software_version', '?')}  started {i.session.get('started_utc', '?')}",
        ]
        for s in self.streams.values():
            line = (
                f"  {s.topic:<13} {s.count:>7} msgs  {s.duration_s:8.2f} s  {s.rate_hz:8.2f} Hz"
                f"  seq gaps {s.seq_gaps}  max step {s.max_gap_ns / 1e6:.1f} ms"
            )
            if s.topic == TOPIC_AUDIO:
                line += (
                    f"  {s.samples} samples ({s.sample_rate_hz:.1f} Hz)  sample gaps "
                    f"{s.sample_gaps}  overflows {s.overflows}"
                )
            lines.append(line)
        for name, value in i.loss.items():
            lines.append(f"  loss {name}: {json.dumps(value, sort_keys=True)}")
        return "\n".join(lines)


# -- strict record parsing --------------------------------------------------------------------


class _ShortRead(Exception):
    pass


class _StrictBytes(io.BytesIO):
    """A BytesIO whose reads return exactly what was asked or raise: a record field whose
    length points past its record is an error, not a silently short value."""

    def read(self, n: int | None = -1, /) -> bytes:
        if n is None or n < 0:
            raise _ShortRead("negative length")
        data = super().read(n)
        if len(data) != n:
            raise _ShortRead(f"field wants {n} bytes, {len(data)} left in the record")
        return data


def _parse(kind: Any, body: bytes, *args: Any) -> Any:
    from mcap.data_stream import ReadDataStream

    try:
        return kind.read(ReadDataStream(_StrictBytes(body)), *args)
    except (_ShortRead, struct.error, UnicodeDecodeError, ValueError, EOFError) as e:
        raise SessionFormatError(
            f"malformed {kind.__name__} record ({e})", hint=_HINT_DAMAGED
        ) from e
    except Exception as e:  # mcap's EndOfFile and friends
        from mcap.exceptions import McapError

        if isinstance(e, McapError):
            raise SessionFormatError(
                f"malformed {kind.__name__} record ({e})", hint=_HINT_DAMAGED
            ) from e
        raise


@dataclass(frozen=True, slots=True)
class _ChunkRef:
    index: int
    offset: int  # of the record's opcode byte
    end: int  # one past the record
    start_ns: int
    end_ns: int
    uncompressed_size: int
    uncompressed_crc: int
    compression: str
    data_offset: int
    data_len: int


@dataclass(slots=True)
class _Scan:
    chunks: list[_ChunkRef] = field(default_factory=list)
    metadata: list[tuple[str, dict[str, str]]] = field(default_factory=list)
    schemas: dict[int, Any] = field(default_factory=dict)
    channels: dict[int, Any] = field(default_factory=dict)
    complete: bool = False
    valid_end: int = 8  # one past the last complete record of the data section
    stop_reason: str = ""


def _u64(buf: Any, pos: int) -> int:
    return int(struct.unpack_from("<Q", buf, pos)[0])


def _scan(mm: Any, size: int) -> _Scan:
    """Walk the top-level records; stop at the end of data, a footer, or the first record
    that is incomplete or unreadable (the tail of an interrupted recording)."""
    from mcap.records import Channel, Footer, Header, Metadata, Schema

    if size < len(MAGIC) or mm[: len(MAGIC)] != MAGIC:
        raise SessionFormatError(
            "not an MCAP file (bad magic bytes)",
            hint="avrig takes are .mcap files written by `avrig record`.",
        )
    scan = _Scan()
    pos = len(MAGIC)
    first = True
    in_summary = False
    while True:
        if size - pos < _RECORD_HEAD:
            scan.stop_reason = "file ends inside a record header"
            break
        opcode = mm[pos]
        length = _u64(mm, pos + 1)
        body_at = pos + _RECORD_HEAD
        if length > size - body_at:
            scan.stop_reason = f"record at byte {pos} is cut off (wants {length} bytes)"
            break
        if opcode == 0:
            scan.stop_reason = f"zero bytes at byte {pos} (unwritten tail)"
            break
        end = body_at + length
        if first:
            if opcode != _OP_HEADER:
                raise SessionFormatError(
                    "MCAP file does not start with a header record", hint=_HINT_DAMAGED
                )
            _parse(Header, bytes(mm[body_at:end]))
            first = False
        elif opcode == _OP_CHUNK and not in_summary:
            scan.chunks.append(_chunk_ref(mm, len(scan.chunks), pos, body_at, end))
        elif opcode == _OP_METADATA and not in_summary:
            md = _parse(Metadata, bytes(mm[body_at:end]))
            scan.metadata.append((md.name, md.metadata))
        elif opcode == _OP_SCHEMA:
            s = _parse(Schema, bytes(mm[body_at:end]))
            scan.schemas[s.id] = s
        elif opcode == _OP_CHANNEL:
            c = _parse(Channel, bytes(mm[body_at:end]))
            scan.channels[c.id] = c
        elif opcode == _OP_DATA_END:
            in_summary = True
        elif opcode == _OP_FOOTER:
            if length < _FOOTER_LEN:
                raise SessionFormatError("footer record too short", hint=_HINT_DAMAGED)
            _parse(Footer, bytes(mm[body_at:end]))
            if bytes(mm[end : end + len(MAGIC)]) == MAGIC:
                scan.complete = True
            else:
                scan.stop_reason = "footer is not followed by the closing magic"
            break
        # other records (message indexes, statistics, chunk indexes ...) are not needed
        pos = end
        if not in_summary:
            scan.valid_end = pos
    if first:
        raise SessionFormatError(
            "MCAP file has no complete header record", hint="The file is empty or cut off."
        )
    return scan


def _chunk_ref(mm: Any, index: int, pos: int, body_at: int, end: int) -> _ChunkRef:
    # message_start(8) message_end(8) uncompressed_size(8) crc(4) compression(str) records(8+n)
    if end - body_at < 8 + 8 + 8 + 4 + 4 + 8:
        raise SessionFormatError(f"chunk at byte {pos} is too short", hint=_HINT_DAMAGED)
    start_ns, end_ns, usize = struct.unpack_from("<QQQ", mm, body_at)
    crc, clen = struct.unpack_from("<II", mm, body_at + 24)
    at = body_at + 32
    if clen > 16 or at + clen + 8 > end:
        raise SessionFormatError(f"chunk at byte {pos}: bad compression name", hint=_HINT_DAMAGED)
    try:
        compression = bytes(mm[at : at + clen]).decode("ascii")
    except UnicodeDecodeError as e:
        raise SessionFormatError(
            f"chunk at byte {pos}: bad compression name", hint=_HINT_DAMAGED
        ) from e
    at += clen
    data_len = _u64(mm, at)
    at += 8
    if data_len > end - at:
        raise SessionFormatError(
            f"chunk at byte {pos}: data length {data_len} past the record", hint=_HINT_DAMAGED
        )
    return _ChunkRef(index, pos, end, start_ns, end_ns, usize, crc, compression, at, data_len)


def _decompress(ref: _ChunkRef, data: bytes) -> bytes:
    if ref.uncompressed_size > MAX_CHUNK_BYTES:
        raise SessionFormatError(
            f"chunk {ref.index} claims {ref.uncompressed_size} bytes uncompressed "
            f"(more than {MAX_CHUNK_BYTES})",
            hint=_HINT_DAMAGED,
        )
    if ref.compression == "":
        out = data
    elif ref.compression == "zstd":
        import zstandard

        try:
            declared = zstandard.frame_content_size(data)
            if declared >= 0:
                # the frame states its size: one allocation, of a size checked above
                if declared != ref.uncompressed_size:
                    raise SessionFormatError(
                        f"chunk {ref.index}: zstd frame holds {declared} bytes, the chunk "
                        f"declares {ref.uncompressed_size}",
                        hint=_HINT_DAMAGED,
                    )
                out = zstandard.ZstdDecompressor().decompress(data)
                if len(out) != ref.uncompressed_size:
                    raise SessionFormatError(
                        f"chunk {ref.index} decompresses to {len(out)} bytes", hint=_HINT_DAMAGED
                    )
                return out
            reader = zstandard.ZstdDecompressor().stream_reader(io.BytesIO(data))
            parts: list[bytes] = []
            got = 0
            while got <= ref.uncompressed_size:
                piece = reader.read(min(ref.uncompressed_size + 1 - got, 1 << 20))
                if not piece:
                    break
                parts.append(piece)
                got += len(piece)
            out = b"".join(parts)
        except zstandard.ZstdError as e:
            raise SessionFormatError(
                f"chunk {ref.index} does not decompress ({e})", hint=_HINT_DAMAGED
            ) from e
    else:
        raise SessionFormatError(
            f"chunk {ref.index} uses compression {ref.compression!r}; avrig reads zstd only",
            hint="Convert the file with `mcap convert` or re-record it.",
        )
    if len(out) != ref.uncompressed_size:
        raise SessionFormatError(
            f"chunk {ref.index} decompresses to {len(out)} bytes, not the "
            f"{ref.uncompressed_size} it declares",
            hint=_HINT_DAMAGED,
        )
    return out


def _chunk_records(mm: Any, ref: _ChunkRef, validate_crc: bool) -> Iterator[Any]:
    """Schema, Channel and Message records inside one chunk, in file order."""
    from mcap.records import Channel, Message, Schema

    data = _decompress(ref, bytes(mm[ref.data_offset : ref.data_offset + ref.data_len]))
    if validate_crc and ref.uncompressed_crc and zlib.crc32(data) != ref.uncompressed_crc:
        raise SessionFormatError(f"chunk {ref.index} fails its CRC check", hint=_HINT_DAMAGED)
    pos, size = 0, len(data)
    while pos < size:
        if size - pos < _RECORD_HEAD:
            raise SessionFormatError(f"chunk {ref.index} ends inside a record", hint=_HINT_DAMAGED)
        opcode = data[pos]
        length = _u64(data, pos + 1)
        body_at = pos + _RECORD_HEAD
        if length > size - body_at:
            raise SessionFormatError(
                f"chunk {ref.index}: record length {length} past the chunk", hint=_HINT_DAMAGED
            )
        body = data[body_at : body_at + length]
        if opcode == _OP_MESSAGE:
            if length < 22:
                raise SessionFormatError(
                    f"chunk {ref.index}: message record too short", hint=_HINT_DAMAGED
                )
            yield _parse(Message, body, length)
        elif opcode == _OP_CHANNEL:
            yield _parse(Channel, body)
        elif opcode == _OP_SCHEMA:
            yield _parse(Schema, body)
        pos = body_at + length


# -- decoding into avrig types ------------------------------------------------------------------


def _int_meta(channel: Any, key: str) -> int:
    try:
        v = int(channel.metadata[key])
    except (KeyError, ValueError) as e:
        raise SessionFormatError(
            f"channel {channel.topic} lacks a valid {key!r} entry", hint=_HINT_DAMAGED
        ) from e
    if v <= 0 or v > 1 << 16:
        raise SessionFormatError(f"channel {channel.topic}: {key} {v} out of range")
    return v


def _decode(topic: str, schema: Any, channel: Any, msg: Any) -> Message:
    from google.protobuf.message import DecodeError

    expected = TOPIC_SCHEMAS.get(topic)
    if schema is None or schema.name != expected:
        raise SessionFormatError(
            f"topic {topic} has schema {getattr(schema, 'name', None)!r}, expected {expected!r}",
            hint="This file was not written by avrig (or by an incompatible version).",
        )
    try:
        pb = message_class(schema.name).FromString(msg.data)
    except (DecodeError, RuntimeError, ValueError) as e:
        raise SessionFormatError(
            f"{topic} message at {msg.log_time} ns does not decode ({e})", hint=_HINT_DAMAGED
        ) from e
    stamp = Stamp(
        t_device_ns=msg.publish_time,
        seq=msg.sequence,
        clock_id=channel.metadata.get("clock_id", ""),
        t_arrival_ns=msg.log_time,
        t_host_ns=msg.log_time,
    )
    if topic == TOPIC_RGB:
        w, h = _int_meta(channel, "width"), _int_meta(channel, "height")
        return VideoFrame(stamp=stamp, width=w, height=h, jpeg=bytes(pb.data))
    if topic == TOPIC_DEPTH:
        w, h = int(pb.width), int(pb.height)
        if pb.encoding != "16UC1" or w <= 0 or h <= 0 or pb.step != 2 * w:
            raise SessionFormatError(
                f"depth frame {msg.sequence}: {pb.encoding} {w}x{h} step {pb.step}, "
                "expected 16UC1 with step 2*width",
                hint=_HINT_DAMAGED,
            )
        if len(pb.data) != 2 * w * h:
            raise SessionFormatError(
                f"depth frame {msg.sequence}: {len(pb.data)} bytes for {w}x{h}", hint=_HINT_DAMAGED
            )
        depth = np.frombuffer(pb.data, dtype="<u2").reshape(h, w).astype(np.uint16, copy=False)
        registered = channel.metadata.get("registered", "true") == "true"
        return DepthFrame(stamp=stamp, depth_mm=depth, registered=registered)
    if topic == TOPIC_AUDIO:
        if pb.encoding not in ("", AUDIO_ENCODING) or len(pb.samples) % 2 or pb.rate_hz <= 0:
            raise SessionFormatError(
                f"audio block {msg.sequence}: encoding {pb.encoding!r}, {len(pb.samples)} "
                f"bytes, {pb.rate_hz} Hz",
                hint=_HINT_DAMAGED,
            )
        samples = np.frombuffer(pb.samples, dtype="<i2").astype(np.int16, copy=False)
        return AudioBlock(
            stamp=stamp,
            samples=samples,
            rate_hz=int(pb.rate_hz),
            first_sample=int(pb.first_sample),
            overflow=bool(pb.overflow),
        )
    if topic == TOPIC_CALIBRATION:
        k = list(pb.K)
        if len(k) != 9 or not all(math.isfinite(x) for x in k) or pb.width <= 0:
            raise SessionFormatError("calibration K is not a finite 3x3 matrix", hint=_HINT_DAMAGED)
        return CameraCalibration(
            width=int(pb.width),
            height=int(pb.height),
            fx=k[0],
            fy=k[4],
            cx=k[2],
            cy=k[5],
            distortion=tuple(pb.D),
            distortion_model=pb.distortion_model or "plumb_bob",
        )
    raise SessionFormatError(f"unknown topic {topic!r}")  # pragma: no cover - guarded above


def _json_map(values: dict[str, str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in values.items():
        try:
            out[k] = json.loads(v)
        except (ValueError, RecursionError):  # a hostile file may nest deeply
            out[k] = v
    return out


def _segments(path: Path, values: dict[str, str]) -> dict[str, list[ClockSegment]]:
    """``avrig.segments`` decoded (the ``gaps`` entry aside).

    Raises:
        SessionFormatError: a segment entry is malformed.
    """
    out: dict[str, list[ClockSegment]] = {}
    for stream, entries in _json_map(values).items():
        if stream == "gaps":
            continue
        try:
            if not isinstance(entries, list):
                raise ValueError("not a list")
            out[stream] = sorted(
                (ClockSegment.from_dict(e) for e in entries), key=lambda s: s.index
            )
        except (ValueError, TypeError, AttributeError) as e:
            raise SessionFormatError(
                f"{path}: {META_SEGMENTS} entry {stream!r} is malformed: {e}",
                hint="Run `avrig recover` on the take, or read it with its clocks only.",
            ) from None
    return out


# -- the reader -------------------------------------------------------------------------------


class SessionReader:
    """Reads one take (see ``docs/session_format.md``).

    ``info`` holds the metadata; :meth:`messages` yields :class:`Recorded` messages in host
    time order, optionally only some topics and a time range ``[start_ns, end_ns)``;
    :meth:`summary` counts streams for ``avrig inspect``.

    A file without a footer (interrupted recording) is read up to its last complete chunk,
    with a :class:`SessionTruncatedWarning`.

    Raises (from the constructor and every method): SessionFormatError for a file that is
    not an avrig take or is damaged; FileNotFoundError if ``path`` does not exist.
    """

    def __init__(self, path: str | os.PathLike[str], *, validate_crcs: bool = True) -> None:
        self.path = Path(path)
        self.validate_crcs = validate_crcs
        self._file = open(self.path, "rb")
        try:
            self._size = os.fstat(self._file.fileno()).st_size
            if self._size == 0:
                raise SessionFormatError(f"{self.path} is empty", hint="Nothing was recorded.")
            self._mm: Any = mmap.mmap(self._file.fileno(), 0, access=mmap.ACCESS_READ)
            self._scan = _scan(self._mm, self._size)
        except BaseException:
            self.close()
            raise
        self._channels_complete = self._scan.complete
        if not self._scan.complete:
            warnings.warn(
                f"{self.path} has no footer ({self._scan.stop_reason}); reading its "
                f"{len(self._scan.chunks)} complete chunks. Run `avrig recover` to rewrite it.",
                SessionTruncatedWarning,
                stacklevel=2,
            )
        self._info: SessionInfo | None = None
        self._take_audio: TakeAudio | None = None

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        mm = getattr(self, "_mm", None)
        if mm is not None:
            mm.close()
            self._mm = None
        self._file.close()

    @property
    def complete(self) -> bool:
        """True when the file has its footer (it was closed properly)."""
        return self._scan.complete

    @property
    def chunk_count(self) -> int:
        return len(self._scan.chunks)

    @property
    def info(self) -> SessionInfo:
        if self._info is None:
            session: dict[str, str] = {}
            clocks: dict[str, str] = {}
            loss: dict[str, str] = {}
            seg_map: dict[str, str] = {}
            for name, values in self._scan.metadata:
                if name == META_SESSION and not session:
                    session = dict(values)
                elif name == META_SEGMENTS:
                    seg_map = dict(values)
                elif name == META_CLOCKS:
                    clocks = dict(values)
                elif name == META_LOSS:
                    loss = dict(values)
            if not session:
                raise SessionFormatError(
                    f"{self.path} has no {META_SESSION} metadata record",
                    hint="This MCAP file was not written by `avrig record`.",
                )
            try:
                devices = json.loads(session.get("devices", "[]"))
            except (ValueError, RecursionError):
                devices = [session["devices"]]
            cal = None
            for rec in self.messages([TOPIC_CALIBRATION]):
                assert isinstance(rec.message, CameraCalibration)
                cal = rec.message
                break
            self._info = SessionInfo(
                path=self.path,
                session=session,
                devices=devices if isinstance(devices, list) else [devices],
                clocks=_json_map(clocks),
                loss=_json_map(loss),
                calibration=cal,
                complete=self.complete,
                segments=_segments(self.path, seg_map),
                gaps=[g for g in _json_map(seg_map).get("gaps", []) if isinstance(g, dict)],
            )
        return self._info

    def topics(self) -> list[str]:
        """Topics with a channel in the file."""
        self._load_channels()
        return sorted({c.topic for c in self._scan.channels.values()})

    def time_range_ns(self) -> tuple[int, int]:
        """First and last message log time (host ns) over all chunks, from chunk headers."""
        if not self._scan.chunks:
            return (0, 0)
        return (
            min(c.start_ns for c in self._scan.chunks),
            max(c.end_ns for c in self._scan.chunks),
        )

    def raw_messages(
        self,
        topics: Iterable[str] | None = None,
        start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> Iterator[tuple[Any, Any, Any]]:
        """(schema, channel, mcap Message) in log-time order, undecoded."""
        wanted = set(topics) if topics is not None else None
        self._load_channels()
        chunks = sorted(
            (
                c
                for c in self._scan.chunks
                if (start_ns is None or c.end_ns >= start_ns)
                and (end_ns is None or c.start_ns < end_ns)
            ),
            key=lambda c: (c.start_ns, c.index),
        )
        heap: list[tuple[int, int, int, Any]] = []
        i = 0
        while i < len(chunks) or heap:
            if heap and (i == len(chunks) or heap[0][0] < chunks[i].start_ns):
                yield heapq.heappop(heap)[3]
                continue
            ref = chunks[i]
            i += 1
            for n, rec in enumerate(self._records_of(ref)):
                if not hasattr(rec, "log_time"):
                    continue
                if start_ns is not None and rec.log_time < start_ns:
                    continue
                if end_ns is not None and rec.log_time >= end_ns:
                    continue
                channel = self._scan.channels.get(rec.channel_id)
                if channel is None:
                    raise SessionFormatError(
                        f"message on unknown channel {rec.channel_id}", hint=_HINT_DAMAGED
                    )
                if wanted is not None and channel.topic not in wanted:
                    continue
                schema = self._scan.schemas.get(channel.schema_id)
                heapq.heappush(heap, (rec.log_time, ref.index, n, (schema, channel, rec)))

    def messages(
        self,
        topics: Iterable[str] | None = None,
        start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> Iterator[Recorded]:
        """Messages decoded into avrig types, in host-time order.

        Video frames come back with their JPEG (``frame.bgr()`` decodes it); every stamp has
        the recorded device time, sequence number and clock id, and the recorded host time
        as both ``t_host_ns`` and ``t_arrival_ns``.
        """
        for schema, channel, msg in self.raw_messages(topics, start_ns, end_ns):
            if channel.topic not in TOPIC_SCHEMAS:
                continue  # another tool's topic: not ours to decode
            yield Recorded(
                channel.topic, msg.log_time, _decode(channel.topic, schema, channel, msg)
            )

    def take_frames(self, stream: str = "rgb") -> TakeFrames:
        """The take's ``rgb`` or ``depth`` frames as a :class:`TakeFrames` index (read
        without decoding an image): their keys, segments, and host times through each
        segment's final clock model. What the labeller, the dataset build and the export
        time frames by, instead of the online log time.

        Raises:
            SessionFormatError: ``stream`` is not a video stream; two frames of the stream
                share a log time (a damaged or edited take).
        """
        topic = {"rgb": TOPIC_RGB, "depth": TOPIC_DEPTH}.get(stream)
        if topic is None:
            raise SessionFormatError(
                f"take_frames reads rgb or depth, not {stream!r}", hint="Use take_audio()."
            )
        rows = [(m.log_time, m.sequence, m.publish_time) for _, _, m in self.raw_messages([topic])]
        a = np.array(rows, np.int64).reshape(-1, 3)
        log_ns, seq, dev = a[:, 0].copy(), a[:, 1].copy(), a[:, 2].copy()
        if len(np.unique(log_ns)) != len(log_ns):
            raise SessionFormatError(
                f"{self.path}: two {stream} frames share a log time, so frames cannot be told "
                "apart",
                hint="The take was edited or damaged; re-record it.",
            )
        try:
            segs = self.info.clock_segments(stream)
        except SessionFormatError:
            segs = []
        segment = np.zeros(len(log_ns), np.int64)
        if len(segs) > 1:
            segment[:] = [segment_at(segs, t).index for t in log_ns.tolist()]
        t_host = log_ns.copy()
        for seg in segs:
            sel = segment == seg.index
            t_host[sel] = np.asarray(seg.model.to_host(dev[sel]), np.int64)
        # a frame its segment's model maps far from its log time is of another clock epoch
        # (a take written before segments: its one model is the last epoch's): log time
        by_model = np.abs(t_host - log_ns) <= _MODEL_AGREEMENT_NS
        t_host = np.where(by_model, t_host, log_ns)
        frame = _frame_numbers(segment, seq, t_host)
        return TakeFrames(stream, log_ns, segment, seq, dev, t_host, frame, by_model)

    def take_audio(self) -> TakeAudio:
        """The take's audio on one sample timeline, for consumers that index audio by
        sample (features, the A/V check) across a microphone that was reopened.

        Each session's ``first_sample`` restarts at 0; here session ``k`` is moved to where
        its sample 0 falls on the first session's sample clock (its host time through its
        own model, back through the first session's model), never overlapping the session
        before: the outage becomes missing samples, not time squeezed out. The timeline maps
        to host time through the first session's model (``model``). A take with one session
        comes back as recorded.

        The placement is exact at each session's start; within a session it drifts by the
        difference of the two sessions' fitted rates (the same microphone: a few ppm, tens
        of microseconds over a minute).
        """
        if self._take_audio is not None:
            return self._take_audio
        self._take_audio = self._read_take_audio()
        return self._take_audio

    def _read_take_audio(self) -> TakeAudio:
        info = self.info
        blocks: list[tuple[int, AudioBlock]] = [
            (rec.t_host_ns, rec.message)
            for rec in self.messages([TOPIC_AUDIO])
            if isinstance(rec.message, AudioBlock)
        ]
        try:
            segs = info.clock_segments("audio")
        except SessionFormatError:
            return TakeAudio(blocks, None, (0,))
        ref = segs[0].model
        if len(segs) == 1:
            return TakeAudio(blocks, ref, (0,))
        offsets = [0]
        ends = [0] * len(segs)
        for t, b in blocks:
            i = segment_at(segs, t).index
            ends[i] = max(ends[i], b.first_sample + b.n_samples)
        for seg in segs[1:]:
            start = round(ref.to_tick(seg.model.to_host(0)))
            offsets.append(max(start, offsets[-1] + ends[seg.index - 1]))
        moved = []
        for t, b in blocks:
            off = offsets[segment_at(segs, t).index]
            moved.append((t, b if off == 0 else replace(b, first_sample=b.first_sample + off)))
        return TakeAudio(moved, ref, tuple(offsets))

    def summary(self) -> TakeSummary:
        """Per-topic counts, durations, rates and gaps, for ``avrig inspect``."""
        audio_cls = message_class(TOPIC_SCHEMAS[TOPIC_AUDIO])
        streams: dict[str, StreamSummary] = {}
        last_seq: dict[str, int] = {}
        next_sample = 0
        for schema, channel, msg in self.raw_messages():
            topic = channel.topic
            s = streams.get(topic)
            if s is None:
                s = streams[topic] = StreamSummary(topic, first_ns=msg.log_time)
            else:
                s.max_gap_ns = max(s.max_gap_ns, msg.log_time - s.last_ns)
                if topic in last_seq and msg.sequence > last_seq[topic] + 1:
                    s.seq_gaps += msg.sequence - last_seq[topic] - 1
            s.count += 1
            s.last_ns = msg.log_time
            last_seq[topic] = msg.sequence
            if topic == TOPIC_AUDIO:
                if schema is None or schema.name != TOPIC_SCHEMAS[TOPIC_AUDIO]:
                    raise SessionFormatError("audio channel has the wrong schema")
                try:
                    pb = audio_cls.FromString(msg.data)
                except Exception as e:
                    raise SessionFormatError(f"audio block does not decode ({e})") from e
                n = len(pb.samples) // 2
                if s.count > 1 and pb.first_sample > next_sample:
                    s.sample_gaps += pb.first_sample - next_sample
                next_sample = pb.first_sample + n
                s.samples += n
                s.overflows += int(pb.overflow)
                s._last_block = n
        spans = [c.end_ns - c.start_ns for c in self._scan.chunks]
        return TakeSummary(
            info=self.info,
            streams=dict(sorted(streams.items())),
            chunks=len(self._scan.chunks),
            max_chunk_span_ns=max(spans, default=0),
            file_bytes=self._size,
        )

    # -- internals ----------------------------------------------------------------------------

    def _records_of(self, ref: _ChunkRef) -> Iterator[Any]:
        mm = self._mm
        if mm is None:
            raise SessionFormatError(f"{self.path} is closed", hint="Open the reader again.")
        try:
            records = list(_chunk_records(mm, ref, self.validate_crcs))
        except ValueError as e:  # the mmap was closed by another thread meanwhile
            if self._mm is None:
                raise SessionFormatError(f"{self.path} was closed while reading") from e
            raise
        for rec in records:
            if not hasattr(rec, "log_time"):
                # schema or channel: the chunk that first uses one carries it
                target = self._scan.channels if hasattr(rec, "topic") else self._scan.schemas
                target.setdefault(rec.id, rec)
                continue
            yield rec

    def _load_channels(self) -> None:
        """A file without a summary declares its channels inside chunks: read them all once."""
        if self._channels_complete:
            return
        for ref in self._scan.chunks:
            for _ in self._records_of(ref):
                pass
        self._channels_complete = True


# -- recovery ---------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RecoveryReport:
    """What :func:`recover` kept."""

    out_path: Path
    backup_path: Path | None
    messages: int
    chunks_read: int
    chunks_damaged: int
    last_log_ns: int
    bytes_dropped: int
    """Bytes of the original after its last complete record (the interrupted tail)."""
    rewritten: bool = True
    """False: the take was complete and every chunk passed its CRC, so nothing was written
    (``out_path`` is then the take itself)."""


def recover(
    path: str | os.PathLike[str],
    out_path: str | os.PathLike[str] | None = None,
    *,
    force: bool = False,
) -> RecoveryReport:
    """Rewrite a take that lost its end (kill -9, power loss, full disk) as a proper file.

    Every complete, undamaged chunk is kept, message for message (the bytes are copied,
    not re-encoded); damaged chunks are skipped and counted; all metadata records are kept.
    With ``out_path=None`` the file is rewritten in place and the original is kept beside it
    as ``<take>.mcap.orig``. A take that is complete (it has its footer) and whose chunks all
    pass their CRC check needs no recovery: it is left alone (``rewritten=False``) unless
    ``force``.

    Raises:
        SessionFormatError: the file is not an MCAP take at all (no header).
        SessionWriteError: the recovered file cannot be written.
    """
    from mcap.writer import CompressionType, Writer

    from sync.session_schema import PROFILE, SessionWriteError

    src = Path(path)
    dst = Path(out_path) if out_path is not None else src.with_name(src.name + ".recovering")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SessionTruncatedWarning)
        reader = SessionReader(src)
    try:
        scan = reader._scan
        if scan.complete and not force:
            healthy = _healthy_report(reader, src)
            if healthy is not None:
                return healthy
        try:
            out = open(dst, "wb")
        except OSError as e:
            raise SessionWriteError(f"cannot create {dst}: {e.strerror}", errno=e.errno) from e
        n_msgs = damaged = read = 0
        last_ns = 0
        with out:
            w = Writer(out, chunk_size=2**62, compression=CompressionType.ZSTD)
            w.start(profile=PROFILE, library="avrig-recover")
            for name, values in scan.metadata:
                w.add_metadata(name, values)
            schema_ids: dict[int, int] = {}
            channel_ids: dict[int, int] = {}
            chunk_lo = chunk_hi = -1
            for ref in sorted(scan.chunks, key=lambda c: c.index):
                try:
                    records = list(_chunk_records(reader._mm, ref, validate_crc=True))
                except SessionFormatError:
                    damaged += 1
                    continue
                read += 1
                for rec in records:
                    if hasattr(rec, "topic"):
                        scan.channels.setdefault(rec.id, rec)
                    elif not hasattr(rec, "log_time"):
                        scan.schemas.setdefault(rec.id, rec)
                for rec in records:
                    if not hasattr(rec, "log_time"):
                        continue
                    channel = scan.channels.get(rec.channel_id)
                    if channel is None:
                        continue  # its channel was in a damaged chunk
                    if rec.channel_id not in channel_ids:
                        sid = 0
                        schema = scan.schemas.get(channel.schema_id)
                        if schema is not None:
                            if schema.id not in schema_ids:
                                schema_ids[schema.id] = w.register_schema(
                                    schema.name, schema.encoding, schema.data
                                )
                            sid = schema_ids[schema.id]
                        channel_ids[rec.channel_id] = w.register_channel(
                            channel.topic, channel.message_encoding, sid, dict(channel.metadata)
                        )
                    if chunk_lo >= 0 and (
                        max(chunk_hi, rec.log_time) - min(chunk_lo, rec.log_time) >= NS_PER_S
                    ):
                        w.flush()
                        chunk_lo = -1
                    if chunk_lo < 0:
                        chunk_lo = chunk_hi = rec.log_time
                    chunk_lo, chunk_hi = min(chunk_lo, rec.log_time), max(chunk_hi, rec.log_time)
                    w.add_message(
                        channel_ids[rec.channel_id],
                        rec.log_time,
                        rec.data,
                        rec.publish_time,
                        rec.sequence,
                    )
                    n_msgs += 1
                    last_ns = max(last_ns, rec.log_time)
            w.finish()
            out.flush()
            os.fsync(out.fileno())
        dropped = 0 if scan.complete else reader._size - scan.valid_end
    except OSError as e:
        raise SessionWriteError(f"writing {dst} failed: {e.strerror}", errno=e.errno) from e
    finally:
        reader.close()
    backup = None
    if out_path is None:
        backup = src.with_name(src.name + ".orig")
        os.replace(src, backup)
        os.replace(dst, src)
        dst = src
    return RecoveryReport(dst, backup, n_msgs, read, damaged, last_ns, dropped)


def _healthy_report(reader: SessionReader, src: Path) -> RecoveryReport | None:
    """The report of a complete take whose chunks all pass their CRC; None if one fails."""
    n_msgs = last_ns = 0
    for ref in reader._scan.chunks:
        try:
            records = list(_chunk_records(reader._mm, ref, validate_crc=True))
        except SessionFormatError:
            return None
        for rec in records:
            if hasattr(rec, "log_time"):
                n_msgs += 1
                last_ns = max(last_ns, rec.log_time)
    n = len(reader._scan.chunks)
    return RecoveryReport(src, None, n_msgs, n, 0, last_ns, 0, rewritten=False)
