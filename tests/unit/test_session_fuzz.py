"""Fuzzing the session reader: a damaged or hostile file gives SessionFormatError or reads,
never another exception, a huge allocation or a hang.

Two small valid takes are the seeds: one as avrig writes it (zstd chunks with CRCs) and the
same messages in uncompressed chunks without CRCs, so that flipped bytes reach the record
parsers inside chunks instead of stopping at decompression or the CRC.

``AVRIG_FUZZ_EXAMPLES`` (default 40 per strategy) sets the number of cases; the default run
stays well under 30 s.
"""

from __future__ import annotations

import os
import struct
import time
import tracemalloc
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from capture.messages import (
    NS_PER_S,
    AudioBlock,
    CameraCalibration,
    DepthFrame,
    Stamp,
    VideoFrame,
)
from sync.session import (
    SessionFormatError,
    SessionReader,
    SessionWriteError,
    SessionWriter,
    WriterConfig,
    recover,
)

EXAMPLES = int(os.environ.get("AVRIG_FUZZ_EXAMPLES", "40"))
CASE_LIMIT_S = 2.0
FUZZ = settings(
    max_examples=EXAMPLES,
    deadline=None,  # timed by hand below, with a clearer message
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
    database=None,
)


def _write_seed(path: Path) -> None:
    rng = np.random.default_rng(3)
    t0 = 10 * NS_PER_S
    cfg = WriterConfig(chunk_span_ns=NS_PER_S // 4)  # several chunks from a short take
    with SessionWriter(path, {"subject": "f", "take": "f", "backend": "sim"}, cfg) as w:
        w.write_calibration(CameraCalibration(16, 12, 14.0, 14.0, 7.5, 5.5), t0)
        for i in range(24):
            t = t0 + i * 33_333_333
            s = Stamp(i * 33_333_333, i, "sim:camera", t)
            img = rng.integers(0, 255, (12, 16, 3), dtype=np.uint8)
            w.write_rgb(VideoFrame(s, 16, 12, image=img), t)
            w.write_depth(DepthFrame(s, rng.integers(0, 999, (6, 8), dtype=np.uint16)), t)
            a = Stamp(i * 10_000_000, i, "sim:mic", t)
            w.write_audio(AudioBlock(a, rng.integers(-99, 99, 32, dtype=np.int16), 3200, 32 * i), t)
        w.set_clocks({"audio": {"offset_ns": 1}})


def _plain_copy(src: Path, dst: Path) -> None:
    """The same take in uncompressed chunks without CRCs (mcap's own writer)."""
    from mcap.writer import CompressionType, Writer

    with SessionReader(src) as r, open(dst, "wb") as f:
        w = Writer(f, chunk_size=4096, compression=CompressionType.NONE, enable_crcs=False)
        w.start(profile="avrig")
        for name, values in r._scan.metadata:
            w.add_metadata(name, values)
        ids: dict[int, int] = {}
        sids: dict[int, int] = {}
        for schema, channel, msg in r.raw_messages():
            if channel.id not in ids:
                if schema.id not in sids:
                    sids[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
                ids[channel.id] = w.register_channel(
                    channel.topic, channel.message_encoding, sids[schema.id], channel.metadata
                )
            w.add_message(ids[channel.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
        w.finish()


def _length_fields(data: bytes) -> list[int]:
    """Offsets of the 8-byte length of every top-level record and, in uncompressed chunks,
    of every record inside them."""
    out = []
    pos = 8
    while pos + 9 <= len(data):
        op, length = data[pos], struct.unpack_from("<Q", data, pos + 1)[0]
        out.append(pos + 1)
        if op == 0x06:  # chunk: records follow the header fields
            body = pos + 9
            clen = struct.unpack_from("<I", data, body + 28)[0]
            comp = data[body + 32 : body + 32 + clen]
            rec_at = body + 32 + clen + 8
            rec_end = rec_at + struct.unpack_from("<Q", data, body + 32 + clen)[0]
            while comp == b"" and rec_at + 9 <= rec_end:
                out.append(rec_at + 1)
                rec_at += 9 + struct.unpack_from("<Q", data, rec_at + 1)[0]
        if op == 0x02:
            break
        pos += 9 + length
    return out


@pytest.fixture(scope="module")
def seeds(tmp_path_factory: pytest.TempPathFactory) -> dict[str, bytes]:
    d = tmp_path_factory.mktemp("seeds")
    _write_seed(d / "zstd.mcap")
    _plain_copy(d / "zstd.mcap", d / "plain.mcap")
    return {"zstd": (d / "zstd.mcap").read_bytes(), "plain": (d / "plain.mcap").read_bytes()}


def _exercise(data: bytes, tmp: Path) -> str:
    """Read everything a user could ask for, then recover; returns how it ended."""
    path = tmp / "case.mcap"
    path.write_bytes(data)
    outcome = "read"
    t = time.monotonic()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            with SessionReader(path) as r:
                _ = r.info
                summary = r.summary()
                n = sum(1 for _ in r.messages())
                lo, hi = r.time_range_ns()
                list(r.messages(["/depth", "/audio"], lo + (hi - lo) // 3, hi))
                assert n == sum(s.count for s in summary.streams.values())
        except SessionFormatError as e:
            assert e.hint or e.message  # our error, saying something
            outcome = "refused"
        try:
            recover(path, tmp / "out.mcap")
        except (SessionFormatError, SessionWriteError):
            pass
    elapsed = time.monotonic() - t
    assert elapsed < CASE_LIMIT_S, f"one case took {elapsed:.2f} s"
    return outcome


def test_seeds_are_valid_takes(seeds: dict[str, bytes], tmp_path: Path) -> None:
    for data in seeds.values():
        assert _exercise(data, tmp_path) == "read"
        assert len(_length_fields(data)) > 10


@FUZZ
@given(data=st.data())
def test_random_byte_flips(seeds: dict[str, bytes], tmp_path: Path, data: st.DataObject) -> None:
    kind = data.draw(st.sampled_from(sorted(seeds)))
    buf = bytearray(seeds[kind])
    for _ in range(data.draw(st.integers(1, 8))):
        pos = data.draw(st.integers(0, len(buf) - 1))
        buf[pos] = data.draw(st.integers(0, 255))
    _exercise(bytes(buf), tmp_path)


@FUZZ
@given(data=st.data())
def test_truncations(seeds: dict[str, bytes], tmp_path: Path, data: st.DataObject) -> None:
    kind = data.draw(st.sampled_from(sorted(seeds)))
    keep = data.draw(st.integers(0, len(seeds[kind])))
    _exercise(seeds[kind][:keep], tmp_path)


_HOSTILE = st.one_of(
    st.sampled_from([0, 1, 8, 21, 22, 2**31, 2**32 - 1, 2**32, 2**62, 2**63, 2**64 - 1]),
    st.integers(0, 2**64 - 1),
    st.integers(0, 100_000),
)


@FUZZ
@given(data=st.data())
def test_length_field_corruption(
    seeds: dict[str, bytes], tmp_path: Path, data: st.DataObject
) -> None:
    kind = data.draw(st.sampled_from(sorted(seeds)))
    buf = bytearray(seeds[kind])
    fields = _length_fields(seeds[kind])
    for _ in range(data.draw(st.integers(1, 3))):
        at = data.draw(st.sampled_from(fields))
        struct.pack_into("<Q", buf, at, data.draw(_HOSTILE))
    _exercise(bytes(buf), tmp_path)


@FUZZ
@given(data=st.data())
def test_four_byte_string_lengths(
    seeds: dict[str, bytes], tmp_path: Path, data: st.DataObject
) -> None:
    """uint32 prefixes (strings, maps, schema data) set to large values anywhere."""
    buf = bytearray(seeds["plain"])
    for _ in range(data.draw(st.integers(1, 4))):
        at = data.draw(st.integers(8, len(buf) - 4))
        struct.pack_into("<I", buf, at, data.draw(st.sampled_from([2**31, 2**32 - 1, 65_536])))
    _exercise(bytes(buf), tmp_path)


def test_hostile_lengths_allocate_nothing_large(seeds: dict[str, bytes], tmp_path: Path) -> None:
    """Every length field set to huge values, one at a time: Python's peak allocation stays
    small (a reader that trusted the field would ask for gigabytes)."""
    refused = 0
    for kind, seed in seeds.items():
        for at in _length_fields(seed)[:24]:
            for value in (2**63, len(seed) * 64):
                buf = bytearray(seed)
                struct.pack_into("<Q", buf, at, value)
                tracemalloc.start()
                try:
                    refused += _exercise(bytes(buf), tmp_path) == "refused"
                    peak = tracemalloc.get_traced_memory()[1]
                finally:
                    tracemalloc.stop()
                assert peak < 64 * 2**20, f"{kind} length at {at} = {value}: peak {peak} bytes"
    assert refused > 0  # the corruption was noticed somewhere, not silently read


def test_a_chunk_claiming_a_huge_uncompressed_size_is_refused(
    seeds: dict[str, bytes], tmp_path: Path
) -> None:
    buf = bytearray(seeds["zstd"])
    first_chunk = next(at - 1 for at in _length_fields(seeds["zstd"]) if buf[at - 1] == 0x06)
    struct.pack_into("<Q", buf, first_chunk + 9 + 16, 2**40)  # uncompressed_size
    path = tmp_path / "bomb.mcap"
    path.write_bytes(bytes(buf))
    with SessionReader(path) as r, pytest.raises(SessionFormatError, match="uncompressed"):
        list(r.messages())
    report = recover(path, tmp_path / "fixed.mcap")
    assert report.chunks_damaged == 1 and report.chunks_read >= 1
