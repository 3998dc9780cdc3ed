"""Work spread over a Ray cluster: one task per item, retried on worker loss, one progress bar.

The labeller (``fitting.label_cluster``), the dataset builder (``inference.dataset``) and the
experiment's corpus recording hand :func:`run_tasks` a module-level function ``fn(item,
progress)`` and their items (one take each). Without an address it runs them here, one after
the other; with one (``"auto"``, ``"HOST:6379"``, ``"ray://HOST:10001"``) it submits one Ray
task per item:

- ``num_cpus`` and ``memory`` per task come from the item (:class:`Task`): the caller knows
  what its work needs (a labelling take is single-threaded, a sim render uses two threads).
- ``max_retries``: a task whose worker process or node dies is run again (Ray retries system
  failures only; an error raised by ``fn`` is deterministic and surfaces at once, as the
  type ``fn`` raised). So every ``fn`` must be safe to rerun: it writes its outputs under a
  temporary name and renames them when complete, and a rerun starts from what is complete.
- Progress: each task reports ``(done, total)`` to a small actor; the driver polls it and
  draws the same tqdm bar a local run draws (the sum over items), and calls ``on_progress``.
- Every node must see the same paths (a shared folder mounted at the same place, see
  docs/cluster.md) and have the same avrig installed; :func:`made_by` names the node and
  version in each output.

Ray is an optional extra (``pip install 'avrig[cluster]'``), imported only in this module.
"""

from __future__ import annotations

import os
import socket
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from capture.errors import ConfigError, MissingBackend

# (item index, frames done, frames total, worker pid, node id) as the driver sees it
ProgressHook = Callable[[int, int, int, int, str], None]
POLL_S = 0.25  # how often the driver reads the progress actor
REPORT_S = 0.2  # a task reports at most this often (and always at the end)
RAY_NODE_ENV = "AVRIG_RAY_NODE_ID"


def avrig_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("avrig")
    except PackageNotFoundError:
        return "0.0.0+unknown"


def made_by() -> dict[str, str]:
    """Which node and avrig version wrote an output: host, version, pid, Ray node id."""
    node = {"host": socket.gethostname(), "avrig_version": avrig_version(), "pid": str(os.getpid())}
    ray_node = os.environ.get(RAY_NODE_ENV)
    if ray_node:
        node["ray_node_id"] = ray_node
    return node


@dataclass(frozen=True)
class Task:
    """One item of work and what it needs from a node."""

    item: Any
    num_cpus: float = 1.0
    memory_bytes: int | None = None

    def __post_init__(self) -> None:
        if self.num_cpus <= 0:
            raise ConfigError(f"num_cpus must be > 0, got {self.num_cpus}")


@dataclass(frozen=True)
class ClusterConfig:
    """Where and how :func:`run_tasks` runs.

    Attributes:
        address: None runs here, serially; else the Ray cluster to join.
        max_retries: reruns of a task after its worker or node died.
        desc, unit: the progress bar's label and unit.
        progress: draw the bar (on stderr).
    """

    address: str | None = None
    max_retries: int = 3
    desc: str = "work"
    unit: str = "frame"
    progress: bool = True

    def __post_init__(self) -> None:
        if self.max_retries < 0:
            raise ConfigError(f"max_retries must be >= 0, got {self.max_retries}")
        if self.address is not None and not self.address.strip():
            raise ConfigError(
                "an empty Ray address", hint="Pass --ray alone for 'auto', or HOST:PORT."
            )
        if self.address is not None and (
            self.address.endswith(".mcap") or os.path.exists(self.address)
        ):
            raise ConfigError(
                f"--ray took {self.address!r} as the cluster's address.",
                hint="Write --ray after the takes, or give the address: --ray HOST:6379.",
            )


class _Bar:
    """The one progress bar: the sum of the items' (done, total)."""

    def __init__(self, cfg: ClusterConfig, n_items: int) -> None:
        from tqdm import tqdm

        self.bar = tqdm(total=0, unit=cfg.unit, desc=cfg.desc, file=sys.stderr,
                        disable=not cfg.progress)  # fmt: skip
        self.done = [0] * n_items
        self.total = [0] * n_items

    def update(self, idx: int, done: int, total: int) -> None:
        self.done[idx], self.total[idx] = done, total
        self.bar.total = sum(self.total)
        self.bar.n = sum(self.done)
        self.bar.refresh()

    def close(self) -> None:
        self.bar.close()


def run_tasks(
    fn: Callable[[Any, Callable[[int, int], None]], Any],
    tasks: Sequence[Task],
    cfg: ClusterConfig,
    on_progress: ProgressHook | None = None,
) -> list[Any]:
    """``fn(task.item, progress)`` for every task; the results in task order.

    Raises:
        MissingBackend: ``cfg.address`` given but Ray is not installed.
        ConfigError: no cluster at ``cfg.address``.
        Whatever ``fn`` raises (the first failed item's error), and
        ``ray.exceptions.RayError`` subclasses when a task ran out of retries.
    """
    bar = _Bar(cfg, len(tasks))
    try:
        if cfg.address is None:
            out = []
            for i, t in enumerate(tasks):

                def progress(done: int, total: int, i: int = i) -> None:
                    bar.update(i, done, total)
                    if on_progress is not None:
                        on_progress(i, done, total, os.getpid(), "local")

                out.append(fn(t.item, progress))
            return out
        return _run_on_ray(fn, tasks, cfg, bar, on_progress)
    finally:
        bar.close()


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as e:
        raise MissingBackend("ray", hint="pip install 'avrig[cluster]' on every node") from e
    return ray


def _connect(ray: Any, address: str) -> bool:
    """Join the cluster unless this process already has; True if we joined (and must leave)."""
    if ray.is_initialized():
        return False
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    try:
        ray.init(address=address, log_to_driver=False, configure_logging=False)
    except ray.exceptions.AuthenticationError as e:  # Ray >= 2.61 clusters want a token
        raise ConfigError(
            f"The Ray cluster at {address!r} refused this machine's token ({e}).",
            hint="Copy the head's token (`ray get-auth-token` there) into RAY_AUTH_TOKEN here, "
            "or into ~/.ray/auth_token (docs/cluster.md, 'The cluster's token').",
        ) from e
    except ConnectionError as e:
        raise ConfigError(
            f"No Ray cluster at {address!r} ({e}).",
            hint="Start one (`ray start --head` on one machine, `ray start --address HEAD:6379` "
            "on the others; docs/cluster.md) or leave out --ray to work here.",
        ) from e
    return True


def _run_on_ray(
    fn: Callable[[Any, Callable[[int, int], None]], Any],
    tasks: Sequence[Task],
    cfg: ClusterConfig,
    bar: _Bar,
    on_progress: ProgressHook | None,
) -> list[Any]:
    ray = _import_ray()
    assert cfg.address is not None
    joined = _connect(ray, cfg.address)
    try:
        actor = ray.remote(num_cpus=0)(_Progress).remote()
        remote = ray.remote(_task)
        refs = []
        for i, t in enumerate(tasks):
            opts: dict[str, Any] = {"num_cpus": t.num_cpus, "max_retries": cfg.max_retries,
                                    "retry_exceptions": False, "name": f"{cfg.desc}[{i}]"}  # fmt: skip
            if t.memory_bytes is not None:
                opts["memory"] = t.memory_bytes
            refs.append(remote.options(**opts).remote(fn, t.item, i, actor))
        pending = list(refs)
        seen: dict[int, tuple[int, int, int, str]] = {}
        while True:
            _ready, pending = ray.wait(pending, num_returns=len(pending), timeout=POLL_S)
            for i, st in ray.get(actor.read.remote()).items():
                if seen.get(i) != st:
                    seen[i] = st
                    bar.update(i, st[0], st[1])
                    if on_progress is not None:
                        on_progress(i, *st)
            if not pending:
                break
        return list(ray.get(refs))
    finally:
        if joined:
            ray.shutdown()


class _Progress:
    """The progress actor: the latest report of each item."""

    def __init__(self) -> None:
        self.state: dict[int, tuple[int, int, int, str]] = {}

    def update(self, idx: int, done: int, total: int, pid: int, node: str) -> None:
        self.state[idx] = (done, total, pid, node)

    def read(self) -> dict[int, tuple[int, int, int, str]]:
        return self.state


def _task(
    fn: Callable[[Any, Callable[[int, int], None]], Any], item: Any, idx: int, actor: Any
) -> Any:
    """Runs in a Ray worker: names the node for :func:`made_by`, forwards the progress."""
    import ray

    node = ray.get_runtime_context().get_node_id()
    os.environ[RAY_NODE_ENV] = node
    pid = os.getpid()
    last = [0.0]

    def progress(done: int, total: int) -> None:
        now = time.monotonic()
        if now - last[0] >= REPORT_S or done >= total:
            last[0] = now
            actor.update.remote(idx, done, total, pid, node)

    actor.update.remote(idx, 0, 0, pid, node)
    return fn(item, progress)
