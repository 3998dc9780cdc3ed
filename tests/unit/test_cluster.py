"""fitting.cluster without a cluster: the same tasks, order and progress a Ray run gives."""

from __future__ import annotations

import pytest

from capture.errors import ConfigError
from fitting.cluster import ClusterConfig, Task, made_by, run_tasks


def _square(item: int, progress) -> int:
    for done in range(1, item + 1):
        progress(done, item)
    return item * item


def test_local_tasks_return_in_order_and_report_every_items_progress() -> None:
    seen: dict[int, tuple[int, int]] = {}

    def hook(idx: int, done: int, total: int, pid: int, node: str) -> None:
        assert node == "local" and pid > 0
        seen[idx] = (done, total)

    tasks = [Task(n) for n in (3, 1, 2)]
    assert run_tasks(_square, tasks, ClusterConfig(progress=False), hook) == [9, 1, 4]
    assert seen == {0: (3, 3), 1: (1, 1), 2: (2, 2)}


def test_bad_configs_say_what_to_do(tmp_path) -> None:
    take = tmp_path / "t.mcap"
    take.write_bytes(b"")
    with pytest.raises(ConfigError, match="after the takes"):
        ClusterConfig(address=str(take))  # `avrig label --ray TAKE`: argparse took the take
    with pytest.raises(ConfigError, match="empty"):
        ClusterConfig(address=" ")
    with pytest.raises(ConfigError):
        Task(1, num_cpus=0)
    assert {"host", "avrig_version", "pid"} <= set(made_by())
