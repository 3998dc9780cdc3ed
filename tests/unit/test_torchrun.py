"""`torchrun -m avrig train` across two "nodes": two torchrun agents on 127.0.0.1 (gloo, CPU).

The two-node run with batch 2 per process ends near the weights of one process with batch 4.
A run whose second node's training process is killed mid-way restarts on both nodes
(``--max-restarts``), and a run whose second node is lost whole (agent and trainer) goes on
when a replacement node joins; both resume from rank 0's last checkpoint and end at the
uninterrupted two-node run's weights.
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
    # TORCH_DISABLE_SHARE_RDZV_TCP_STORE: a fresh worker store each rendezvous round; the
    # shared one keeps the dead round's keys and the restarted ranks' gloo mesh never forms.
    env = {**os.environ, "PYTHONPATH": str(REPO), "GLOO_SOCKET_IFNAME": "lo",
           "OMP_NUM_THREADS": "1", "DEPTHAI_TELEMETRY": "0",
           "TORCH_DISABLE_SHARE_RDZV_TCP_STORE": "1"}  # fmt: skip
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
                _kill_tree(p.pid)
                p.wait()
    text = "\n".join(_errors(log) for log in logs)
    assert all(p.returncode == 0 for p in procs), text


def _descendants(pid: int) -> list[int]:
    """The processes below ``pid`` (from /proc: each process's parent)."""
    parent: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            parent[int(d.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        kids = [c for c, pp in parent.items() if pp == p]
        out += kids
        todo += kids
    return out


def _kill_tree(pid: int) -> None:
    for p in [pid, *_descendants(pid)]:
        try:
            os.kill(p, signal.SIGKILL)
        except ProcessLookupError:
            pass


def _errors(log: Path) -> str:
    """A log without its traceback frames: the messages that say what went wrong."""
    lines = log.read_text(errors="replace").splitlines()
    keep = [
        x for x in lines if not x.lstrip().startswith(("File ", "^", "~", "return ", "result ="))
    ]
    return f"--- {log.name}\n" + "\n".join(keep[-60:])


def _final_weights(out: Path, steps: int) -> dict[str, torch.Tensor]:
    tensors, meta = read_checkpoint(out / "checkpoints" / f"step-{steps:07d}.pt")
    assert meta["world_size"] == 2 and meta["step"] == steps
    return tensors["model"]


def _init(data: Path, out: Path) -> dict[str, torch.Tensor]:
    cfg = TrainConfig(data, out, steps=1, batch_size=4, num_threads=1, progress=False)
    return {k: v.clone() for k, v in Trainer(cfg).net.state_dict().items()}


STEPS = 8


@pytest.fixture(scope="module")
def two_nodes(data: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, torch.Tensor]:
    """The final weights of an uninterrupted two-node run of STEPS steps."""
    tmp = tmp_path_factory.mktemp("two")
    port = free_port()
    logs = [tmp / "a.log", tmp / "b.log"]
    _wait([_node(data, tmp / "run", port, STEPS, log) for log in logs], logs)
    assert (tmp / "run" / "model.onnx").is_file()  # rank 0 exported once
    return _final_weights(tmp / "run", STEPS)


def test_two_torchrun_nodes_agree_with_one_process(
    data: Path, two_nodes: dict[str, torch.Tensor], tmp_path: Path
) -> None:
    single = _single(data, tmp_path / "one", STEPS)
    init = _init(data, tmp_path / "i")
    # Per tensor, the distance between the two runs against how far training moved it: the
    # float sums of two ranks' all-reduced gradients and of one batch of 4 differ in order,
    # and Adam amplifies that where a gradient is near zero (2 % measured after 8 steps);
    # a sample seen twice or left out, or a wrong step, moves a tensor by 10 % or more.
    worst, moved = 0.0, 0.0
    for k, v in single.items():
        dist = float((two_nodes[k] - v).norm())
        travel = float((v - init[k]).norm())
        moved = max(moved, travel)
        if travel > 0:
            worst = max(worst, dist / travel)
        else:
            assert dist == 0.0, k
    assert worst < 0.05, worst
    assert moved > 1e-3  # the weights did move


def test_a_killed_node_process_restarts_and_the_run_resumes(
    data: Path, two_nodes: dict[str, torch.Tensor], tmp_path: Path
) -> None:
    port = free_port()
    run = tmp_path / "run"
    logs = [tmp_path / "a.log", tmp_path / "b.log"]
    a = _node(data, run, port, STEPS, logs[0], restarts=2)
    b = _node(data, run, port, STEPS, logs[1], restarts=2)
    deadline = time.monotonic() + RUN_TIMEOUT_S
    while not (run / "checkpoints" / "step-0000002.json").exists():
        assert a.poll() is None and b.poll() is None, _errors(logs[0])
        assert time.monotonic() < deadline, "no checkpoint at step 2"
        time.sleep(0.2)
    trainers = [p for p in _descendants(b.pid) if p in _trainers()]
    assert trainers, "node b runs no trainer"
    for pid in trainers:  # node b's training process dies (its agent survives)
        os.kill(pid, signal.SIGKILL)
    _wait([a, b], logs)
    text = logs[0].read_text() + logs[1].read_text()
    assert "resumed from step" in text, _errors(logs[0]) + _errors(logs[1])
    resumed = _final_weights(run, STEPS)
    for k, v in two_nodes.items():  # the same two ranks: the same sums, the same weights
        assert torch.allclose(resumed[k], v, atol=1e-7, rtol=1e-6), (
            f"{k} differs by {float((resumed[k] - v).abs().max()):.3g}"
        )


def _trainers() -> set[int]:
    """Processes running ``-m avrig train`` (the torchrun workers)."""
    out = set()
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                cmd = (d / "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if b"avrig" in cmd and b"train" in cmd and b"torch.distributed.run" not in cmd:
                out.add(int(d.name))
    return out


def test_a_lost_node_is_replaced_and_the_run_resumes(
    data: Path, two_nodes: dict[str, torch.Tensor], tmp_path: Path
) -> None:
    port = free_port()
    run = tmp_path / "run"
    logs = [tmp_path / "a.log", tmp_path / "b.log", tmp_path / "c.log"]
    a = _node(data, run, port, STEPS, logs[0], restarts=2)
    time.sleep(2.0)  # a hosts the rendezvous store: the node we lose must not be it
    b = _node(data, run, port, STEPS, logs[1], restarts=2)
    deadline = time.monotonic() + RUN_TIMEOUT_S
    while not (run / "checkpoints" / "step-0000002.json").exists():
        assert a.poll() is None and b.poll() is None, _errors(logs[0])
        assert time.monotonic() < deadline, "no checkpoint at step 2"
        time.sleep(0.2)
    _kill_tree(b.pid)  # node b is gone: its agent and its trainer
    b.wait()
    c = _node(data, run, port, STEPS, logs[2], restarts=2)  # the replacement machine
    _wait([a, c], [logs[0], logs[2]])
    text = logs[0].read_text() + logs[2].read_text()
    assert "resumed from step" in text, _errors(logs[0]) + _errors(logs[2])
    resumed = _final_weights(run, STEPS)
    for k, v in two_nodes.items():
        assert torch.allclose(resumed[k], v, atol=1e-7, rtol=1e-6), k
