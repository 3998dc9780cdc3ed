"""Writing a take: one MCAP file, zstd chunks of at most one second of log time.

The router calls one ``write_*`` method per message with the host time the synchroniser
mapped it to; the writer owns chunking, schemas, metadata and durability.

Crash guarantees (see ``docs/session_format.md``):

* A writer thread owns the file. It closes the chunk in progress before the chunk would
  span ``chunk_span_ns`` (default 0.5 s) of log time, or hold that much log time past what
  is already in the file, or stay open that long in wall time, or reach ``chunk_bytes``;
  it then compresses it (zstd) and hands it to the OS.
* Everything in written chunks survives ``kill -9`` of this process (it is in the page
  cache), and the reader recovers a file without a footer up to its last complete chunk.
  A crash loses the chunk in progress plus at most the one being compressed: under
  ``chunk_span_ns`` plus one compression time, i.e. under one second at the default.
* With ``fsync="chunk"`` (the default) each chunk is also ``fsync``-ed, so a power loss
  loses no more than a crash. ``"close"`` syncs only at the end; ``"never"`` leaves it to
  the OS (a power loss may then take the last ~30 s the kernel had not written back).
* A full disk (``ENOSPC``) or another I/O error becomes :class:`SessionWriteError`, raised
  from the next ``write_*``/``flush``/``close``; the file keeps every chunk written before
  the error and is recoverable with :func:`sync.session.recover`.
"""

from __future__ import annotations

import dataclasses
import datetime
import errno as errno_mod
import json
import os
import queue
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
    META_SEGMENTS,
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
        chunk_span_ns: a chunk is closed before its messages span this much log time, before
            it holds this much log time past the last chunk on disk, and once it has been
            open this long in wall time. At most 1 s (the format's promise). A crash loses at
            most this plus the time to compress and write one chunk: half a second keeps
            that under one second.
        chunk_bytes: a chunk is also closed when its uncompressed content reaches this size.
        fsync: when to ``fsync``: after every chunk, only at close, or never.
        overwrite: replace an existing file (a take is otherwise never rewritten).
        max_pending_bytes: messages queued for the writer thread beyond this make
            ``write_*`` wait (the disk or the compressor is not keeping up).
    """

    jpeg_quality: int = 90
    chunk_span_ns: int = NS_PER_S // 2
    chunk_bytes: int = 16 * 2**20
    fsync: FsyncPolicy = "chunk"
    overwrite: bool = False
    max_pending_bytes: int = 128 * 2**20

    def __post_init__(self) -> None:
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in 1..100, got {self.jpeg_quality}")
        if not 0 < self.chunk_span_ns <= NS_PER_S:
            raise ValueError(f"chunk_span_ns must be in (0, 1 s], got {self.chunk_span_ns}")
        if self.chunk_bytes < 1024:
            raise ValueError(f"chunk_bytes must be at least 1 KiB, got {self.chunk_bytes}")
        if self.max_pending_bytes < self.chunk_bytes:
            raise ValueError("max_pending_bytes must be at least chunk_bytes")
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


_STOP = object()


class SessionWriter:
    """Writes one take to ``path`` (see :func:`take_path`).

    Use as a context manager; leaving the ``with`` (also on an exception) finishes the file
    with its summary and footer. Thread-safe: the camera and microphone threads of a router
    may call the ``write_*`` methods concurrently.

    The ``write_*`` methods only check, encode (JPEG for image-only frames) and serialise,
    then queue the message: a writer thread owns the file, cuts and compresses the chunks
    and writes them, so the caller never waits for zstd or the disk. The queue holds at most
    ``max_pending_bytes``; beyond that ``write_*`` blocks (the disk cannot keep up, and the
    router's own queues then count the drops).

    ``session_info`` must hold ``subject``, ``take`` and ``backend``; ``devices`` (a list of
    :class:`~capture.messages.DeviceInfo` or dicts) and any other keys are kept too. The
    writer adds ``software_version``, ``format_version``, ``started_utc`` and
    ``started_host_ns``.

    Raises (from the constructor): SessionWriteError (file exists, directory not writable);
    ValueError (session_info incomplete). From ``write_*``/``flush``/``close``:
    SessionWriteError (disk full, I/O error, reported on the first call after the writer
    thread met it), ValueError (a time or sequence number MCAP cannot hold).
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
        self._file: IO[bytes] | None = None
        self._failed: SessionWriteError | None = None
        self._reported = False
        self._closed = False
        # the writer thread's state
        self._channels: dict[tuple[str, str], int] = {}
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
        """Message payload bytes written so far (before compression)."""
        # the queue between callers and the writer thread
        self._queue: queue.Queue[Any] = queue.Queue()
        self._pending_bytes = 0
        self._pending = threading.Condition()
        self._api_lock = threading.Lock()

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
        try:
            # synchronously, so a bad directory or a full disk fails the constructor
            self._mcap.start(profile=PROFILE, library=f"avrig/{info['software_version']}")
            self._mcap.add_metadata(META_SESSION, self.session_info)
            self._sync_file(force=self.config.fsync != "never")
        except OSError as e:
            self._close_file()
            raise self._os_error("cannot write", e) from e
        self._thread = threading.Thread(
            target=self._run, name=f"SessionWriter {self.path.name}", daemon=True
        )
        self._thread.start()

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
        """Finish the file: queued messages, last chunk, final loss record, summary, footer,
        fsync, close. Blocks until the writer thread is done.

        After a write error it only closes what can be closed; the file then has no footer
        and is read (or recovered) up to its last complete chunk.

        Raises:
            SessionWriteError: the disk filled up or failed (and no earlier call reported
                it); what was written before stays readable.
        """
        with self._api_lock:
            if self._closed:
                return
            self._closed = True
        self._queue.put(("close",))
        self._thread.join()
        if self._failed is not None and not self._reported:
            self._reported = True
            raise self._failed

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
        self._check_usable()
        s = frame.stamp
        _check_times("rgb", t_host_ns, s.t_device_ns, s.seq)
        jpeg = frame.jpeg if frame.jpeg is not None else self._encode_jpeg(frame)
        msg = foxglove_classes()["foxglove.CompressedImage"](
            timestamp=ns_to_timestamp(t_host_ns), frame_id=RGB_FRAME_ID, data=jpeg, format="jpeg"
        )
        meta = {"clock_id": s.clock_id, "width": str(frame.width), "height": str(frame.height)}
        self._put(TOPIC_RGB, meta, t_host_ns, s.t_device_ns, s.seq, msg.SerializeToString())

    def write_depth(self, frame: DepthFrame, t_host_ns: int) -> None:
        """Write one depth frame (uint16 millimetres, ``16UC1``) at host time ``t_host_ns``."""
        self._check_usable()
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
        self._put(TOPIC_DEPTH, meta, t_host_ns, s.t_device_ns, s.seq, msg.SerializeToString())

    def write_audio(self, block: AudioBlock, t_host_ns: int) -> None:
        """Write one audio block; ``t_host_ns`` is the host time of its first sample, from
        the fitted audio clock model (not the block's arrival)."""
        self._check_usable()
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
        self._put(TOPIC_AUDIO, meta, t_host_ns, s.t_device_ns, s.seq, msg.SerializeToString())

    def write_calibration(self, cal: CameraCalibration, t_host_ns: int | None = None) -> None:
        """Write the RGB intrinsics (depth is registered to RGB, so they serve both).

        ``t_host_ns`` defaults to now (host monotonic); the router calls this when the
        camera opens, before the first frame, so Foxglove has it from the start.
        """
        self._check_usable()
        if t_host_ns is None:
            t_host_ns = time.monotonic_ns()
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
        self._put(TOPIC_CALIBRATION, {}, t_host_ns, t_host_ns, 0, msg.SerializeToString())

    def set_clocks(self, clocks: Mapping[str, Any]) -> None:
        """Record the fitted clock model of each stream (``avrig.clocks``).

        Each value (a dict, a dataclass or an object with ``to_dict()``) is stored as JSON.
        May be called again as the fit improves; the reader keeps the last record.
        """
        self._check_usable()
        self._enqueue(("meta", META_CLOCKS, _string_map(clocks)), 0)

    def set_segments(
        self, segments: Mapping[str, Any], gaps: list[Mapping[str, Any]] | None = None
    ) -> None:
        """Record each stream's clock segments (one per device session, each with its own
        model: ``ClockSegment.as_dict()``) and the gaps between them (``avrig.segments``).
        May be called again; the reader keeps the last record."""
        self._check_usable()
        values = dict(segments)
        values["gaps"] = list(gaps or [])
        self._enqueue(("meta", META_SEGMENTS, _string_map(values)), 0)

    def set_loss(self, loss: Mapping[str, Any]) -> None:
        """Record per-stream loss counts (``avrig.loss``): received, dropped by reason,
        sequence gaps, audio overflows. The writer adds ``written`` for ``rgb``, ``depth``
        and ``audio`` from its own counts. Written now and again at close."""
        self._check_usable()
        self._enqueue(("loss", {k: _jsonable(v) for k, v in loss.items()}), 0)

    def flush(self, timeout_s: float = 30.0) -> None:
        """Write everything queued and close the chunk in progress; return when it is in the
        file (and fsync-ed under ``fsync="chunk"``).

        Raises:
            SessionWriteError: writing failed, or did not finish within ``timeout_s``.
        """
        self._check_usable()
        done = threading.Event()
        self._enqueue(("flush", done), 0)
        if not done.wait(timeout_s):
            raise SessionWriteError(
                f"{self.path}: flushing took longer than {timeout_s} s",
                hint="The disk is too slow for this recording; check it or record less.",
            )
        self._check_usable()

    # -- the caller side ----------------------------------------------------------------------

    def _put(
        self, topic: str, meta: dict[str, str], log_ns: int, pub_ns: int, seq: int, data: bytes
    ) -> None:
        self._enqueue(("msg", topic, meta, log_ns, pub_ns, seq, data), len(data))

    def _enqueue(self, item: tuple[Any, ...], size: int) -> None:
        with self._pending:
            while (
                self._pending_bytes > 0
                and self._pending_bytes + size > self.config.max_pending_bytes
                and self._failed is None
            ):
                self._pending.wait(0.1)
            self._check_usable()
            self._pending_bytes += size
        self._queue.put((item, size))

    def _check_usable(self) -> None:
        if self._failed is not None:
            self._reported = True
            raise SessionWriteError(
                self._failed.message, hint=self._failed.hint, errno=self._failed.errno
            )
        if self._closed:
            raise SessionWriteError(f"{self.path} is closed", hint="Open a new take to write more.")

    def _encode_jpeg(self, frame: VideoFrame) -> bytes:
        import cv2

        assert frame.image is not None
        ok, buf = cv2.imencode(
            ".jpg", frame.image, [int(cv2.IMWRITE_JPEG_QUALITY), self.config.jpeg_quality]
        )
        if not ok:
            raise ValueError(f"frame {frame.stamp.seq}: OpenCV could not encode a JPEG")
        return bytes(buf.tobytes())

    # -- the writer thread ----------------------------------------------------------------------

    def _run(self) -> None:
        span_s = self.config.chunk_span_ns / NS_PER_S
        while True:
            try:
                got = self._queue.get(timeout=span_s / 2)
            except queue.Empty:
                got = None
            if got is not None and got[0] == "close":
                self._finish()
                return
            item: tuple[Any, ...] = got[0] if got is not None else ("tick",)
            size: int = got[1] if got is not None else 0
            try:
                if self._failed is None:
                    self._handle(item)
            except OSError as e:
                self._fail(self._os_error("write failed on", e))
            except Exception as e:  # a bug must not leave callers blocked forever
                self._fail(SessionWriteError(f"writer thread failed on {self.path}: {e!r}"))
            finally:
                with self._pending:
                    self._pending_bytes -= size
                    self._pending.notify_all()
                if item[0] == "flush":
                    item[1].set()

    def _handle(self, item: tuple[Any, ...]) -> None:
        kind = item[0]
        if kind == "msg":
            self._add(*item[1:])
        elif kind == "meta":
            self._mcap.add_metadata(item[1], item[2])
            self._stream_flush()
        elif kind == "loss":
            self._loss = item[1]
            self._mcap.add_metadata(META_LOSS, self._loss_map())
            self._stream_flush()
        elif kind == "flush":
            self._flush_chunk()
        elif (
            kind == "tick"
            and self._chunk_messages
            and time.monotonic_ns() - self._flushed_wall_ns >= self.config.chunk_span_ns
        ):
            self._flush_chunk()  # messages trickle in: do not keep a chunk open for long

    def _finish(self) -> None:
        try:
            if self._failed is None:
                self._flush_chunk()
                self._mcap.add_metadata(META_LOSS, self._loss_map())
                self._mcap.finish()
                self._sync_file(force=self.config.fsync != "never")
        except OSError as e:
            self._fail(self._os_error("write failed on", e))
        except Exception as e:
            self._fail(SessionWriteError(f"writer thread failed on {self.path}: {e!r}"))
        finally:
            self._close_file()

    def _fail(self, err: SessionWriteError) -> None:
        self._failed = err
        self._close_file()
        with self._pending:
            self._pending.notify_all()

    def _loss_map(self) -> dict[str, str]:
        loss: dict[str, Any] = dict(self._loss)
        for topic, stream in _STREAM_OF_TOPIC.items():
            entry = loss.get(stream)
            entry = dict(entry) if isinstance(entry, Mapping) else {}
            entry["written"] = self._written[topic]
            loss[stream] = entry
        return _string_map(loss)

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
        self, topic: str, meta: dict[str, str], log_ns: int, publish_ns: int, seq: int, data: bytes
    ) -> None:
        now_ns = time.monotonic_ns()
        span_ns = self.config.chunk_span_ns
        if self._first_log_ns is None:
            self._first_log_ns = self._flushed_max_ns = log_ns
            self._flushed_wall_ns = now_ns
        if self._chunk_messages and (
            # the chunk would span the limit ...
            max(log_ns, self._chunk_max_ns) - min(log_ns, self._chunk_min_ns) >= span_ns
            # ... or hold more than the limit past what is already in the file (so a crash
            # loses under chunk_span_ns of log time) ...
            or log_ns - self._flushed_max_ns >= span_ns
            # ... or has been open that long in wall time
            or now_ns - self._flushed_wall_ns >= span_ns
        ):
            self._flush_chunk()
        if self._chunk_messages == 0:
            self._chunk_min_ns = self._chunk_max_ns = log_ns
        self._chunk_min_ns = min(self._chunk_min_ns, log_ns)
        self._chunk_max_ns = max(self._chunk_max_ns, log_ns)
        cid = self._channel(topic, meta)
        self._mcap.add_message(
            channel_id=cid, log_time=log_ns, data=data, publish_time=publish_ns, sequence=seq
        )
        self._chunk_messages += 1
        self._chunk_bytes += len(data) + _MESSAGE_OVERHEAD_BYTES
        self._written[topic] += 1
        self.bytes_in += len(data)
        if self._chunk_bytes >= self.config.chunk_bytes:
            self._flush_chunk()

    def _flush_chunk(self) -> None:
        if self._chunk_messages == 0:
            return
        self._mcap.flush()  # finishes the chunk, writes it and its message indexes
        self._flushed_max_ns = max(self._flushed_max_ns, self._chunk_max_ns)
        self._flushed_wall_ns = time.monotonic_ns()
        self._chunk_messages = 0
        self._chunk_bytes = 0
        self._sync_file(force=self.config.fsync == "chunk")

    def _open_file(self, path: Path) -> IO[bytes]:
        """The file the MCAP writer writes to (a test seam: a full disk can be simulated)."""
        return open(path, "wb" if self.config.overwrite else "xb")

    def _stream_flush(self) -> None:
        assert self._file is not None
        self._file.flush()

    def _sync_file(self, force: bool = False) -> None:
        assert self._file is not None
        self._file.flush()
        if force:
            os.fsync(self._file.fileno())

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
