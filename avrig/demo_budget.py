"""How long ``avrig demo`` will take on this machine, measured when it starts, and how many
training steps fit its budget.

A few seconds of calibration, on the demo's own code, before the long work:

* three training steps of the demo's batch after a warm-up, timed with each torch thread
  count up to the demo's ``threads`` (the same network, on a small synthetic dataset); the
  fastest count is the one the demo then trains with. On two cores shared with another
  CPU-bound process, two OpenMP threads wait on each other at every barrier while the other
  process holds a core, and a step takes several times as long as with one thread;
* three frames rendered by the simulator at the demo's size (its enrollment and recording
  are bound by this), in CPU seconds and wall seconds: CPU time says how fast this machine's
  cores are, wall over CPU how much of a core the demo gets now;
* the load average: how many other processes the demo's worker processes share the
  cores with.

The steps that are not measured directly (the rig fit, labelling, the dataset) are scaled
from a reference run of the demo (``REFERENCE``, docs/benchmarks.md: the cold demo on two
quiet cores of this machine kind) by this machine's core speed against the reference's,
by the size of this demo against the default, and by the share of the cores its processes
get now.

``plan`` then sizes the training: what is left of the budget after the calibration and the
other steps' estimates, at the measured seconds per step, is the number of steps (within the
demo's ``min_steps..steps``). A loaded machine measures slow steps and so trains fewer: the
same budget of wall time, less learnt.
"""

from __future__ import annotations

import math
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

# The cold default demo on two quiet cores (docs/live.md, docs/benchmarks.md): wall seconds
# per step, and the CPU seconds per rendered frame of that machine kind.
REFERENCE: dict[str, float] = {
    # 2 subjects, 2 processes at once; 106 s before personalization step 6 (the label map
    # reads 116 hold frames more, 22-24 s a subject): 136.6 s measured on 25 Dec where the
    # calibration scaled the reference by 1.047
    "enroll_s": 130.0,
    "record_s": 62.0,  # 4 x 12 s + 10 s of takes at 30 fps, one process
    "label_s": 29.0,  # 1440 frames, 2 processes
    "dataset_s": 15.0,  # 1440 frames, one process
    # docs/renderer.md: the 640x400 render on the 60+30 schedule, thread CPU time, load 1.1
    "frame_cpu_s": 0.0233,
}
# What the calibration does not measure at the end: the ONNX export after training, and
# opening the replay and the model before the held-out take plays (a few seconds each).
EXPORT_S = 5.0
REPLAY_OPEN_S = 5.0
# The training is sized so the estimate fills this share of the budget: the unmeasured steps'
# estimates are scaled from a reference run and can be off by 10-20 % at load
# (docs/benchmarks.md), so the rest is a margin; past it the training stops early (the demo's
# deadline), so a larger error costs steps, not the budget.
PLAN_FRACTION = 0.9
REF_TRAIN_FRAMES = 4 * 12.0 * 30.0  # frames the reference labelled and built shards from
REF_RECORD_FRAMES = (4 * 12.0 + 10.0) * 30.0


@dataclass(frozen=True)
class Calibration:
    """What the calibration measured.

    Attributes:
        step_s: wall seconds of one training step, per torch thread count.
        frame_cpu_s, frame_wall_s: CPU and wall seconds per rendered frame.
        load: the 1-minute load average (other processes wanting a core).
        cores: the cores this process may run on.
    """

    step_s: dict[int, float]
    frame_cpu_s: float
    frame_wall_s: float
    load: float
    cores: int

    @property
    def threads(self) -> int:
        """The torch thread count whose step was fastest."""
        return min(self.step_s, key=lambda t: self.step_s[t])

    def share(self, processes: int) -> float:
        """How many times longer than alone ``processes`` busy processes take here now: the
        wall/CPU ratio seen, or the load on the cores, whichever says more. The load is a
        1-minute average and lags a process started just before the demo; two torch threads
        no faster than one say at once that another process holds a core."""
        others = max(0.0, self.load - 1.0)  # the calibration itself is one
        if len(self.step_s) > 1 and self.threads == 1:
            others = max(others, 1.0)
        crowd = (others + processes) / self.cores
        return max(1.0, self.frame_wall_s / self.frame_cpu_s if processes == 1 else 1.0, crowd)


def _train_step_s(batch: int, threads: int, data: Path, out: Path, repeats: int = 3) -> float:
    """The mean wall seconds of ``repeats`` steps after a warm-up (one step alone is noisy on
    shared cores, and the mean is what the run's steps add up to)."""
    from inference.train import TrainConfig, Trainer

    cfg = TrainConfig(data_dir=data, out_dir=out, batch_size=batch, num_threads=threads,
                      audio_drop=0.25, video_drop=0.25, context="causal",
                      progress=False)  # fmt: skip
    tr = Trainer(cfg)
    tr.train_step()  # warm-up
    t0 = time.perf_counter()
    for _ in range(repeats):
        tr.train_step()
    return (time.perf_counter() - t0) / repeats


def _frame_s(width: int, height: int) -> tuple[float, float]:
    import numpy as np

    from sim.render import RenderConfig, Renderer, oak_d_calibration
    from sim.subject import make_subject

    subject = make_subject(7)
    r = Renderer(oak_d_calibration(width, height), subject.rig, subject.palette,
                 RenderConfig(width=width, height=height))  # fmt: skip
    w, pose = np.zeros(52), np.zeros(6)
    pose[5] = 600.0
    rng = np.random.default_rng(0)
    r.render(w, pose, 0.0, rng, True)  # warm-up
    wall0, cpu0 = time.perf_counter(), time.process_time()
    for i in range(3):
        w[17] = 0.1 * i
        r.render(w, pose, i / 30.0, rng, i % 2 == 0)
    return (time.process_time() - cpu0) / 3, (time.perf_counter() - wall0) / 3


def calibrate(width: int, height: int, batch: int, max_threads: int) -> Calibration:
    """Measure this machine now (a few seconds)."""
    from inference.shards import make_synthetic_shards

    frame_cpu, frame_wall = _frame_s(width, height)
    with tempfile.TemporaryDirectory(prefix="avrig-calib-") as tmp:
        data = make_synthetic_shards(Path(tmp) / "data", n_subjects=2, n_frames=120, seed=0)
        step = {t: _train_step_s(batch, t, data, Path(tmp) / f"run{t}")
                for t in range(1, max_threads + 1)}  # fmt: skip
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return Calibration(step, frame_cpu, frame_wall, os.getloadavg()[0], int(cores or 1))


def estimate_s(cfg: Any, cal: Calibration, steps: int | None = None) -> dict[str, float]:
    """Seconds per step of a cold demo of ``cfg`` (a ``DemoConfig``) on this machine now,
    training ``steps`` (default ``cfg.steps``)."""
    speed = cal.frame_cpu_s / REFERENCE["frame_cpu_s"]
    size = (cfg.width * cfg.height) / (640 * 400)
    train_frames = cfg.n_train_subjects * 2 * cfg.train_seconds * cfg.rgb_fps
    record_frames = train_frames + cfg.held_out_seconds * cfg.rgb_fps
    workers = min(cfg.workers, cfg.n_train_subjects)
    return {
        "enroll": REFERENCE["enroll_s"] * speed * size * cal.share(workers)
        * math.ceil(cfg.n_train_subjects / workers) / math.ceil(2 / min(2, workers)),
        "record": record_frames * cal.frame_wall_s,
        "label": REFERENCE["label_s"] * speed * cal.share(workers) * train_frames
        / REF_TRAIN_FRAMES * 2 / workers,
        "dataset": REFERENCE["dataset_s"] * speed * cal.share(1) * train_frames
        / REF_TRAIN_FRAMES,
        "train": (cfg.steps if steps is None else steps) * cal.step_s[cal.threads] + EXPORT_S,
        "replay": cfg.held_out_seconds / cfg.replay_speed + REPLAY_OPEN_S,
    }  # fmt: skip


@dataclass(frozen=True)
class Plan:
    """The training steps sized to the budget and what the run is then expected to take.

    Attributes:
        steps: the training steps to run.
        estimate_s: seconds per step of the demo ("calibrate": the calibration, already
            spent), training ``steps``.
        budget_s: the budget it was sized to (None: none, ``steps`` as configured).
        step_s: the seconds of one training step measured.
    """

    steps: int
    estimate_s: dict[str, float]
    budget_s: float | None
    step_s: float

    @property
    def total_s(self) -> float:
        return sum(self.estimate_s.values())

    @property
    def fits(self) -> bool:
        return self.budget_s is None or self.total_s <= self.budget_s

    def left_after_s(self, stage: str) -> float:
        """Expected seconds from the end of ``stage`` to the end of the run."""
        names = list(self.estimate_s)
        return sum(self.estimate_s[n] for n in names[names.index(stage) + 1 :])


def plan(cfg: Any, cal: Calibration, spent_s: float, done: tuple[str, ...] = ()) -> Plan:
    """Size the training of ``cfg`` (a ``DemoConfig``) to its ``budget_s`` on this machine now.

    ``spent_s``: seconds the run has already taken (the calibration, and the steps named in
    ``done``, which are then estimated at 0). The steps that are not
    training take what ``estimate_s`` says; training gets what is left of ``PLAN_FRACTION``
    of the budget, at the measured seconds per step, within ``cfg.min_steps..cfg.steps``.
    The rest of the budget is a margin for the estimates' error. Below ``min_steps`` the
    network learns too little to show anything, so a machine too slow for the budget trains
    ``min_steps`` and the plan says it does not fit. ``budget_s`` None: ``cfg.steps``.
    """
    step_s = cal.step_s[cal.threads]

    def est_s(steps: int | None = None) -> dict[str, float]:
        return {k: 0.0 if k in done else v for k, v in estimate_s(cfg, cal, steps).items()}

    est = est_s()
    if cfg.budget_s is None:
        steps = cfg.steps
    else:
        room_s = cfg.budget_s * PLAN_FRACTION - spent_s - (sum(est.values()) - est["train"])
        room_s -= EXPORT_S
        steps = max(cfg.min_steps, min(cfg.steps, math.floor(room_s / step_s)))
    return Plan(steps, {"calibrate": spent_s, **est_s(steps)}, cfg.budget_s, step_s)


def minutes(seconds: float) -> str:
    """``437`` -> ``"7 min 17 s"``."""
    m, s = divmod(round(seconds), 60)
    return f"{m} min {s:02d} s" if m else f"{s} s"


def main() -> None:
    """Print the calibration of this machine now."""
    cal = calibrate(640, 400, 16, 2)
    print(
        f"frame: {cal.frame_cpu_s * 1e3:.1f} ms CPU, {cal.frame_wall_s * 1e3:.1f} ms wall; "
        + ", ".join(f"train step {t} thread(s): {s:.2f} s" for t, s in cal.step_s.items())
        + f"; load {cal.load:.1f} on {cal.cores} cores"
    )


if __name__ == "__main__":
    main()
