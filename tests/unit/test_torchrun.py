"""`torchrun -m avrig train` across two "nodes": two torchrun agents on 127.0.0.1 (gloo, CPU).

The two-node run with batch 2 per process ends at the weights of one process with batch 4,
and a run whose second node is killed mid-way (its whole torchrun agent) and replaced by a
new one restarts (``--max-restarts``), resumes from rank 0's last checkpoint and still ends
there.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from inference.shards import make_synthetic_shards
from inference.train import TrainConfig, Trainer, read_checkpoint
from tests.cluster import REPO, free_port

pytestmark = pytest.mark.slow

RUN_TIMEOUT_S = 400


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_synthetic_shards(
        tmp_path_factory.mktemp("d") / "data", n_subjects=2, n_frames=60, seed=2
    )


def _single(data: Path, out: Path, steps: int) -> dict[str, torch.Tensor]:
    cfg = TrainConfig(data, out, audio_drop=0.3, video_drop=0.3, steps=steps, batch_size=4,
                      num_threads=1, checkpoint_every=1000, progress=False)  # fmt: skip
    tr = Trainer(cfg)
    tr.run()
    return tr.net.state_dict()


def _node(
    data: Path, out: Path, port: int, steps: int, log: Path, restarts: int = 0
) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PYTHONPATH": str(REPO), "GLOO_SOCKET_IFNAME": "lo",
           "OMP_NUM_THREADS": "1", "DEPTHAI_TELEMETRY": "0"}  # fmt: skip
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--nnodes", "2", "--nproc-per-node", "1",
        "--rdzv-backend", "c10d", "--rdzv-endpoint", f"127.0.0.1:{port}", "--rdzv-id", "avrig",
        "--local-addr", "127.0.0.1", "--max-restarts", str(restarts),
        "-m", "avrig", "train", "--data", str(data), "--out", str(out), "--steps", str(steps),
        "--batch", "2", "--threads", "1", "--audio-drop", "0.3", "--video-drop", "0.3",
        "--checkpoint-every", "2", "--no-progress",
    ]  # fmt: skip
    f = open(log, "ab")
    return subprocess.Popen(cmd, env=env, stdout=f, stderr=subprocess.STDOUT,
                            start_new_session=True, cwd=REPO)  # fmt: skip


def _wait(procs: list[subprocess.Popen[bytes]], logs: list[Path]) -> None:
    deadline = time.monotonic() + RUN_TIMEOUT_S
    try:
        for p in procs:
            p.wait(timeout=max(1.0, deadline - time.monotonic()))
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
    text = "\n".join(log.read_text(errors="replace")[-3000:] for log in logs)
    assert all(p.returncode == 0 for p in procs), text


def _final_weights(out: Path, steps: int) -> dict[str, torch.Tensor]:
    tensors, meta = read_checkpoint(out / "checkpoints" / f"step-{steps:07d}.pt")
    assert meta["world_size"] == 2 and meta["step"] == steps
    return tensors["model"]


def _close(
    a: dict[str, torch.Tensor], b: dict[str, torch.Tensor], init: dict[str, torch.Tensor]
) -> None:
    moved = 0.0
    for k in b:
        assert torch.allclose(a[k], b[k], atol=2e-6, rtol=1e-4), f"{k} differs"
        moved = max(moved, float((b[k] - init[k]).abs().max()))
    assert moved > 1e-4  # the weights moved, so agreeing means something


def _init(data: Path, out: Path) -> dict[str, torch.Tensor]:
    cfg = TrainConfig(data, out, steps=1, batch_size=4, num_threads=1, progress=False)
    return {k: v.clone() for k, v in Trainer(cfg).net.state_dict().items()}


def test_two_torchrun_nodes_agree_with_one_process(data: Path, tmp_path: Path) -> None:
    steps, port = 3, free_port()
    logs = [tmp_path / "a.log", tmp_path / "b.log"]
    procs = [_node(data, tmp_path / "run", port, steps, log) for log in logs]
    _wait(procs, logs)
    assert (tmp_path / "run" / "model.onnx").is_file()  # rank 0 exported once
    _close(_final_weights(tmp_path / "run", steps), _single(data, tmp_path / "one", steps),
           _init(data, tmp_path / "i"))  # fmt: skip


def test_a_lost_node_is_replaced_and_the_run_resumes(data: Path, tmp_path: Path) -> None:
    steps, port = 8, free_port()
    run = tmp_path / "run"
    logs = [tmp_path / "a.log", tmp_path / "b.log", tmp_path / "c.log"]
    a = _node(data, run, port, steps, logs[0], restarts=2)
    time.sleep(2.0)  # a hosts the rendezvous store: the node we kill must not be it
    b = _node(data, run, port, steps, logs[1], restarts=2)
    deadline = time.monotonic() + RUN_TIMEOUT_S
    while not (run / "checkpoints" / "step-0000002.json").exists():
        assert a.poll() is None and b.poll() is None, logs[0].read_text()[-3000:]
        assert time.monotonic() < deadline, "no checkpoint at step 2"
        time.sleep(0.2)
    os.killpg(b.pid, signal.SIGKILL)  # node b is gone: its agent and its trainer
    b.wait()
    c = _node(data, run, port, steps, logs[2], restarts=2)  # the replacement machine
    _wait([a, c], [logs[0], logs[2]])
    text = logs[0].read_text() + logs[2].read_text()
    assert "resumed from step" in text, text[-3000:]
    _close(_final_weights(run, steps), _single(data, tmp_path / "one", steps),
           _init(data, tmp_path / "i"))  # fmt: skip
