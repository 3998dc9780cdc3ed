"""The tar shard format: WebDataset reads it as training does, parts land whole, order is fixed."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from capture.errors import ConfigError
from inference.shards import (
    RECORD_DTYPE,
    PartWriter,
    ShardSet,
    make_synthetic_shards,
    merge_parts,
    read_part,
)
from inference.train import TrainConfig, read_checkpoint, train


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_synthetic_shards(
        tmp_path_factory.mktemp("s") / "d", n_subjects=2, n_frames=90, seed=3,
        frames_per_take=45, frames_per_shard=20,
    )  # fmt: skip


def _clip(n: int, first: int = 0, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "crop": rng.integers(0, 255, (n, 128, 128), dtype=np.uint8),
        "logmel": rng.normal(-5, 2, (n, 21, 40)).astype(np.float16),
        "blendshapes": rng.random((n, 52)).astype(np.float32),
        "head_pose": rng.normal(size=(n, 6)).astype(np.float32),
        "landmarks": rng.random((n, 68, 2)).astype(np.float32),
        "valid": np.full(n, 7, np.uint8),
        "frame": np.arange(first, first + n),
        "t_host_ns": np.arange(n) * 16_666_667 + 10**9,
        "bilabial": np.arange(n) % 3 == 0,
    }


def test_webdataset_streams_the_same_frames_training_reads(data: Path) -> None:
    import webdataset as wds

    s = ShardSet(data)
    assert s.n_shards == 4  # one per take (a clip never spans shards): split across workers
    urls = [str(p) for p in s.shard_files]
    seen = 0
    frame, take = s.column("frame"), s.column("take")
    for sample in wds.WebDataset(urls, shardshuffle=False, empty_check=False).decode("l8"):
        part, f = sample["__key__"].rsplit("_", 1)
        t = next(i for i, p in enumerate(s.index["parts"]) if p["name"] == part)
        row = int(np.flatnonzero((take == t) & (frame == int(f)))[0])
        assert np.array_equal(sample["crop.png"], s.gather("crop", [row])[0])
        rec = sample["row.npy"]  # WebDataset's own .npy decoder
        assert rec.dtype == RECORD_DTYPE and rec.shape == ()
        for k in ("logmel", "blendshapes", "head_pose", "landmarks"):
            assert np.array_equal(rec[k], s.gather(k, [row])[0]), k
        assert int(rec["frame"]) == int(f)
        seen += 1
    assert seen == s.n_frames


def test_a_part_appears_whole_or_not_at_all_and_a_retry_replaces_it(tmp_path: Path) -> None:
    parts = tmp_path / "ds" / "parts"
    w = PartWriter(parts, "alice", "alice/t0", frames_per_shard=4)
    w.append_clip(**_clip(5))
    w.abort()  # the task died: nothing is left, not even the temporary folder
    assert not parts.exists() or list(parts.iterdir()) == []
    with pytest.raises(ConfigError, match="not a finished part"):
        read_part(parts / w.name)
    # a first attempt that finished, then a retry that writes it again
    for seed in (1, 2):
        with PartWriter(parts, "alice", "alice/t0", frames_per_shard=4) as w:
            w.append_clip(**_clip(5, seed=seed))
            w.append_clip(**_clip(3, first=10, seed=seed))
    assert [p.name for p in parts.iterdir()] == [w.name]  # no temporary folder left over
    meta = read_part(parts / w.name)
    assert meta["made_by"]["host"] and meta["made_by"]["avrig_version"]
    assert meta["n_frames"] == 8 and [x["n_frames"] for x in meta["shards"]] == [5, 3]
    with PartWriter(parts, "bob", "bob/t0") as b:
        b.append_clip(**_clip(4, seed=9))
    merge_parts(tmp_path / "ds", [b.name, w.name])  # the order given is the row order
    s = ShardSet(tmp_path / "ds")
    assert s.takes == ["bob/t0", "alice/t0"] and s.subjects == ["bob", "alice"]
    assert s.column("clip").tolist() == [0] * 4 + [1] * 5 + [2] * 3
    assert np.array_equal(
        s.gather("crop", np.arange(4, 9)), _clip(5, seed=2)["crop"]
    )  # the retry's
    assert s.column("bilabial")[4:9].tolist() == (np.arange(5) % 3 == 0).tolist()
    assert s.column("t_host_ns")[4] == 10**9 and np.isnan(s.column("audio_s")).all()
    index = json.loads((tmp_path / "ds" / "index.json").read_text())
    assert index["version"] == 2 and index["n_frames"] == 12
    with pytest.raises(ConfigError, match="two parts"):
        merge_parts(tmp_path / "ds", [b.name, b.name])


def test_loader_workers_and_a_mid_epoch_resume_change_nothing(data: Path, tmp_path: Path) -> None:
    def cfg(out: str, steps: int, workers: int) -> TrainConfig:
        return TrainConfig(data, tmp_path / out, steps=steps, batch_size=2, log_every=1,
                           checkpoint_every=2, progress=False, audio_drop=0.3, video_drop=0.3,
                           num_threads=1, loader_workers=workers, prefetch=2)  # fmt: skip

    straight = train(cfg("a", 4, 0))
    train(cfg("b", 2, 2))
    resumed = train(cfg("b", 4, 1))
    assert resumed.resumed_from == 2
    wa, _ = read_checkpoint(straight.checkpoint)
    wb, _ = read_checkpoint(resumed.checkpoint)
    for k, v in wa["model"].items():
        assert torch.equal(v, wb["model"][k]), k
    assert [h["loss"] for h in straight.history] == [h["loss"] for h in resumed.history]
