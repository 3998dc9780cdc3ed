"""Labelling and dataset builds on a real two-node Ray cluster agree with local runs.

A head and a second node start as separate ``ray start`` processes on 127.0.0.1 (one CPU
each). Three short sim takes are labelled across them while the worker labelling one take
is killed mid-take: Ray reruns that task and every labels file still comes out complete and
equal to a local run's. The dataset build through the CLI's ``--ray`` makes the same shards
as a local build.
"""

from __future__ import annotations

import os
import shutil
import signal
from pathlib import Path

import numpy as np
import pytest

from avrig.cli import main
from fitting.label_cluster import LabelJob, label_takes
from fitting.labels import labels_path, read_labels
from inference.shards import ShardSet
from tests.cluster import local_ray_cluster

pytestmark = [pytest.mark.sim, pytest.mark.slow]

TAKES = ("t1", "t2", "t3")
SECONDS = "0.5"  # 30 RGB frames, 15 depth frames: a few seconds of labelling each


@pytest.fixture(scope="module")
def takes(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    root = tmp_path_factory.mktemp("takes")
    for t in TAKES:
        code = main(["record", "--backend", "sim", "--subject", "s1", "--take", t,
                     "--seconds", SECONDS, "--out", str(root), "--cache", str(root / "cache")])  # fmt: skip
        assert code == 0
    return [root / "s1" / f"{t}.mcap" for t in TAKES]


@pytest.fixture(scope="module")
def cluster() -> str:
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    with local_ray_cluster(2) as address:
        yield address


def _copy(takes: list[Path], dest: Path) -> list[Path]:
    dest.mkdir(parents=True)
    out = []
    for t in takes:
        shutil.copy2(t, dest / t.name)
        shutil.copy2(t.with_name(t.name.replace(".mcap", ".truth.npz")), dest)
        out.append(dest / t.name)
    return out


def _same_labels(a: Path, b: Path) -> None:
    la, lb = read_labels(a), read_labels(b)
    assert len(la) == len(lb) > 0
    for k in ("t_host_ns", "rgb_seq", "trusted"):
        assert np.array_equal(getattr(la, k), getattr(lb, k)), k
    # equal to rounding: BLAS sums in another order with one thread per Ray worker than with
    # this process's threads, and the iterative fit (ICP, the solve) carries that rounding
    # along (on the sim's own face: poses 3e-9 mm apart; the float32 fields are float64
    # solves rounded, so such a difference flips a last bit: seen 6e-8)
    for k in ("blendshapes", "icp_fitness", "icp_rmse_mm"):
        np.testing.assert_allclose(getattr(la, k), getattr(lb, k), rtol=1e-6, atol=1e-6, err_msg=k)
    for k in ("head_pose", "landmarks_px"):
        np.testing.assert_allclose(getattr(la, k), getattr(lb, k), rtol=1e-9, atol=1e-6, err_msg=k)
    assert la.source == lb.source


def test_labelling_across_two_nodes_survives_a_killed_worker(
    takes: list[Path], cluster: str, tmp_path: Path
) -> None:
    import ray

    local = _copy(takes, tmp_path / "local" / "s1")
    remote = _copy(takes, tmp_path / "remote" / "s1")
    jobs = lambda ts: [LabelJob(str(t), "generic", landmarks="none") for t in ts]  # noqa: E731
    label_takes(jobs(local), None, progress=False)

    killed: dict[str, object] = {}
    attempts: dict[int, set[int]] = {}

    def kill_mid_take(idx: int, done: int, total: int, pid: int, node: str) -> None:
        attempts.setdefault(idx, set()).add(pid)
        if idx == 1 and "pid" not in killed and 0 < done < total:
            killed.update(pid=pid, node=node, done=done, total=total)
            os.kill(pid, signal.SIGKILL)

    ray.init(address=cluster, log_to_driver=False, configure_logging=False)
    try:
        results = label_takes(jobs(remote), cluster, progress=False, on_progress=kill_mid_take)
        nodes = {nd["NodeID"] for nd in ray.nodes() if nd["Alive"]}
    finally:
        ray.shutdown()
    assert "pid" in killed, "the test never caught take 2 mid-way"
    assert len(attempts[1]) >= 2  # the killed take ran again in another worker
    assert len(nodes) == 2
    used = {r["made_by"]["ray_node_id"] for r in results}
    assert used <= nodes
    for lt, rt, r in zip(local, remote, results, strict=True):
        lp = labels_path(rt)
        assert r["path"] == str(lp) and not r["skipped"]
        assert not lp.with_name(lp.name + ".partial").exists()
        _same_labels(labels_path(lt), lp)
        assert "ray node" in read_labels(lp).metadata["software_version"]


def test_dataset_build_on_ray_equals_a_local_build(
    takes: list[Path], cluster: str, tmp_path: Path
) -> None:
    args = ["dataset", "build", *map(str, takes), "--targets", "truth", "--no-progress"]
    assert main([*args, "--out", str(tmp_path / "local")]) == 0
    assert main([*args, "--out", str(tmp_path / "ray"), "--ray", cluster]) == 0
    a, b = ShardSet(tmp_path / "local"), ShardSet(tmp_path / "ray")
    assert a.n_frames == b.n_frames > 0 and a.takes == b.takes
    rows = np.arange(a.n_frames)
    for field in ("crop", "logmel", "blendshapes", "head_pose", "landmarks", "valid", "clip",
                  "frame", "audio_s", "bilabial"):  # fmt: skip
        assert np.array_equal(a.gather(field, rows), b.gather(field, rows)), field
    made = [p["made_by"] for p in b.index["parts"]]
    assert all("ray_node_id" in m for m in made)


def fake_record_take(spec, sim_config: Path, takes_dir: Path, cache_dir: Path) -> Path:
    """A stand-in recorder (module level, so Ray ships it by reference): writes the two files."""
    d = takes_dir / spec.subject
    d.mkdir(parents=True, exist_ok=True)
    (d / f"{spec.take}.truth.npz").write_text(f"truth {spec.seed}")
    path = d / f"{spec.take}.mcap"
    path.write_text(f"take {spec.seed} {sim_config.name}")
    return path


def test_corpus_recording_on_ray_moves_each_take_into_place(cluster: str, tmp_path: Path) -> None:
    from inference.experiment import ExperimentConfig, record_corpus

    cfg = ExperimentConfig(tmp_path / "exp", n_train=1, n_held_out=1, take_seconds=2.0,
                           ray=cluster, progress=False)  # fmt: skip
    paths = record_corpus(cfg, fake_record_take)
    specs = cfg.takes()
    assert len(paths) == len(specs) == 4
    for p, spec in zip(paths, specs, strict=True):
        assert p.read_text() == f"take {spec.seed} {spec.subject}_{spec.take}.toml"
        assert p.with_name(f"{spec.take}.truth.npz").read_text() == f"truth {spec.seed}"
    assert not list((tmp_path / "exp" / "takes").glob(".tmp-*"))  # no attempt's folder left
