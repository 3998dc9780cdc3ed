"""A real local Ray cluster for tests: a head and a second node as separate processes.

Both run ``ray start --block`` (so the process we started owns its node's daemons and takes
them down on SIGTERM), on 127.0.0.1 only, one CPU each, no dashboard, no usage stats. The
workers inherit this checkout on ``PYTHONPATH``.
"""

from __future__ import annotations

import os
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
START_TIMEOUT_S = 120.0
# Ray 2.61 turns token authentication on for `ray start`: every node and every driver of a
# cluster carries the same token. One per test process (Ray's loader keeps the first it reads).
AUTH_TOKEN = secrets.token_hex(32)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_port(port: int, proc: subprocess.Popen[bytes], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"ray start exited with {proc.returncode}: {_log_tail(proc)}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.5)
    raise TimeoutError(f"no Ray head on 127.0.0.1:{port} after {timeout_s} s")


def _log_tail(proc: subprocess.Popen[bytes], n: int = 5) -> str:
    """The last lines the nodes wrote (their shared log), so a failed start says why."""
    log = getattr(proc, "avrig_log", None)
    if log is None:
        return "(no log)"
    lines = Path(log).read_text(errors="replace").strip().splitlines()
    return " | ".join(lines[-n:])


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is not None:
        return
    os.killpg(proc.pid, signal.SIGTERM)  # the group we created: ray start and its daemons
    try:
        proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)


@contextmanager
def local_ray_cluster(n_nodes: int = 2) -> Iterator[str]:
    """Start a head and ``n_nodes - 1`` more nodes; yields the address ``127.0.0.1:PORT``."""
    ray_cli = str(Path(sys.executable).parent / "ray")
    port = free_port()
    # Ray's unix sockets need a short path (108 bytes), so not pytest's tmp_path.
    tmp = tempfile.mkdtemp(prefix="avray-", dir="/tmp")
    os.environ["RAY_AUTH_TOKEN"] = AUTH_TOKEN  # this process's drivers (ray.init) join with it
    env = {
        **os.environ,
        "RAY_AUTH_TOKEN": AUTH_TOKEN,
        "RAY_USAGE_STATS_ENABLED": "0",
        "DEPTHAI_TELEMETRY": "0",
        "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
        "OMP_NUM_THREADS": "1",
        "OPENBLAS_NUM_THREADS": "1",
    }
    common = ["--node-ip-address=127.0.0.1", "--num-cpus=1", "--num-gpus=0", "--block",
              "--disable-usage-stats"]  # fmt: skip
    procs: list[subprocess.Popen[bytes]] = []
    log = open(Path(tmp) / "nodes.log", "wb")
    try:
        head = subprocess.Popen(
            [ray_cli, "start", "--head", f"--port={port}", "--include-dashboard=false",
             f"--temp-dir={tmp}", *common],
            env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
        )  # fmt: skip
        head.avrig_log = str(Path(tmp) / "nodes.log")  # type: ignore[attr-defined]
        procs.append(head)
        _wait_port(port, head, START_TIMEOUT_S)
        for _ in range(n_nodes - 1):
            node = subprocess.Popen(
                [ray_cli, "start", f"--address=127.0.0.1:{port}", *common],
                env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
            )  # fmt: skip
            procs.append(node)
        address = f"127.0.0.1:{port}"
        _wait_nodes(address, n_nodes, procs)
        yield address
    finally:
        for p in reversed(procs):
            _stop(p)
        log.close()


def _wait_nodes(address: str, n: int, procs: list[subprocess.Popen[bytes]]) -> None:
    import ray

    ray.init(address=address, log_to_driver=False, configure_logging=False)
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while sum(1 for nd in ray.nodes() if nd["Alive"]) < n:
            if any(p.poll() is not None for p in procs):
                raise RuntimeError(f"a ray node exited while starting: {_log_tail(procs[0])}")
            if time.monotonic() > deadline:
                raise TimeoutError(f"fewer than {n} Ray nodes after {START_TIMEOUT_S} s")
            time.sleep(0.5)
    finally:
        ray.shutdown()
