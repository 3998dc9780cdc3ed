"""Training samples on disk: WebDataset tar shards built per take, one merged index.

Layout of a data directory::

    DATA/index.json                    format, version, fields, subjects, takes, parts, shards
    DATA/index/<column>.npy            one row per frame, all parts concatenated (memory-mapped)
    DATA/parts/<part>/shard-00000.tar  WebDataset shards of one take (or of one build task)
    DATA/parts/<part>/rows.npz         that part's rows (where each frame lies in its tars)
    DATA/parts/<part>/part.json        subject, take, shard list, node and avrig version

Each part is written on its own (a Ray task per take builds one, see ``inference.dataset``),
into a hidden temporary folder renamed into place when complete, so a retried task never
leaves half a part. :func:`merge_parts` then writes the index: the parts' rows in the order
given, subject/take ids, global clip numbers. ``index.json`` lands last: a folder without it
is not a dataset.

A tar shard is a plain WebDataset shard: per frame, two members sharing the key
``<part>_<frame:09d>``: ``.crop.png`` (the 128 x 128 grey crop, lossless PNG) and
``.row.npy`` (one record of ``RECORD_DTYPE``: log-mel window, targets and the per-frame
scalars). So ``webdataset.WebDataset(urls)`` streams a dataset as it is, split by node and by
worker. Training reads the same bytes by random access instead (the merged index holds each
member's byte offset), because its order is one global permutation of samples per epoch that
must not depend on the number of nodes and workers (see ``inference.train``).

Fields, one row per labelled RGB frame (``FIELDS``):

================  ============  =============  =================================================
field             dtype         per frame      meaning
================  ============  =============  =================================================
``crop``          uint8         128 x 128      grey face crop (PNG in the tar)
``logmel``        float16       21 x 40        raw (un-normalised) log-mel window, non-causal;
                                               the causal window is rows 0..10 of it
``blendshapes``   float32       52             ARKit order, in [0, 1]
``head_pose``     float32       6              rx ry rz (rad, axis-angle), tx ty tz (mm)
``landmarks``     float32       68 x 2         normalised crop coordinates (x right, y down)
``valid``         uint8                        bits: 1 blendshapes, 2 head pose, 4 landmarks
``subject``       int32                        index into ``index.json["subjects"]``
``take``          int32                        index into ``index.json["takes"]``
``utterance``     int32                        utterance number within the take, -1 if none
``frame``         int64                        the RGB frame's sequence number in its take
``clip``          int64                        run of consecutive frames (unique per data dir)
``t_host_ns``     int64                        the frame's host time (MCAP log time), 0 if none
``audio_sample``  float64                      fractional sample index on the take's audio
                                               timeline (NaN if none)
``audio_s``       float64                      seconds from audio sample 0 in host time
``bilabial``      bool                         the frame shows a /p b m/ (phones shifted by
                                               the lips' lead); false without phones
================  ============  =============  =================================================

Rows of one clip are consecutive video frames, in order, inside one shard; a training sample
is ``T`` consecutive rows of one clip (``T = 2``: the pair the temporal loss needs). The writer
gets clips from the dataset builder, which starts a new clip wherever a frame is missing or
unlabelled.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import re
import shutil
import tarfile
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from capture.errors import ConfigError
from fitting.arkit import INDEX, N_BLENDSHAPES
from fitting.cluster import made_by
from inference.features import CONTEXT_FRAMES, N_MELS, context_frames

SHARD_FORMAT = "avrig.shards"
SHARD_VERSION = 2
CROP_PX = 128
N_LANDMARKS = 68
LOGMEL_FRAMES = CONTEXT_FRAMES["noncausal"]
PNG_LEVEL = 3  # zlib level: 1..9 change the size by a few per cent, the write time by 3x
TAR_BLOCK = 512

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
    "t_host_ns": (np.dtype(np.int64), ()),
    "audio_sample": (np.dtype(np.float64), ()),
    "audio_s": (np.dtype(np.float64), ()),
    "bilabial": (np.dtype(np.bool_), ()),
}
# The fields a clip carries per frame (the rest the writer fills in).
FRAME_FIELDS = ("crop", "logmel", "blendshapes", "head_pose", "landmarks", "valid", "frame")
# Per-frame extras a clip may carry (defaults when absent: 0, NaN, NaN, False).
EXTRA_FIELDS = ("t_host_ns", "audio_sample", "audio_s", "bilabial")
_EXTRA_DEFAULTS = {"t_host_ns": 0, "audio_sample": np.nan, "audio_s": np.nan, "bilabial": False}
# Fields read from the tar's .row.npy record (the others live in the index columns).
RECORD_FIELDS = ("logmel", "blendshapes", "head_pose", "landmarks")
_SCALARS = ("valid", "utterance", "frame", "t_host_ns", "audio_sample", "audio_s", "bilabial")
RECORD_DTYPE = np.dtype(
    [(k, FIELDS[k][0], FIELDS[k][1]) for k in RECORD_FIELDS]
    + [(k, FIELDS[k][0]) for k in _SCALARS]
    + [("clip_in_part", np.int64)]
)
# Index columns: where each row lies, plus every scalar field.
_LOCATION = {"shard": np.int32, "crop_offset": np.int64, "crop_size": np.int32,
             "row_offset": np.int64}  # fmt: skip
INDEX_FIELDS = ("valid", "subject", "take", "utterance", "frame", "clip", *EXTRA_FIELDS)
# A part's rows.npz: everything but subject and take (the merge numbers those).
_PART_COLUMNS = {
    **_LOCATION,
    **{k: FIELDS[k][0] for k in INDEX_FIELDS if k not in ("subject", "take")},
}
VALID_ALL = 1 | 2 | 4


def _npy_header_bytes() -> int:
    buf = io.BytesIO()
    np.save(buf, np.zeros((), RECORD_DTYPE))
    return buf.tell() - RECORD_DTYPE.itemsize


_ROW_HEADER = _npy_header_bytes()  # every .row.npy has the same header: skip it when reading


def part_name(take_key: str) -> str:
    """A folder and WebDataset key prefix for a take: readable, no dots, unique per take key."""
    slug = re.sub(r"[^A-Za-z0-9_-]+", "-", take_key).strip("-")[:60] or "take"
    return f"{slug}-{hashlib.sha1(take_key.encode()).hexdigest()[:8]}"


def _check_clip(arrays: dict[str, Any]) -> dict[str, npt.NDArray[Any]]:
    n = int(np.shape(arrays["frame"])[0])
    rows: dict[str, npt.NDArray[Any]] = {}
    for name, a in arrays.items():
        dtype, shape = FIELDS[name]
        arr = np.asarray(a)
        if arr.shape != (n, *shape):
            raise ConfigError(f"clip field {name!r} has shape {arr.shape}, need {(n, *shape)}")
        rows[name] = arr.astype(dtype, copy=False)
    if n > 1 and not np.all(np.diff(rows["frame"]) == 1):
        raise ConfigError("a clip's frame numbers must be consecutive (step 1)")
    return rows


class _TarShard:
    """One open tar shard; members written with fixed metadata so a rebuild is byte-equal."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._tar = tarfile.open(path, "w", format=tarfile.GNU_FORMAT)
        self.n_frames = 0

    def add(self, name: str, data: bytes) -> int:
        """Append a member; returns the byte offset of its data in the file."""
        info = tarfile.TarInfo(name)
        info.size, info.mtime, info.mode = len(data), 0, 0o644
        self._tar.addfile(info, io.BytesIO(data))
        blocks = -(-len(data) // TAR_BLOCK)
        return self._tar.offset - blocks * TAR_BLOCK

    def close(self) -> None:
        self._tar.close()


class PartWriter:
    """Writes the clips of one take (one part) as tar shards of about ``frames_per_shard``.

    Everything goes to a hidden folder beside the final one; :meth:`close` renames it into
    place (replacing what an earlier, failed attempt left), :meth:`abort` removes it. A clip is
    never split across shards (a shard closes after the clip that fills it).
    """

    def __init__(
        self,
        parts_dir: Path | str,
        subject: str,
        take: str,
        frames_per_shard: int = 4096,
        info: dict[str, Any] | None = None,
    ) -> None:
        if frames_per_shard < 1:
            raise ConfigError(f"frames_per_shard must be >= 1, got {frames_per_shard}")
        self.parts_dir = Path(parts_dir)
        self.name = part_name(take)
        self.subject, self.take = subject, take
        self.frames_per_shard = frames_per_shard
        self.info = dict(info or {})
        self.final = self.parts_dir / self.name
        self.tmp = self.parts_dir / f".{self.name}.tmp-{uuid.uuid4().hex[:12]}"
        self.tmp.mkdir(parents=True)
        self._shard: _TarShard | None = None
        self._shards: list[dict[str, Any]] = []
        self._rows: dict[str, list[npt.NDArray[Any]]] = {}
        self._clips = 0
        self.n_frames = 0

    def __enter__(self) -> PartWriter:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def append_clip(self, utterance: npt.ArrayLike | None = None, **arrays: Any) -> int:
        """Append ``n`` consecutive frames as one clip (``FRAME_FIELDS``, optionally
        ``EXTRA_FIELDS`` and ``utterance``); returns the clip's number within the part.

        Raises:
            ConfigError: for a missing or unknown field, an array of the wrong shape, or frame
                numbers that do not step by 1.
        """
        unknown = set(arrays) - set(FRAME_FIELDS) - set(EXTRA_FIELDS)
        missing = set(FRAME_FIELDS) - set(arrays)
        if unknown or missing:
            raise ConfigError(f"clip fields: unknown {sorted(unknown)}, missing {sorted(missing)}")
        n = int(np.shape(arrays["frame"])[0])
        for k in EXTRA_FIELDS:
            if arrays.get(k) is None:
                arrays[k] = np.full(n, _EXTRA_DEFAULTS[k])
        arrays["utterance"] = np.full(n, -1) if utterance is None else utterance
        rows = _check_clip(arrays)
        if self._shard is None:
            self._shard = _TarShard(self.tmp / f"shard-{len(self._shards):05d}.tar")
        rec = np.zeros(n, RECORD_DTYPE)
        for k in (*RECORD_FIELDS, *_SCALARS):
            rec[k] = rows[k]
        rec["clip_in_part"] = self._clips
        loc = {k: np.zeros(n, t) for k, t in _LOCATION.items()}
        shard = self._shard
        for i in range(n):
            key = f"{self.name}_{int(rows['frame'][i]):09d}"
            png = _encode_png(rows["crop"][i])
            loc["crop_offset"][i] = shard.add(f"{key}.crop.png", png)
            loc["crop_size"][i] = len(png)
            buf = io.BytesIO()
            np.save(buf, rec[i])
            loc["row_offset"][i] = shard.add(f"{key}.row.npy", buf.getvalue()) + _ROW_HEADER
        loc["shard"][:] = len(self._shards)
        shard.n_frames += n
        for k, v in loc.items():
            self._rows.setdefault(k, []).append(v)
        for k in ("valid", "utterance", "frame", *EXTRA_FIELDS):
            self._rows.setdefault(k, []).append(rows[k])
        self._rows.setdefault("clip", []).append(np.full(n, self._clips, np.int64))
        self._clips += 1
        self.n_frames += n
        if shard.n_frames >= self.frames_per_shard:
            self._close_shard()
        return self._clips - 1

    def _close_shard(self) -> None:
        if self._shard is None:
            return
        self._shard.close()
        self._shards.append({"file": self._shard.path.name, "n_frames": self._shard.n_frames})
        self._shard = None

    def close(self) -> Path:
        """Finish the part and move it into place; returns its folder."""
        self._close_shard()
        cols = {
            k: np.concatenate(self._rows[k]) if k in self._rows else np.zeros(0, t)
            for k, t in _PART_COLUMNS.items()
        }
        np.savez(self.tmp / "rows.npz", **cols)
        meta = {
            "format": SHARD_FORMAT, "version": SHARD_VERSION, "name": self.name,
            "subject": self.subject, "take": self.take, "n_frames": self.n_frames,
            "clips": self._clips, "shards": self._shards, "made_by": made_by(), **self.info,
        }  # fmt: skip
        (self.tmp / "part.json").write_text(json.dumps(meta, indent=1))
        if self.final.exists():  # an earlier attempt finished after all, or is a leftover
            shutil.rmtree(self.final)
        os.replace(self.tmp, self.final)
        return self.final

    def abort(self) -> None:
        if self._shard is not None:
            self._shard.close()
            self._shard = None
        shutil.rmtree(self.tmp, ignore_errors=True)


def _encode_png(crop: npt.NDArray[np.uint8]) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", crop, [cv2.IMWRITE_PNG_COMPRESSION, PNG_LEVEL])
    if not ok:
        raise ConfigError("PNG encoding of a crop failed", hint="Check the crop is 2-D uint8.")
    return bytes(buf.tobytes())


def read_part(part_dir: Path | str) -> dict[str, Any]:
    """A finished part's ``part.json``.

    Raises:
        ConfigError: if the part is missing or unfinished.
    """
    p = Path(part_dir) / "part.json"
    if not p.is_file():
        raise ConfigError(
            f"{Path(part_dir)} is not a finished part (no part.json).",
            hint="Rebuild that take (its build task failed or is still running).",
        )
    meta: dict[str, Any] = json.loads(p.read_text())
    return meta


def merge_parts(
    out_dir: Path | str, names: Sequence[str], info: dict[str, Any] | None = None
) -> Path:
    """Write the index of ``out_dir`` from its finished parts ``names``, in that order.

    Subjects and takes are numbered in order of first appearance; clips get global numbers.

    Raises:
        ConfigError: an unfinished part, or a take given twice.
    """
    out = Path(out_dir)
    subjects: list[str] = []
    takes: list[str] = []
    shards: list[dict[str, Any]] = []
    parts: list[dict[str, Any]] = []
    cols: dict[str, list[npt.NDArray[Any]]] = {}
    next_clip = 0
    for name in names:
        meta = read_part(out / "parts" / name)
        if meta["take"] in takes:
            raise ConfigError(f"take {meta['take']!r} is in two parts", hint="Pass each take once.")
        if meta["subject"] not in subjects:
            subjects.append(meta["subject"])
        takes.append(meta["take"])
        with np.load(out / "parts" / name / "rows.npz", allow_pickle=False) as z:
            rows = {k: z[k] for k in z.files}
        n = int(meta["n_frames"])
        rows["shard"] = rows["shard"].astype(np.int32) + len(shards)
        rows["clip"] = rows["clip"].astype(np.int64) + next_clip
        rows["subject"] = np.full(n, subjects.index(meta["subject"]), np.int32)
        rows["take"] = np.full(n, len(takes) - 1, np.int32)
        next_clip += int(meta["clips"])
        shards += [{"file": f"parts/{name}/{s['file']}", "n_frames": s["n_frames"]}
                   for s in meta["shards"]]  # fmt: skip
        parts.append({"name": name, "take": meta["take"], "n_frames": n,
                      "made_by": meta.get("made_by", {})})  # fmt: skip
        for k, v in rows.items():
            cols.setdefault(k, []).append(v)
    tmp = out / f".index.tmp-{uuid.uuid4().hex[:12]}"
    tmp.mkdir(parents=True)
    dtypes = {**{k: FIELDS[k][0] for k in INDEX_FIELDS}, **_LOCATION}
    for k, t in dtypes.items():
        arr = np.concatenate(cols[k]) if k in cols else np.zeros(0)
        np.save(tmp / f"{k}.npy", arr.astype(t))
    if (out / "index").exists():
        shutil.rmtree(out / "index")
    os.replace(tmp, out / "index")
    index = {
        "format": SHARD_FORMAT,
        "version": SHARD_VERSION,
        "fields": _fields_json(),
        "crop_codec": "png",
        "record_dtype": RECORD_DTYPE.descr,
        "subjects": subjects,
        "takes": takes,
        "parts": parts,
        "shards": shards,
        "n_frames": int(sum(p["n_frames"] for p in parts)),
        "merged_by": made_by(),
        **(info or {}),
    }
    tmp_json = out / "index.json.tmp"
    tmp_json.write_text(json.dumps(index, indent=1))
    os.replace(tmp_json, out / "index.json")
    return out


def _fields_json() -> dict[str, Any]:
    return {k: {"dtype": d.str, "shape": list(s)} for k, (d, s) in FIELDS.items()}


class ShardWriter:
    """Writes clips of any number of takes, one part per take; the merged index on close.

    The serial writer (tests, synthetic data): the dataset builder writes a
    :class:`PartWriter` per take itself so takes can be built in parallel. Use as a context
    manager. Raises ``ConfigError`` if ``out_dir`` already holds an index (no silent
    overwrite).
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
        self._parts: dict[str, PartWriter] = {}
        self._clips = 0

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if exc_type is None:
            self.close()
        else:
            for p in self._parts.values():
                p.abort()

    def append_clip(self, subject: str, take: str, **arrays: Any) -> int:
        """Append ``n`` consecutive frames of one take as one clip; returns the global clip id.

        Raises:
            ConfigError: for an array of the wrong shape or frame numbers that do not step by 1.
        """
        part = self._parts.get(take)
        if part is None:
            part = PartWriter(self.out_dir / "parts", subject, take, self.frames_per_shard)
            self._parts[take] = part
        part.append_clip(**arrays)
        self._clips += 1
        return self._clips - 1

    def close(self) -> None:
        for p in self._parts.values():
            p.close()
        merge_parts(self.out_dir, [p.name for p in self._parts.values()])


class ShardSet:
    """A data directory: the merged index memory-mapped, the tar shards read by offset.

    Reads use ``os.pread`` on file descriptors opened on first use, so one ShardSet may be
    used from forked DataLoader workers (no shared file position). Few files stay open: the
    index columns and the shards actually read.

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
        if index.get("fields") != _fields_json():
            raise ConfigError(
                f"{index_path} has another field layout.", hint="Rebuild the dataset."
            )
        self.index = index
        self.subjects: list[str] = index["subjects"]
        self.takes: list[str] = index["takes"]
        self.shard_files: list[Path] = [self.data_dir / s["file"] for s in index["shards"]]
        self._cols = {
            k: np.load(self.data_dir / "index" / f"{k}.npy", mmap_mode="r")
            for k in (*INDEX_FIELDS, *_LOCATION)
        }
        self._fds: dict[int, int] = {}
        self._pid = os.getpid()

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_fds"] = {}
        return state

    def __del__(self) -> None:
        for fd in getattr(self, "_fds", {}).values():
            if getattr(self, "_pid", None) == os.getpid():
                try:
                    os.close(fd)
                except OSError:
                    pass

    @property
    def n_frames(self) -> int:
        return int(self._cols["frame"].shape[0])

    @property
    def n_shards(self) -> int:
        return len(self.shard_files)

    def _fd(self, shard: int) -> int:
        if self._pid != os.getpid():  # forked: the parent's descriptors are not ours to reuse
            self._fds, self._pid = {}, os.getpid()
        fd = self._fds.get(shard)
        if fd is None:
            fd = self._fds[shard] = os.open(self.shard_files[shard], os.O_RDONLY)
        return fd

    def column(self, field: str) -> npt.NDArray[Any]:
        """A whole field as one in-memory array (index columns directly; others read)."""
        if field in self._cols and field in FIELDS:
            return np.asarray(self._cols[field])
        return self.gather(field, np.arange(self.n_frames))

    def sample_starts(
        self, clip_len: int = 2, subjects: Sequence[str] | None = None
    ) -> npt.NDArray[np.int64]:
        """Global rows ``i`` where rows ``i .. i + clip_len - 1`` are one clip's consecutive frames.

        ``subjects`` restricts to those subjects' rows (names from ``self.subjects``).
        """
        clip = self.column("clip")
        subject = self.column("subject")
        shard_of = np.asarray(self._cols["shard"])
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

    def read(self, fields: Sequence[str], rows: npt.ArrayLike) -> dict[str, npt.NDArray[Any]]:
        """Several fields at global ``rows`` (any shape), each record read once."""
        rows = np.asarray(rows, np.int64)
        flat = rows.reshape(-1)
        out: dict[str, npt.NDArray[Any]] = {}
        rec_fields = [f for f in fields if f in RECORD_FIELDS]
        if rec_fields:
            recs = self._records(flat)
            for f in rec_fields:
                out[f] = np.ascontiguousarray(recs[f])  # a field of a record array is strided
        if "crop" in fields:
            out["crop"] = self._crops(flat)
        for f in fields:
            if f in out:
                continue
            if f not in FIELDS:
                raise ConfigError(f"unknown field {f!r}", hint=f"Fields: {sorted(FIELDS)}.")
            out[f] = np.asarray(self._cols[f][flat])
        return {f: out[f].reshape(*rows.shape, *FIELDS[f][1]) for f in fields}

    def gather(self, field: str, rows: npt.ArrayLike) -> npt.NDArray[Any]:
        """``field`` at global ``rows`` (any shape)."""
        return self.read([field], rows)[field]

    def _order(self, flat: npt.NDArray[np.int64], offset: str) -> npt.NDArray[np.int64]:
        # reads in file order are kinder to the page cache and to network file systems
        return np.lexsort(
            (np.asarray(self._cols[offset][flat]), np.asarray(self._cols["shard"][flat]))
        )

    def _records(self, flat: npt.NDArray[np.int64]) -> npt.NDArray[Any]:
        out = np.empty(flat.size, RECORD_DTYPE)
        size = RECORD_DTYPE.itemsize
        shard, off = self._cols["shard"], self._cols["row_offset"]
        for i in self._order(flat, "row_offset"):
            r = int(flat[i])
            out[i] = np.frombuffer(
                os.pread(self._fd(int(shard[r])), size, int(off[r])), RECORD_DTYPE
            )[0]
        return out

    def _crops(self, flat: npt.NDArray[np.int64]) -> npt.NDArray[np.uint8]:
        import cv2

        out = np.empty((flat.size, CROP_PX, CROP_PX), np.uint8)
        shard, off, size = self._cols["shard"], self._cols["crop_offset"], self._cols["crop_size"]
        for i in self._order(flat, "crop_offset"):
            r = int(flat[i])
            data = os.pread(self._fd(int(shard[r])), int(size[r]), int(off[r]))
            out[i] = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        return out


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


BATCH_FIELDS = ("crop", "logmel", "blendshapes", "head_pose", "landmarks", "valid")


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
        g = self.shards.read(BATCH_FIELDS, rows)
        return ClipBatch(
            crop=g["crop"],
            logmel=g["logmel"][:, :, : self.audio_frames].astype(np.float32),
            blendshapes=g["blendshapes"],
            head_pose=g["head_pose"],
            landmarks=g["landmarks"],
            valid=g["valid"],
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
