"""The session file's vocabulary: topics, schemas, metadata names and its error types.

A take is one MCAP file (``docs/session_format.md``). Video, depth and calibration use
Foxglove's protobuf schemas so a take opens in Foxglove as it is; audio uses avrig's own
``avrig.AudioBlock`` message, whose descriptor is built here with ``descriptor_pb2`` (no
``protoc`` step) and embedded in the file as a ``FileDescriptorSet``, so any protobuf reader
decodes it without avrig.
"""

from __future__ import annotations

import functools
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2
from google.protobuf.descriptor import Descriptor, FileDescriptor

from capture.errors import AvrigError
from capture.messages import NS_PER_S

TOPIC_RGB = "/rgb"
TOPIC_DEPTH = "/depth"
TOPIC_AUDIO = "/audio"
TOPIC_CALIBRATION = "/calibration"
TOPICS = (TOPIC_RGB, TOPIC_DEPTH, TOPIC_AUDIO, TOPIC_CALIBRATION)

META_SESSION = "avrig.session"
META_CLOCKS = "avrig.clocks"
META_LOSS = "avrig.loss"
META_SEGMENTS = "avrig.segments"
"""Clock segments per stream (one per device session) and the gaps between them; a take
without it (written before segments existed) has one segment per stream, ``avrig.clocks``."""

PROFILE = "avrig"
"""MCAP header profile: tells a reader the file follows docs/session_format.md."""

FORMAT_VERSION = "1"

AUDIO_SCHEMA_NAME = "avrig.AudioBlock"
AUDIO_ENCODING = "pcm-s16le"
"""The only sample encoding avrig writes: signed 16-bit little-endian, mono."""

RGB_FRAME_ID = "rgb"
"""Foxglove frame id of the RGB camera; depth is registered to it, so it shares the id."""


class SessionFormatError(AvrigError):
    """A session file is malformed, truncated beyond repair, or not an avrig take."""


class SessionWriteError(AvrigError):
    """Writing a session file failed (disk full, I/O error, file exists).

    ``errno`` is the OS error number where there was one (``errno.ENOSPC`` for a full disk).
    """

    def __init__(self, message: str, *, hint: str | None = None, errno: int | None = None):
        self.errno = errno
        super().__init__(message, hint=hint)


def ns_to_timestamp(t_ns: int) -> timestamp_pb2.Timestamp:
    """A protobuf Timestamp holding ``t_ns`` (host monotonic ns, so "seconds since boot")."""
    seconds, nanos = divmod(t_ns, NS_PER_S)
    return timestamp_pb2.Timestamp(seconds=seconds, nanos=nanos)


def timestamp_to_ns(ts: timestamp_pb2.Timestamp) -> int:
    return int(ts.seconds) * NS_PER_S + int(ts.nanos)


def _audio_file_proto() -> descriptor_pb2.FileDescriptorProto:
    """``avrig/audio_block.proto``, written out as a descriptor.

    Field numbers are the contract; never renumber, only add.
    """
    f = descriptor_pb2.FileDescriptorProto(
        name="avrig/audio_block.proto",
        package="avrig",
        syntax="proto3",
        dependency=["google/protobuf/timestamp.proto"],
    )
    m = f.message_type.add(name="AudioBlock")
    t = descriptor_pb2.FieldDescriptorProto
    fields: list[tuple[str, int, int, str | None]] = [
        # host time of the first sample (from the fitted audio clock model)
        ("timestamp", 1, t.TYPE_MESSAGE, ".google.protobuf.Timestamp"),
        ("rate_hz", 2, t.TYPE_UINT32, None),
        # index of the first sample since the stream opened: the audio timeline
        ("first_sample", 3, t.TYPE_UINT64, None),
        # mono samples, int16 little-endian, 2 bytes each
        ("samples", 4, t.TYPE_BYTES, None),
        # the driver lost samples just before this block (first_sample skips ahead)
        ("overflow", 5, t.TYPE_BOOL, None),
        # always "pcm-s16le"; here so the message describes itself
        ("encoding", 6, t.TYPE_STRING, None),
    ]
    for name, number, ftype, type_name in fields:
        fd = m.field.add(name=name, number=number, type=ftype, label=t.LABEL_OPTIONAL)
        if type_name is not None:
            fd.type_name = type_name
    return f


@functools.cache
def audio_message_class() -> Any:
    """The generated ``avrig.AudioBlock`` protobuf class (built once, on first use)."""
    pool = descriptor_pool.DescriptorPool()
    ts_proto = descriptor_pb2.FileDescriptorProto()
    timestamp_pb2.DESCRIPTOR.CopyToProto(ts_proto)
    pool.Add(ts_proto)
    pool.Add(_audio_file_proto())
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(AUDIO_SCHEMA_NAME))


def file_descriptor_set(descriptor: Descriptor) -> bytes:
    """The serialized ``FileDescriptorSet`` of ``descriptor``'s file and its dependencies,
    dependencies first: what an MCAP ``protobuf`` schema record holds."""
    fds = descriptor_pb2.FileDescriptorSet()
    seen: set[str] = set()

    def add(fd: FileDescriptor) -> None:
        if fd.name in seen:
            return
        seen.add(fd.name)
        for dep in fd.dependencies:
            add(dep)
        fd.CopyToProto(fds.file.add())

    add(descriptor.file)
    return fds.SerializeToString()


@functools.cache
def foxglove_classes() -> dict[str, Any]:
    """Schema name -> Foxglove protobuf class, for the three Foxglove schemas avrig uses."""
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    return {
        "foxglove.CompressedImage": CompressedImage,
        "foxglove.RawImage": RawImage,
        "foxglove.CameraCalibration": CameraCalibration,
    }


def message_class(schema_name: str) -> Any:
    """The protobuf class for one of the schemas avrig writes.

    Raises:
        SessionFormatError: the schema is not one avrig writes.
    """
    if schema_name == AUDIO_SCHEMA_NAME:
        return audio_message_class()
    classes = foxglove_classes()
    if schema_name not in classes:
        raise SessionFormatError(
            f"unknown schema {schema_name!r} in session file",
            hint="This file was not written by avrig, or by a newer version.",
        )
    return classes[schema_name]


TOPIC_SCHEMAS = {
    TOPIC_RGB: "foxglove.CompressedImage",
    TOPIC_DEPTH: "foxglove.RawImage",
    TOPIC_AUDIO: AUDIO_SCHEMA_NAME,
    TOPIC_CALIBRATION: "foxglove.CameraCalibration",
}
