"""The demo's training settings against what the network then does on held-out subjects.

    python bench/bench_demo_train.py --demo-dir DIR [--batch 16] [--lr 3e-4] [--steps 300]
        [--at 150,300] [--threads 1] [--take T.mcap ...] [--record-subject SEED ...]

Trains the demo's network (causal, modality dropout 0.25/0.25) on an ``avrig demo`` run's
dataset (``DIR/dataset``) with the given batch and learning rate, and at each step of
``--at`` exports the checkpoint to ONNX and scores it through the live path (a replay as
fast as it reads, every frame) on the held-out takes against the sim's truth, with the
demo's own score (``avrig.demo.live_accuracy``: jawOpen MAE and correlation, MAE over the 31
speech controls). Takes: the demo's held-out take, the ``--take`` ones, and for each
``--record-subject SEED`` a 10 s speech take of that sim subject recorded first (into
``DIR/takes/untunedSEED``; kept), so settings chosen on the demo's held-out subject can be
checked on subjects they were not chosen on. Prints one JSON line per step and take.
Long (minutes per hundred steps): a benchmark, never a test.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def record_subject(demo_dir: Path, subject_seed: int) -> Path:
    """A 10 s take of sim subject ``subject_seed`` (the demo's camera, the slt voice)."""
    from avrig import demo
    from avrig.commands.experiment import record_sim_take

    name = f"untuned{subject_seed}"
    take = demo_dir / "takes" / name / "take0.mcap"
    if take.is_file():
        return take
    conf = demo_dir / "sim_configs" / f"{name}_take0.toml"
    conf.parent.mkdir(parents=True, exist_ok=True)
    conf.write_text(demo._sim_toml(990, subject_seed, 10.0, "slt",
                                   demo.DemoConfig(out_dir=demo_dir)))  # fmt: skip
    spec = demo._Spec(name, "take0", 10.0)
    return record_sim_take(spec, conf, demo_dir / "takes", demo_dir / "cache")


def score(onnx: Path, take: Path) -> dict[str, float]:
    from avrig.demo import live_accuracy
    from inference.live import LiveConfig, run_live
    from sync.replay import SessionReplay

    frames: list = []
    with SessionReplay(take, speed=None) as replay:
        cfg = LiveConfig(model_path=onnx, context="causal", virtual_time=True, read_timeout_s=5.0)
        run_live(cfg, replay.camera, replay.microphone, on_frame=frames.append)
    a = live_accuracy(frames, take)
    return {"frames": a.frames, "jaw_mae": round(a.jaw_mae, 4), "jaw_r": round(a.jaw_r, 3),
            "speech_mae": round(a.speech_mae, 4), "zero_jaw_mae": round(a.zero_jaw_mae, 4)}  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--demo-dir", type=Path, required=True, help="an `avrig demo --out` folder")
    p.add_argument("--out", type=Path, default=None, help="run folder (default DIR/bench-train)")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--at", default="150,300", help="steps to score at, comma-separated")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--take", type=Path, action="append", default=[])
    p.add_argument("--record-subject", type=int, action="append", default=[], metavar="SEED")
    a = p.parse_args()
    from avrig.demo import DemoConfig
    from inference.export import export_checkpoint
    from inference.train import TrainConfig, Trainer

    held = sorted((a.demo_dir / "takes").glob(f"sim{DemoConfig().n_train_subjects:02d}/take0.mcap"))
    takes = [*held, *a.take, *(record_subject(a.demo_dir, s) for s in a.record_subject)]
    if not takes:
        raise SystemExit(f"no held-out take under {a.demo_dir / 'takes'}: run `avrig demo` first")
    out = a.out or a.demo_dir / f"bench-train-b{a.batch}-lr{a.lr:g}"
    at = {int(s) for s in a.at.split(",")}
    trainer = Trainer(TrainConfig(data_dir=a.demo_dir / "dataset", out_dir=out, audio_drop=0.25,
                                  video_drop=0.25, context="causal", steps=a.steps,
                                  batch_size=a.batch, lr=a.lr, num_threads=a.threads,
                                  checkpoint_every=10**9, progress=False))  # fmt: skip
    t0, scoring = time.perf_counter(), 0.0

    def on_step(step: int, row: dict[str, float]) -> bool:
        nonlocal scoring
        if step in at:
            train_s = time.perf_counter() - t0 - scoring
            s0 = time.perf_counter()
            onnx = out / f"step{step}.onnx"
            export_checkpoint(trainer.save(), onnx)
            for take in takes:
                print(json.dumps({"batch": a.batch, "lr": a.lr, "step": step,
                                  "train_s": round(train_s, 1), "loss": round(row["loss"], 4),
                                  "take": f"{take.parent.name}/{take.stem}", **score(onnx, take),
                                  "load": round(os.getloadavg()[0], 1)}), flush=True)  # fmt: skip
            scoring += time.perf_counter() - s0
        return False

    trainer.run(on_step=on_step)


if __name__ == "__main__":
    main()
