"""Labelling many takes on a Ray cluster: one task per take through ``labeller.label_take``.

``avrig label TAKE... --ray [ADDRESS]`` builds :class:`LabelJob` items and calls
:func:`label_takes`. Each task labels one take on whichever node Ray picks, single-threaded
(``num_cpus=1``; BLAS limited to one thread), and is safe to rerun after its worker died:
``label_take`` writes ``<take>.labels.mcap`` under a ``.partial`` name and renames it when
complete, and it resumes from ``<take>.labels.progress.npz`` (written atomically every
``chunk_frames``). Takes, rigs and the labels beside them must lie on a folder every node
sees at the same path. The labels file's ``software_version`` names the avrig version and the
node that made it.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fitting.cluster import ClusterConfig, ProgressHook, Task, avrig_version, made_by, run_tasks

# Memory a labelling task holds besides the take's own arrays (open3d scene, rig, MediaPipe).
BASE_MEMORY_BYTES = 1_500_000_000


@dataclass(frozen=True)
class LabelJob:
    """One take to label: its file, the rig ("generic" or a rig file) and the labeller's options."""

    take: str
    rig: str
    landmarks: str = "auto"
    landmarker: str | None = None  # MediaPipe's face_landmarker.task, a path every node sees
    force: bool = False


def provenance() -> str:
    """``software_version`` for a labels file: the version, and the node when on Ray."""
    node = made_by()
    where = f" on {node['host']}"
    if "ray_node_id" in node:
        where += f" (ray node {node['ray_node_id'][:12]})"
    return avrig_version() + where


def label_job(job: LabelJob, progress: Callable[[int, int], None]) -> dict[str, Any]:
    """Label one take (a Ray task or a local call); the summary the CLI prints."""
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    from fitting.labeller import LabelConfig, label_take
    from fitting.rig import FaceRig, generic_rig

    rig = generic_rig() if job.rig == "generic" else FaceRig.load(job.rig)
    cfg = LabelConfig(landmarks=job.landmarks, landmark_model=job.landmarker)
    r = label_take(
        job.take, rig, cfg, force=job.force, progress=progress, software_version=provenance()
    )
    return {"take": job.take, "path": str(r.path), "frames": r.frames, "trusted": r.trusted,
            "depth_frames": r.depth_frames, "landmarks": r.landmark_source,
            "av": r.av_offset, "skipped": r.skipped, "made_by": made_by()}  # fmt: skip


def label_takes(
    jobs: Sequence[LabelJob],
    address: str | None,
    *,
    progress: bool = True,
    max_retries: int = 3,
    on_progress: ProgressHook | None = None,
) -> list[dict[str, Any]]:
    """Label every job's take (on the cluster at ``address``, or here when None), in order.

    Raises:
        fitting.labeller.LabelError and the rest of what ``label_take`` raises, for the first
        take that fails; MissingBackend without Ray; ConfigError without a cluster.
    """
    tasks = [
        Task(j, num_cpus=1.0, memory_bytes=BASE_MEMORY_BYTES + 8 * Path(j.take).stat().st_size)
        for j in jobs
    ]
    cfg = ClusterConfig(address=address, max_retries=max_retries, desc="labelling",
                        unit="frame", progress=progress)  # fmt: skip
    return run_tasks(label_job, tasks, cfg, on_progress)
