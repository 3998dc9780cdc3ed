"""The labels sidecar: round trip, whole-or-nothing, and readable without avrig."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from fitting.labels import FrameLabel, LabelsWriter, labels_path, read_labels


def _labels(n: int) -> list[FrameLabel]:
    rng = np.random.default_rng(0)
    return [
        FrameLabel(
            t_host_ns=5_000_000_000 + i * 16_666_667,
            rgb_seq=i,
            blendshapes=rng.random(52).astype(np.float32),
            head_pose=rng.normal(size=6),
            landmarks_px=rng.random((68, 2)) * 400,
            trusted=i % 3 != 0,
            reason="" if i % 3 else "ICP fitness 0.20 < 0.5",
            icp_fitness=0.9,
            source="depth" if i % 2 == 0 else "interpolated",
            depth_seq=i // 2 if i % 2 == 0 else -1,
        )
        for i in range(n)
    ]


def test_labels_path_sits_beside_the_take() -> None:
    assert labels_path("/x/s1/t01.mcap") == Path("/x/s1/t01.labels.mcap")


def test_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "t.labels.mcap"
    labels = _labels(30)
    w = LabelsWriter(path, {"rig": "s1", "landmark_source": "none"})
    for label in labels:
        w.write(label)
    assert not path.exists()  # only a .partial until closed
    w.close()
    got = read_labels(path)
    assert len(got) == 30
    assert np.array_equal(got.rgb_seq, np.arange(30))
    assert np.allclose(got.blendshapes, np.stack([x.blendshapes for x in labels]))
    assert np.allclose(got.head_pose, np.stack([x.head_pose for x in labels]))
    assert np.allclose(got.landmarks_px, np.stack([x.landmarks_px for x in labels]), atol=1e-9)
    assert list(got.trusted) == [x.trusted for x in labels]
    assert got.metadata["landmark_source"] == "none"


def test_an_aborted_file_leaves_nothing(tmp_path: Path) -> None:
    path = tmp_path / "t.labels.mcap"
    w = LabelsWriter(path, {})
    w.write(_labels(1)[0])
    w.abort()
    assert list(tmp_path.iterdir()) == []


def test_labels_decode_with_mcap_and_protobuf_alone(tmp_path: Path) -> None:
    path = tmp_path / "t.labels.mcap"
    w = LabelsWriter(path, {})
    for label in _labels(4):
        w.write(label)
    w.close()
    script = f"""
import sys
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
assert not any(m.split('.')[0] in ('fitting', 'sync', 'capture') for m in sys.modules)
topics = {{}}
with open({str(path)!r}, 'rb') as f:
    for _s, ch, _m, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
        topics.setdefault(ch.topic, []).append(msg)
assert len(topics['/labels/blendshapes'][0].values) == 52
assert len(topics['/labels/head_pose'][0].rotation) == 3
assert len(topics['/labels/landmarks'][0].points[0].points) == 68
print('ok', sorted(topics))
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("ok")
