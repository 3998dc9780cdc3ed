"""Loss accounting: every message that came in was forwarded or dropped with a reason.

Per stream the invariant is ``received == forwarded + sum(dropped.values()) + pending``,
and ``pending`` is 0 once the synchroniser is flushed. The frozen :class:`LossReport` is what
the session stores as ``avrig.loss``.

Drop reasons (the only ones used):

* ``duplicate_seq``: the sequence number is not above the last one accepted on the stream.
* ``bad_timestamp``: device time stepped back a little (less than a clock reset).
* ``sample_overlap``: an audio block starts before the end of the previous one.
* ``buffer_full``: the router's queue from a reader thread to the pump was full.

Gaps: for video, ``seq_gaps`` counts jumps in the sequence number and ``seq_missing`` the
frames they skip. For audio they are counted on the sample timeline, since drivers number
blocks differently (a block count, or the first sample index): ``seq_gaps`` counts
discontinuities of ``first_sample``, ``audio_missing_samples`` the samples they skip, and
``seq_missing`` stays 0. ``audio_overflows`` counts blocks flagged ``overflow``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

DROP_REASONS = ("duplicate_seq", "bad_timestamp", "sample_overlap", "buffer_full")


@dataclass(slots=True)
class StreamCounters:
    """Mutable counters of one stream, owned by one thread (the synchroniser's caller)."""

    received: int = 0
    forwarded: int = 0
    dropped: dict[str, int] = field(default_factory=dict)
    seq_gaps: int = 0
    seq_missing: int = 0
    audio_overflows: int = 0
    audio_missing_samples: int = 0
    clock_resets: int = 0
    time_gaps: int = 0

    def drop(self, reason: str) -> None:
        if reason not in DROP_REASONS:
            raise ValueError(f"unknown drop reason {reason!r}; known: {DROP_REASONS}")
        self.dropped[reason] = self.dropped.get(reason, 0) + 1


@dataclass(frozen=True, slots=True)
class StreamLoss:
    """One stream's accounting at a moment (frozen)."""

    received: int
    forwarded: int
    dropped: dict[str, int]
    pending: int
    seq_gaps: int
    seq_missing: int
    audio_overflows: int
    audio_missing_samples: int
    clock_resets: int
    time_gaps: int

    @property
    def n_dropped(self) -> int:
        return sum(self.dropped.values())

    @property
    def balanced(self) -> bool:
        """``received == forwarded + dropped + pending``."""
        return self.received == self.forwarded + self.n_dropped + self.pending

    def as_dict(self) -> dict[str, Any]:
        return {
            "received": self.received,
            "forwarded": self.forwarded,
            "dropped": dict(sorted(self.dropped.items())),
            "pending": self.pending,
            "seq_gaps": self.seq_gaps,
            "seq_missing": self.seq_missing,
            "audio_overflows": self.audio_overflows,
            "audio_missing_samples": self.audio_missing_samples,
            "clock_resets": self.clock_resets,
            "time_gaps": self.time_gaps,
        }


@dataclass(frozen=True, slots=True)
class LossReport:
    """Accounting of every stream, keyed by stream name (``rgb``, ``depth``, ``audio``)."""

    streams: dict[str, StreamLoss]

    @property
    def balanced(self) -> bool:
        return all(s.balanced for s in self.streams.values())

    def as_dict(self) -> dict[str, Any]:
        """A JSON-able dict for the session's ``avrig.loss`` metadata."""
        return {name: s.as_dict() for name, s in sorted(self.streams.items())}

    def with_extra_drops(self, extra: dict[str, dict[str, int]]) -> LossReport:
        """This report plus drops counted before the synchroniser saw the messages.

        ``extra[stream][reason]`` messages were received (by a reader thread) and dropped
        there; they are added to both ``received`` and ``dropped``.
        """
        out = dict(self.streams)
        for name, reasons in extra.items():
            n = sum(reasons.values())
            if n == 0:
                continue
            s = out.get(name) or StreamLoss(0, 0, {}, 0, 0, 0, 0, 0, 0, 0)
            dropped = dict(s.dropped)
            for reason, k in reasons.items():
                if reason not in DROP_REASONS:
                    raise ValueError(f"unknown drop reason {reason!r}")
                dropped[reason] = dropped.get(reason, 0) + k
            out[name] = StreamLoss(
                received=s.received + n,
                forwarded=s.forwarded,
                dropped=dropped,
                pending=s.pending,
                seq_gaps=s.seq_gaps,
                seq_missing=s.seq_missing,
                audio_overflows=s.audio_overflows,
                audio_missing_samples=s.audio_missing_samples,
                clock_resets=s.clock_resets,
                time_gaps=s.time_gaps,
            )
        return LossReport(out)


def freeze(counters: StreamCounters, pending: int) -> StreamLoss:
    """A frozen copy of ``counters`` with ``pending`` messages still held."""
    return StreamLoss(
        received=counters.received,
        forwarded=counters.forwarded,
        dropped=dict(counters.dropped),
        pending=pending,
        seq_gaps=counters.seq_gaps,
        seq_missing=counters.seq_missing,
        audio_overflows=counters.audio_overflows,
        audio_missing_samples=counters.audio_missing_samples,
        clock_resets=counters.clock_resets,
        time_gaps=counters.time_gaps,
    )
