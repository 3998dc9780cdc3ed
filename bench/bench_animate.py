"""`avrig animate` speed: media seconds per wall second and per CPU second, on a file.

    python bench/bench_animate.py INPUT [--model M.onnx] [--threads 1] [--render OUT.mp4]

Without ``--model`` an untrained causal network of the paper's size is exported (the speed
does not depend on the weights). Prints the run's summary (frames, media time, wall time,
CPU time of the whole process, i.e. decoding, tracking, features, the network, the outputs)
and the two ratios: > 1 is faster than real time. On a machine shared with other work the
wall-clock ratio says little; the CPU ratio says how many cores' worth real time needs.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("input", type=Path)
    p.add_argument("--model", type=Path, default=None)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--render", type=Path, default=None)
    args = p.parse_args(argv)

    from inference.media import AnimateConfig, animate, probe, read_sound
    from inference.outputs import JsonlConfig, JsonlWriter

    tmp = Path(tempfile.mkdtemp(prefix="bench_animate_"))
    model = args.model
    if model is None:
        import torch

        from inference.export import export_onnx
        from inference.features import NormStats
        from inference.model import AVNet, NetConfig

        torch.manual_seed(0)
        model = export_onnx(
            AVNet(NetConfig(context="causal")), NormStats.identity(), tmp / "m.onnx"
        )
    cfg = AnimateConfig(args.input, model, threads=args.threads)
    outputs: list[object] = [JsonlWriter(JsonlConfig(tmp / "out.jsonl"))]
    if args.render is not None:
        from fitting.rig import generic_rig
        from inference.render_rig import RenderSink

        info = probe(args.input)
        sound = read_sound(args.input) if info.has_audio else None
        outputs.append(RenderSink(args.render, info, sound, generic_rig()))
    load0 = os.getloadavg()[0]
    try:
        r = animate(cfg, outputs)
    finally:
        for o in outputs:
            o.close()  # type: ignore[attr-defined]
    load1 = os.getloadavg()[0]
    print(r.summary())
    print(f"media s per wall s: {r.speed:.2f}; media s per CPU s: {r.media_s / r.cpu_s:.2f} "
          f"({r.cpu_s / r.n_frames * 1e3:.1f} ms CPU per frame); load average {load0:.1f} -> "
          f"{load1:.1f} on {os.cpu_count()} CPUs")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
