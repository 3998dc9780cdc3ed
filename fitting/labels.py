"""The labels sidecar ``<take>.labels.mcap``: per RGB frame, at the frame's host time.

| topic | schema | content |
|---|---|---|
| ``/labels/blendshapes`` | ``avrig.BlendshapeLabel`` | 52 ARKit values, quality and how the frame was fitted |
| ``/labels/head_pose`` | ``avrig.HeadPoseLabel`` | axis-angle (rad) + translation (mm), camera frame |
| ``/labels/landmarks`` | ``foxglove.ImageAnnotations`` | the fitted rig's 68 landmarks projected, in RGB pixels (overlays ``/rgb`` in Foxglove) |

The metadata record ``avrig.labels`` holds the rig's provenance, the landmark source, the
fit configuration and the software version. A take is never rewritten: labels go beside it,
written to a temporary name and renamed when complete, so a label file that exists is whole.
"""

from __future__ import annotations

import functools
import json
import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2

from fitting.arkit import BLENDSHAPE_NAMES
from sync.session_schema import file_descriptor_set, ns_to_timestamp, timestamp_to_ns

TOPIC_BLENDSHAPES = "/labels/blendshapes"
TOPIC_HEAD_POSE = "/labels/head_pose"
TOPIC_LANDMARKS = "/labels/landmarks"
META_LABELS = "avrig.labels"
LABELS_PROFILE = "avrig.labels"


def labels_path(take: str | os.PathLike[str]) -> Path:
    """``DIR/S/T.mcap`` -> ``DIR/S/T.labels.mcap``."""
    p = Path(take)
    return p.with_name(p.name.removesuffix(".mcap") + ".labels.mcap")


def _labels_file_proto() -> descriptor_pb2.FileDescriptorProto:
    """``avrig/labels.proto``. Field numbers are the contract: never renumber, only add."""
    t = descriptor_pb2.FieldDescriptorProto
    f = descriptor_pb2.FileDescriptorProto(
        name="avrig/labels.proto",
        package="avrig",
        syntax="proto3",
        dependency=["google/protobuf/timestamp.proto"],
    )

    def message(name: str, fields: list[tuple[str, int, int, bool, str | None]]) -> None:
        m = f.message_type.add(name=name)
        for fname, number, ftype, repeated, type_name in fields:
            fd = m.field.add(
                name=fname,
                number=number,
                type=ftype,
                label=t.LABEL_REPEATED if repeated else t.LABEL_OPTIONAL,
            )
            if type_name:
                fd.type_name = type_name

    common = [
        (
            "timestamp",
            1,
            t.TYPE_MESSAGE,
            False,
            ".google.protobuf.Timestamp",
        ),  # RGB frame host time
        ("rgb_seq", 2, t.TYPE_UINT32, False, None),
    ]
    message(
        "BlendshapeLabel",
        [
            *common,
            (
                "values",
                3,
                t.TYPE_FLOAT,
                True,
                None,
            ),  # 52, ARKit order (channel metadata names them)
            ("trusted", 4, t.TYPE_BOOL, False, None),  # passed the quality gate
            ("reason", 5, t.TYPE_STRING, False, None),  # why not trusted
            ("icp_fitness", 6, t.TYPE_FLOAT, False, None),
            ("icp_rmse_mm", 7, t.TYPE_FLOAT, False, None),
            ("landmark_px", 8, t.TYPE_FLOAT, False, None),
            (
                "source",
                9,
                t.TYPE_STRING,
                False,
                None,
            ),  # "depth+landmarks", "depth", "landmarks", "interpolated"
            ("depth_seq", 10, t.TYPE_INT64, False, None),  # depth frame fitted, -1 for none
            ("rgb_segment", 11, t.TYPE_UINT32, False, None),  # the frame's clock segment
        ],
    )
    message(
        "HeadPoseLabel",
        [
            *common,
            ("rotation", 3, t.TYPE_DOUBLE, True, None),  # axis-angle rx ry rz, radians
            ("translation_mm", 4, t.TYPE_DOUBLE, True, None),  # tx ty tz
            ("trusted", 5, t.TYPE_BOOL, False, None),
            ("rgb_segment", 6, t.TYPE_UINT32, False, None),
        ],
    )
    return f


@functools.cache
def _classes() -> dict[str, Any]:
    pool = descriptor_pool.DescriptorPool()
    ts = descriptor_pb2.FileDescriptorProto()
    timestamp_pb2.DESCRIPTOR.CopyToProto(ts)
    pool.Add(ts)
    pool.Add(_labels_file_proto())
    out = {n: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"avrig.{n}"))
           for n in ("BlendshapeLabel", "HeadPoseLabel")}  # fmt: skip
    from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations

    out["ImageAnnotations"] = ImageAnnotations
    return out


@dataclass(frozen=True)
class FrameLabel:
    """The label of one RGB frame.

    The frame is the take's RGB message at log time ``t_host_ns`` (the key a label is
    matched by); ``(rgb_segment, rgb_seq)`` names it too: the sequence number alone repeats
    after a camera reset (its next clock segment numbers from 0 again).
    """

    t_host_ns: int
    rgb_seq: int
    blendshapes: npt.NDArray[np.float32]  # (52,)
    head_pose: npt.NDArray[np.float64]  # (6,)
    landmarks_px: npt.NDArray[np.float64]  # (68, 2)
    trusted: bool
    reason: str = ""
    icp_fitness: float = float("nan")
    icp_rmse_mm: float = float("nan")
    landmark_px: float = float("nan")
    source: str = ""
    depth_seq: int = -1
    rgb_segment: int = 0


class LabelsWriter:
    """Writes a labels sidecar; the file appears under its final name only when closed."""

    def __init__(self, path: str | os.PathLike[str], metadata: Mapping[str, Any]) -> None:
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self._tmp = self.path.with_name(self.path.name + ".partial")
        self._file = open(self._tmp, "wb")
        self._mcap = Writer(self._file, chunk_size=1 << 20, compression=CompressionType.ZSTD)
        self._mcap.start(profile=LABELS_PROFILE, library="avrig")
        classes = _classes()
        self._cls = classes
        self._channels: dict[str, int] = {}
        for topic, name, extra in (
            (TOPIC_BLENDSHAPES, "BlendshapeLabel", {"names": ",".join(BLENDSHAPE_NAMES)}),
            (TOPIC_HEAD_POSE, "HeadPoseLabel", {"frame_id": "rgb"}),
            (TOPIC_LANDMARKS, "ImageAnnotations", {"layout": "ibug68"}),
        ):
            cls = classes[name]
            sid = self._mcap.register_schema(
                name=cls.DESCRIPTOR.full_name,
                encoding="protobuf",
                data=file_descriptor_set(cls.DESCRIPTOR),
            )
            self._channels[topic] = self._mcap.register_channel(
                topic=topic, message_encoding="protobuf", schema_id=sid, metadata=extra
            )
        self._mcap.add_metadata(
            META_LABELS,
            {k: v if isinstance(v, str) else json.dumps(v) for k, v in metadata.items()},
        )
        self.count = 0

    def write(self, label: FrameLabel) -> None:
        c = self._cls
        ts = ns_to_timestamp(label.t_host_ns)
        bs = c["BlendshapeLabel"](
            rgb_seq=label.rgb_seq, values=[float(v) for v in label.blendshapes],
            trusted=label.trusted, reason=label.reason, icp_fitness=label.icp_fitness,
            icp_rmse_mm=label.icp_rmse_mm, landmark_px=label.landmark_px, source=label.source,
            depth_seq=label.depth_seq, rgb_segment=label.rgb_segment,
        )  # fmt: skip
        hp = c["HeadPoseLabel"](
            rgb_seq=label.rgb_seq, rotation=[float(v) for v in label.head_pose[:3]],
            translation_mm=[float(v) for v in label.head_pose[3:]], trusted=label.trusted,
            rgb_segment=label.rgb_segment,
        )  # fmt: skip
        for m in (bs, hp):
            # this pool's Timestamp type is not the global one: copy the fields
            m.timestamp.seconds, m.timestamp.nanos = ts.seconds, ts.nanos
        ann = c["ImageAnnotations"]()
        pts = ann.points.add()
        pts.timestamp.CopyFrom(ts)
        pts.type = 1  # POINTS
        pts.thickness = 3.0
        pts.outline_color.g = 1.0
        pts.outline_color.a = 1.0
        for u, v in label.landmarks_px:
            p = pts.points.add()
            p.x, p.y = float(u), float(v)
        for topic, msg in ((TOPIC_BLENDSHAPES, bs), (TOPIC_HEAD_POSE, hp), (TOPIC_LANDMARKS, ann)):
            self._mcap.add_message(
                channel_id=self._channels[topic],
                log_time=label.t_host_ns,
                publish_time=label.t_host_ns,
                sequence=label.rgb_seq,
                data=msg.SerializeToString(),
            )
        self.count += 1

    def close(self) -> Path:
        """Finish the file and give it its final name."""
        self._mcap.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        os.replace(self._tmp, self.path)
        return self.path

    def abort(self) -> None:
        """Drop a partial file (on an error), leaving nothing that looks like labels."""
        self._file.close()
        self._tmp.unlink(missing_ok=True)


@dataclass(frozen=True)
class Labels:
    """A whole labels file as arrays, in RGB frame order.

    ``t_host_ns`` is each labelled frame's log time in the take (unique: the key to match a
    frame by, :meth:`row_of`); ``rgb_segment`` its clock segment (0 in a file written
    before segments, which reads as a take of one segment), ``rgb_seq`` its sequence
    number within that segment.
    """

    t_host_ns: npt.NDArray[np.int64]
    rgb_seq: npt.NDArray[np.int64]
    blendshapes: npt.NDArray[np.float32]  # (N, 52)
    head_pose: npt.NDArray[np.float64]  # (N, 6)
    landmarks_px: npt.NDArray[np.float64]  # (N, 68, 2)
    trusted: npt.NDArray[np.bool_]
    source: tuple[str, ...]
    icp_fitness: npt.NDArray[np.float32]
    icp_rmse_mm: npt.NDArray[np.float32]
    landmark_px: npt.NDArray[np.float32]
    metadata: dict[str, str]
    rgb_segment: npt.NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))

    def __len__(self) -> int:
        return int(self.rgb_seq.shape[0])

    def row_of(self) -> dict[int, int]:
        """Row of each label by its frame's log time."""
        return {int(t): i for i, t in enumerate(self.t_host_ns.tolist())}


def _iter(path: Path) -> Iterator[tuple[str, int, bytes]]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f)
        for _schema, channel, message in reader.iter_messages():
            yield channel.topic, message.log_time, message.data


def read_labels(path: str | os.PathLike[str]) -> Labels:
    """Read a labels sidecar into arrays."""
    from mcap.reader import make_reader

    p = Path(path)
    with open(p, "rb") as f:
        meta: dict[str, str] = {}
        for m in make_reader(f).iter_metadata():
            if m.name == META_LABELS:
                meta = dict(m.metadata)
    c = _classes()
    # the three topics of a frame share its log time (the RGB frame's host time)
    rows: dict[int, dict[str, Any]] = {}
    kinds = {
        TOPIC_BLENDSHAPES: "BlendshapeLabel",
        TOPIC_HEAD_POSE: "HeadPoseLabel",
        TOPIC_LANDMARKS: "ImageAnnotations",
    }
    for topic, t_ns, data in _iter(p):
        if topic in kinds:
            rows.setdefault(t_ns, {})[topic] = c[kinds[topic]].FromString(data)
    times = sorted(t for t, r in rows.items() if len(r) == len(kinds))
    bs = [rows[t][TOPIC_BLENDSHAPES] for t in times]
    hp = [rows[t][TOPIC_HEAD_POSE] for t in times]
    lms = [rows[t][TOPIC_LANDMARKS] for t in times]
    seqs = [b.rgb_seq for b in bs]
    return Labels(
        t_host_ns=np.array([timestamp_to_ns(b.timestamp) for b in bs], dtype=np.int64).reshape(-1),
        rgb_seq=np.array(seqs, dtype=np.int64),
        blendshapes=np.array([list(b.values) for b in bs], dtype=np.float32).reshape(-1, 52),
        head_pose=np.array(
            [[*h.rotation, *h.translation_mm] for h in hp], dtype=np.float64
        ).reshape(-1, 6),
        landmarks_px=np.array(
            [[(q.x, q.y) for q in a.points[0].points] for a in lms], dtype=np.float64
        ).reshape(-1, 68, 2),
        trusted=np.array([b.trusted for b in bs], dtype=bool),
        source=tuple(b.source for b in bs),
        icp_fitness=np.array([b.icp_fitness for b in bs], dtype=np.float32),
        icp_rmse_mm=np.array([b.icp_rmse_mm for b in bs], dtype=np.float32),
        landmark_px=np.array([b.landmark_px for b in bs], dtype=np.float32),
        metadata=meta,
        rgb_segment=np.array([b.rgb_segment for b in bs], dtype=np.int64),
    )
