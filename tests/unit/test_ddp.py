"""DDP on the CPU: two gloo ranks on 127.0.0.1 equal one process with the doubled batch."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import torch
import torch.multiprocessing as mp

from inference.shards import make_synthetic_shards
from inference.train import TrainConfig, Trainer

STEPS = 3


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def config(data: Path, out: Path, batch_size: int) -> TrainConfig:
    return TrainConfig(
        data, out, audio_drop=0.3, video_drop=0.3, steps=STEPS, batch_size=batch_size,
        num_threads=1, log_every=1, checkpoint_every=100, progress=False,
    )  # fmt: skip


def _rank(rank: int, world: int, port: int, data: str, out: str) -> None:
    import torch.distributed as dist

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), GLOO_SOCKET_IFNAME="lo")
    dist.init_process_group(
        "gloo", rank=rank, world_size=world, init_method=f"tcp://127.0.0.1:{port}"
    )
    try:
        tr = Trainer(config(Path(data), Path(out), batch_size=2), rank=rank, world_size=world)
        tr.run()
        Path(out).mkdir(parents=True, exist_ok=True)  # rank 0 makes it when it checkpoints
        torch.save(tr.net.state_dict(), Path(out) / f"rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def test_two_ranks_agree_with_each_other_and_with_one_process(tmp_path):
    data = make_synthetic_shards(tmp_path / "data", n_subjects=2, n_frames=60, seed=2)
    mp.start_processes(
        _rank,
        args=(2, free_port(), str(data), str(tmp_path / "ddp")),
        nprocs=2,
        join=True,
        start_method="spawn",
    )
    w0 = torch.load(tmp_path / "ddp" / "rank0.pt", weights_only=True)
    w1 = torch.load(tmp_path / "ddp" / "rank1.pt", weights_only=True)
    single = Trainer(config(data, tmp_path / "single", batch_size=4))
    init = {k: v.clone() for k, v in single.net.state_dict().items()}
    single.run()
    ws = single.net.state_dict()
    moved = 0.0
    for k in w0:
        assert torch.equal(w0[k], w1[k]), f"ranks differ in {k}"
        assert torch.allclose(w0[k], ws[k], atol=2e-6, rtol=1e-4), (
            f"{k}: DDP != one process with batch 4"
        )
        moved = max(moved, float((ws[k] - init[k]).abs().max()))
    assert (
        moved > 1e-4
    )  # the weights did move (Adam: about lr per step), so the match means something
