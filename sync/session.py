"""The session file: one MCAP file per take (``docs/session_format.md``).

This module is the public face of the format; the pieces live in
``session_schema`` (topics, schemas, errors), ``session_writer`` and ``session_reader``.
"""

from __future__ import annotations

from sync.session_reader import (
    Recorded,
    RecoveryReport,
    SessionInfo,
    SessionReader,
    SessionTruncatedWarning,
    StreamSummary,
    TakeSummary,
    recover,
)
from sync.session_schema import (
    META_CLOCKS,
    META_LOSS,
    META_SESSION,
    TOPIC_AUDIO,
    TOPIC_CALIBRATION,
    TOPIC_DEPTH,
    TOPIC_RGB,
    TOPICS,
    SessionFormatError,
    SessionWriteError,
)
from sync.session_writer import SessionWriter, WriterConfig, take_path

__all__ = [
    "META_CLOCKS",
    "META_LOSS",
    "META_SESSION",
    "TOPICS",
    "TOPIC_AUDIO",
    "TOPIC_CALIBRATION",
    "TOPIC_DEPTH",
    "TOPIC_RGB",
    "Recorded",
    "RecoveryReport",
    "SessionFormatError",
    "SessionInfo",
    "SessionReader",
    "SessionTruncatedWarning",
    "SessionWriteError",
    "SessionWriter",
    "StreamSummary",
    "TakeSummary",
    "WriterConfig",
    "recover",
    "take_path",
]
