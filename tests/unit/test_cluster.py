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


def test_a_cluster_that_refuses_the_token_says_where_to_get_one() -> None:
    """Ray 2.61 clusters authenticate drivers with a token: a missing or wrong one is a
    ConfigError that names `ray get-auth-token` and RAY_AUTH_TOKEN, not 'no cluster'."""
    import types

    from fitting import cluster

    class AuthenticationError(ConnectionError):
        pass

    def init(**_kw: object) -> None:
        raise AuthenticationError("token mismatch")

    fake = types.SimpleNamespace(
        is_initialized=lambda: False,
        init=init,
        exceptions=types.SimpleNamespace(AuthenticationError=AuthenticationError),
    )
    with pytest.raises(ConfigError) as e:
        cluster._connect(fake, "10.0.0.1:6379")
    assert "token" in str(e.value) and "RAY_AUTH_TOKEN" in e.value.hint
    assert "get-auth-token" in e.value.hint
