"""Writing a take: one MCAP file, zstd chunks of at most one second of log time.

The router calls one ``write_*`` method per message with the host time the synchroniser
mapped it to; the writer owns chunking, schemas, metadata and durability.

Crash guarantees (see ``docs/session_format.md``):

* A chunk is closed and handed to the OS before it would span one second of log time (or
  one second of wall time since it opened, if messages trickle), or when it reaches
  ``chunk_bytes``. Everything in closed chunks survives ``kill -9`` of this process: it is in
  the page cache, and the reader recovers a file without a footer up to its last complete
  chunk. At most the chunk in progress (under one second) is lost.
* With ``fsync="chunk"`` (the default) each closed chunk is also ``fsync``-ed, so a power
  loss loses at most the chunk in progress plus the one being synced. ``"close"`` syncs only
  at the end; ``"never"`` leaves it to the OS.
* A full disk (``ENOSPC``) or another I/O error raises :class:`SessionWriteError`; the file
  keeps every chunk written before the error and is recoverable with
  :func:`sync.session.recover`.
"""

from __future__ import annotations

import dataclasses
import datetime
import errno as errno_mod
import json
import os
import re
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Literal, Self

from capture.messages import NS_PER_S, AudioBlock, CameraCalibration, DepthFrame, VideoFrame
from sync.session_schema import (
    AUDIO_ENCODING,
    AUDIO_SCHEMA_NAME,
    FORMAT_VERSION,
    META_CLOCKS,
    META_LOSS,
    META_SESSION,
    PROFILE,
    RGB_FRAME_ID,
    TOPIC_AUDIO,
    TOPIC_CALIBRATION,
    TOPIC_DEPTH,
    TOPIC_RGB,
    TOPIC_SCHEMAS,
    SessionWriteError,
    audio_message_class,
    file_descriptor_set,
    foxglove_classes,
    ns_to_timestamp,
)

FsyncPolicy = Literal["chunk", "close", "never"]

_U32 = 2**32
_U64 = 2**64
_MESSAGE_OVERHEAD_BYTES = 31  # opcode + length + channel, sequence, log and publish time
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
_STREAM_OF_TOPIC = {TOPIC_RGB: "rgb", TOPIC_DEPTH: "depth", TOPIC_AUDIO: "audio"}


@dataclass(frozen=True, slots=True)
class WriterConfig:
    """How a take is written.

    Attributes:
        jpeg_quality: OpenCV JPEG quality (1-100) for frames that arrive without a JPEG
            (the simulator hands over images).
        chunk_span_ns: a chunk is closed before its messages span this much log time, and
            once it has been open this long in wall time. At most 1 s (the format's promise).
        chunk_bytes: a chunk is also closed when its uncompressed content reaches this size.
        fsync: when to ``fsync``: after every chunk, only at close, or never.
        overwrite: replace an existing file (a take is otherwise never rewritten).
    """

    jpeg_quality: int = 90
    chunk_span_ns: int = NS_PER_S
    chunk_bytes: int = 16 * 2**20
    fsync: FsyncPolicy = "chunk"
    overwrite: bool = False

    def __post_init__(self) -> None:
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in 1..100, got {self.jpeg_quality}")
        if not 0 < self.chunk_span_ns <= NS_PER_S:
            raise ValueError(f"chunk_span_ns must be in (0, 1 s], got {self.chunk_span_ns}")
        if self.chunk_bytes < 1024:
            raise ValueError(f"chunk_bytes must be at least 1 KiB, got {self.chunk_bytes}")
        if self.fsync not in ("chunk", "close", "never"):
            raise ValueError(f"fsync must be 'chunk', 'close' or 'never', got {self.fsync!r}")


def take_path(out_dir: str | os.PathLike[str], subject: str, take: str) -> Path:
    """``<out>/<subject>/<take>.mcap``; subject and take must be plain names.

    Raises:
        ValueError: a name is empty or holds a path separator or other odd character.
    """
    for kind, name in (("subject", subject), ("take", take)):
        if not _NAME_RE.match(name):
            raise ValueError(
                f"{kind} name {name!r} must be letters, digits, '.', '_' or '-' "
                "(it becomes a file name)"
            )
    return Path(out_dir) / subject / f"{take}.mcap"


def _jsonable(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {k: _jsonable(v) for k, v in dataclasses.asdict(value).items()}
    if hasattr(value, "to_dict") and callable(value.to_dict):
        return _jsonable(value.to_dict())
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if hasattr(value, "item") and callable(value.item):  # numpy scalars
        return value.item()
    return value


def _string_map(values: Mapping[str, Any]) -> dict[str, str]:
    """MCAP metadata is a string map: strings stay, anything else becomes JSON."""
    out: dict[str, str] = {}
    for k, v in values.items():
        out[str(k)] = v if isinstance(v, str) else json.dumps(_jsonable(v), sort_keys=True)
    return out


def _software_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("avrig")
    except PackageNotFoundError:
        return "unknown"


def _check_times(what: str, t_host_ns: int, t_device_ns: int, seq: int) -> None:
    if not 0 <= t_host_ns < _U64:
        raise ValueError(f"{what}: host time {t_host_ns} ns is outside MCAP's uint64 range")
    if not 0 <= t_device_ns < _U64:
        raise ValueError(
            f"{what}: device time {t_device_ns} ns is negative or too large for MCAP's "
            "publish_time (uint64); device clocks must count up from >= 0"
        )
    if not 0 <= seq < _U32:
        raise ValueError(f"{what}: sequence {seq} does not fit MCAP's uint32 sequence")


class SessionWriter:
    """Writes one take to ``path`` (see :func:`take_path`).

    Use as a context manager; leaving the ``with`` (also on an exception) finishes the file
    with its summary and footer. Thread-safe: the camera and microphone threads of a router
    may call the ``write_*`` methods concurrently.

    ``session_info`` must hold ``subject``, ``take`` and ``backend``; ``devices`` (a list of
    :class:`~capture.messages.DeviceInfo` or dicts) and any other keys are kept too. The
    writer adds ``software_version``, ``format_version``, ``started_utc`` and
    ``started_host_ns``.

    Raises (from the constructor): SessionWriteError (file exists, directory not writable);
    ValueError (session_info incomplete). From ``write_*``/``close``: SessionWriteError
    (disk full, I/O error), ValueError (a time or sequence number MCAP cannot hold).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        session_info: Mapping[str, Any],
        config: WriterConfig | None = None,
    ) -> None:
        self.path = Path(path)
        self.config = config or WriterConfig()
        missing = [k for k in ("subject", "take", "backend") if k not in session_info]
        if missing:
            raise ValueError(f"session_info lacks {', '.join(missing)}")
        self._lock = threading.Lock()
        self._file: IO[bytes] | None = None
        self._failed: SessionWriteError | None = None
        self._closed = False
        self._channels: dict[tuple[str, ...], int] = {}
        self._schemas: dict[str, int] = {}
        self._written: dict[str, int] = {t: 0 for t in TOPIC_SCHEMAS}
        self._loss: dict[str, Any] = {}
        self._chunk_messages = 0
        self._chunk_bytes = 0
        self._chunk_min_ns = 0
        self._chunk_max_ns = 0
        self._flushed_max_ns = 0  # largest log time in chunks already written
        self._flushed_wall_ns = 0  # monotonic time of the last chunk write
        self._first_log_ns: int | None = None
        self.bytes_in = 0
        """Message payload bytes handed to the file so far (before compression)."""

        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = self._open_file(self.path)
        except FileExistsError as e:
            raise SessionWriteError(
                f"{self.path} already exists",
                hint="Choose another take name; a take is never rewritten.",
                errno=e.errno,
            ) from e
        except OSError as e:
            raise self._os_error("cannot create", e) from e

        from mcap.writer import CompressionType, Writer

        self._mcap = Writer(
            self._file,
            chunk_size=2**62,  # chunk boundaries are ours (time and size), see _add
            compression=CompressionType.ZSTD,
        )
        info = dict(session_info)
        info.setdefault("software_version", _software_version())
        info.setdefault("format_version", FORMAT_VERSION)
        info.setdefault(
            "started_utc", datetime.datetime.now(datetime.UTC).isoformat(timespec="milliseconds")
        )
        info.setdefault("started_host_ns", str(time.monotonic_ns()))
        self.session_info = _string_map(info)
        with self._lock:
            self._guard(
                lambda: self._mcap.start(
                    profile=PROFILE, library=f"avrig/{info['software_version']}"
                )
            )
            self._guard(lambda: self._mcap.add_metadata(META_SESSION, self.session_info))
            self._guard(self._sync_file)

    # -- lifetime -------------------------------------------------------------------------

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
        """Finish the file: last chunk, final loss record, summary, footer, fsync, close.

        After a write error it only closes what can be closed; the file then has no footer
        and is read (or recovered) up to its last complete chunk.

        Raises:
            SessionWriteError: the disk filled up or failed while finishing; what was
                written before stays readable.
        """
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                if self._failed is None:
                    self._guard(self._flush_chunk)
                    self._guard(lambda: self._mcap.add_metadata(META_LOSS, self._loss_map()))
                    self._guard(self._mcap.finish)
                    self._guard(self._sync_file, force=self.config.fsync != "never")
            finally:
                self._close_file()

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def written(self) -> dict[str, int]:
        """Messages written so far, by topic."""
        return dict(self._written)

    # -- the router's API -------------------------------------------------------------------

    def write_rgb(self, frame: VideoFrame, t_host_ns: int) -> None:
        """Write one colour frame at host time ``t_host_ns`` (mid-exposure, mapped).

        A frame without a JPEG (the simulator's) is encoded here at ``jpeg_quality``.
        """
        s = frame.stamp
        _check_times("rgb", t_host_ns, s.t_device_ns, s.seq)
        jpeg = frame.jpeg if frame.jpeg is not None else self._encode_jpeg(frame)
        msg = foxglove_classes()["foxglove.CompressedImage"](
            timestamp=ns_to_timestamp(t_host_ns), frame_id=RGB_FRAME_ID, data=jpeg, format="jpeg"
        )
        meta = {"clock_id": s.clock_id, "width": str(frame.width), "height": str(frame.height)}
        self._add(TOPIC_RGB, meta, t_host_ns, s.t_device_ns, s.seq, msg.SerializeToString())

    def write_depth(self, frame: DepthFrame, t_host_ns: int) -> None:
        """Write one depth frame (uint16 millimetres, ``16UC1``) at host time ``t_host_ns``."""
        s = frame.stamp
        _check_times("depth", t_host_ns, s.t_device_ns, s.seq)
        data = frame.depth_mm.astype("<u2", copy=False).tobytes()
        msg = foxglove_classes()["foxglove.RawImage"](
            timestamp=ns_to_timestamp(t_host_ns),
            frame_id=RGB_FRAME_ID if frame.registered else "depth",
            width=frame.width,
            height=frame.height,
            encoding="16UC1",
            step=2 * frame.width,
            data=data,
        )
        meta = {"clock_id": s.clock_id, "registered": str(frame.registered).lower(), "unit": "mm"}
        self._add(TOPIC_DEPTH, meta, t_host_ns, s.t_device_ns, s.seq, msg.SerializeToString())

    def write_audio(self, block: AudioBlock, t_host_ns: int) -> None:
        """Write one audio block; ``t_host_ns`` is the host time of its first sample, from
        the fitted audio clock model (not the block's arrival)."""
        s = block.stamp
        _check_times("audio", t_host_ns, s.t_device_ns, s.seq)
        msg = audio_message_class()(
            rate_hz=block.rate_hz,
            first_sample=block.first_sample,
            samples=block.samples.astype("<i2", copy=False).tobytes(),
            overflow=block.overflow,
            encoding=AUDIO_ENCODING,
        )
        # The class comes from its own descriptor pool, so its Timestamp is not
        # timestamp_pb2.Timestamp: fill the fields instead of passing one.
        msg.timestamp.seconds, msg.timestamp.nanos = divmod(t_host_ns, NS_PER_S)
        meta = {"clock_id": s.clock_id, "rate_hz": str(block.rate_hz)}
        self._add(TOPIC_AUDIO, meta, t_host_ns, s.t_device_ns, s.seq, msg.SerializeToString())

    def write_calibration(self, cal: CameraCalibration, t_host_ns: int | None = None) -> None:
        """Write the RGB intrinsics (depth is registered to RGB, so they serve both).

        ``t_host_ns`` defaults to the first message's time (or now, before any message), so
        Foxglove has the calibration from the start of the take.
        """
        if t_host_ns is None:
            t_host_ns = (
                self._first_log_ns if self._first_log_ns is not None else time.monotonic_ns()
            )
        k = [cal.fx, 0.0, cal.cx, 0.0, cal.fy, cal.cy, 0.0, 0.0, 1.0]
        p = [cal.fx, 0.0, cal.cx, 0.0, 0.0, cal.fy, cal.cy, 0.0, 0.0, 0.0, 1.0, 0.0]
        msg = foxglove_classes()["foxglove.CameraCalibration"](
            timestamp=ns_to_timestamp(t_host_ns),
            frame_id=RGB_FRAME_ID,
            width=cal.width,
            height=cal.height,
            distortion_model=cal.distortion_model,
            D=list(cal.distortion),
            K=k,
            R=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            P=p,
        )
        self._add(TOPIC_CALIBRATION, {}, t_host_ns, t_host_ns, 0, msg.SerializeToString())

    def set_clocks(self, clocks: Mapping[str, Any]) -> None:
        """Record the fitted clock model of each stream (``avrig.clocks``).

        Each value (a dict, a dataclass or an object with ``to_dict()``) is stored as JSON.
        May be called again as the fit improves; the reader keeps the last record.
        """
        self._metadata(META_CLOCKS, _string_map(clocks))

    def set_loss(self, loss: Mapping[str, Any]) -> None:
        """Record per-stream loss counts (``avrig.loss``): received, dropped by reason,
        sequence gaps, audio overflows. The writer adds ``written`` for ``rgb``, ``depth``
        and ``audio`` from its own counts. Written now and again at close."""
        with self._lock:
            self._loss = dict(loss)
        self._metadata(META_LOSS, self._loss_map())

    def flush(self) -> None:
        """Close the chunk in progress now (and fsync it under ``fsync="chunk"``)."""
        with self._lock:
            self._check_usable()
            self._guard(self._flush_chunk)

    # -- internals --------------------------------------------------------------------------

    def _open_file(self, path: Path) -> IO[bytes]:
        """The file the MCAP writer writes to (a test seam: a full disk can be simulated)."""
        return open(path, "wb" if self.config.overwrite else "xb")

    def _encode_jpeg(self, frame: VideoFrame) -> bytes:
        import cv2

        assert frame.image is not None
        ok, buf = cv2.imencode(
            ".jpg", frame.image, [int(cv2.IMWRITE_JPEG_QUALITY), self.config.jpeg_quality]
        )
        if not ok:
            raise ValueError(f"frame {frame.stamp.seq}: OpenCV could not encode a JPEG")
        return bytes(buf.tobytes())

    def _loss_map(self) -> dict[str, str]:
        loss: dict[str, Any] = {k: _jsonable(v) for k, v in self._loss.items()}
        for topic, stream in _STREAM_OF_TOPIC.items():
            entry = loss.get(stream)
            entry = dict(entry) if isinstance(entry, Mapping) else {}
            entry["written"] = self._written[topic]
            loss[stream] = entry
        return _string_map(loss)

    def _metadata(self, name: str, values: dict[str, str]) -> None:
        with self._lock:
            self._check_usable()
            self._guard(lambda: self._mcap.add_metadata(name, values))
            self._guard(self._stream_flush)

    def _channel(self, topic: str, meta: dict[str, str]) -> int:
        key = (topic, json.dumps(meta, sort_keys=True))
        cid = self._channels.get(key)
        if cid is None:
            schema_name = TOPIC_SCHEMAS[topic]
            sid = self._schemas.get(schema_name)
            if sid is None:
                cls = (
                    audio_message_class()
                    if schema_name == AUDIO_SCHEMA_NAME
                    else foxglove_classes()[schema_name]
                )
                sid = self._mcap.register_schema(
                    name=schema_name, encoding="protobuf", data=file_descriptor_set(cls.DESCRIPTOR)
                )
                self._schemas[schema_name] = sid
            cid = self._mcap.register_channel(
                topic=topic, message_encoding="protobuf", schema_id=sid, metadata=meta
            )
            self._channels[key] = cid
        return cid

    def _add(
        self,
        topic: str,
        meta: dict[str, str],
        log_ns: int,
        publish_ns: int,
        seq: int,
        data: bytes,
    ) -> None:
        with self._lock:
            self._check_usable()
            now_ns = time.monotonic_ns()
            span_ns = self.config.chunk_span_ns
            if self._first_log_ns is None:
                self._first_log_ns = self._flushed_max_ns = log_ns
                self._flushed_wall_ns = now_ns
            if self._chunk_messages and (
                # the chunk would span the limit ...
                max(log_ns, self._chunk_max_ns) - min(log_ns, self._chunk_min_ns) >= span_ns
                # ... or hold more than the limit past what is already safe on disk (so a
                # crash loses under chunk_span_ns of log time) ...
                or log_ns - self._flushed_max_ns >= span_ns
                # ... or has been open that long in wall time (messages trickling in)
                or now_ns - self._flushed_wall_ns >= span_ns
            ):
                self._guard(self._flush_chunk)
            if self._chunk_messages == 0:
                self._chunk_min_ns = self._chunk_max_ns = log_ns
            self._chunk_min_ns = min(self._chunk_min_ns, log_ns)
            self._chunk_max_ns = max(self._chunk_max_ns, log_ns)

            def add() -> None:
                cid = self._channel(topic, meta)
                self._mcap.add_message(
                    channel_id=cid,
                    log_time=log_ns,
                    data=data,
                    publish_time=publish_ns,
                    sequence=seq,
                )

            self._guard(add)
            self._chunk_messages += 1
            self._chunk_bytes += len(data) + _MESSAGE_OVERHEAD_BYTES
            self._written[topic] += 1
            self.bytes_in += len(data)
            if self._chunk_bytes >= self.config.chunk_bytes:
                self._guard(self._flush_chunk)

    def _flush_chunk(self) -> None:
        if self._chunk_messages == 0:
            return
        self._mcap.flush()  # finishes the chunk, writes it and its message indexes
        self._flushed_max_ns = max(self._flushed_max_ns, self._chunk_max_ns)
        self._flushed_wall_ns = time.monotonic_ns()
        self._chunk_messages = 0
        self._chunk_bytes = 0
        self._sync_file(force=self.config.fsync == "chunk")

    def _stream_flush(self) -> None:
        assert self._file is not None
        self._file.flush()

    def _sync_file(self, force: bool = False) -> None:
        assert self._file is not None
        self._file.flush()
        if force:
            os.fsync(self._file.fileno())

    def _check_usable(self) -> None:
        if self._failed is not None:
            raise SessionWriteError(
                f"{self.path}: writing stopped after an earlier error ({self._failed.message})",
                hint="The file keeps what was written before the error; run `avrig recover`.",
                errno=self._failed.errno,
            )
        if self._closed:
            raise SessionWriteError(f"{self.path} is closed", hint="Open a new take to write more.")

    def _guard(self, fn: Any, **kwargs: Any) -> None:
        """Run one file operation; an OSError stops the writer and becomes ours."""
        try:
            fn(**kwargs)
        except OSError as e:
            err = self._os_error("write failed on", e)
            self._failed = err
            self._close_file()
            raise err from e

    def _os_error(self, what: str, e: OSError) -> SessionWriteError:
        if e.errno == errno_mod.ENOSPC:
            return SessionWriteError(
                f"disk full: {what} {self.path}",
                hint=(
                    "Free space on that disk (or record to another --out). Every chunk written "
                    "before the disk filled is kept; run `avrig recover` on the file."
                ),
                errno=e.errno,
            )
        return SessionWriteError(
            f"{what} {self.path}: {e.strerror or e}",
            hint="Check the output directory exists, is writable and has space.",
            errno=e.errno,
        )

    def _close_file(self) -> None:
        f, self._file = self._file, None
        if f is None:
            return
        try:
            f.close()
        except OSError:
            # A full disk also fails the final buffer flush; close() still releases the
            # descriptor, and the data before the failure is on disk.
            pass
