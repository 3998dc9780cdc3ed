"""The sim's speech timing, per voice: /p b/ bursts found, releases against them, leads.

    python bench/bench_sim_speech.py [--seconds 40] [--voices kal ked slt espeak:en-us+f3]

For each voice, one take (seed 5, the sim config's defaults otherwise) is built and measured
from what it renders: the share of /p b/ (opening into a sound) whose release is pinned to a
burst found in the audio; the largest distance between the lips parting (``lips_closed``
turning false on a 0.1 ms grid) and that burst; the mean lead over speech phones; and the cost
of evaluating a block of 8 frames (``Performance.blendshapes``). Figures depend on how busy
the cores are: the load average is printed with them.
"""

from __future__ import annotations

import argparse
import itertools
import os
import time

import numpy as np

from sim.config import load_sim_config
from sim.performance import PerformanceConfig, build_performance
from sim.visemes import lips_closed


def measure(voice: str, seconds: float) -> str:
    cfg = load_sim_config(None, seed=5, duration_s=seconds, **{"speech.voice": voice})
    t0 = time.perf_counter()
    perf = build_performance(PerformanceConfig.from_sim(cfg))
    build_s = time.perf_counter() - t0
    labels = [p.label for p in perf.phones]
    opening = sum(1 for a, b in itertools.pairwise(labels)
                  if a in ("p", "b") and b not in ("p", "b", "m", "em", "pau"))  # fmt: skip
    releases = perf.bilabial_release_s()
    worst_ms = 0.0
    for r in releases:
        t = r + np.arange(-0.03, 0.03, 0.0001)
        closed = lips_closed(perf.blendshapes(t))
        opens = np.nonzero(closed[:-1] & ~closed[1:])[0]
        if len(opens) == 0:
            worst_ms = float("inf")
            continue
        k = opens[np.argmin(np.abs(t[opens] - r))]
        worst_ms = max(worst_ms, 1000 * abs(t[k] + 0.00005 - r))
    lead = perf.delivery.lead_s[np.array(labels) != "pau"] if perf.delivery else np.zeros(1)
    ts = np.arange(8) / 60.0
    t0 = time.perf_counter()
    for k in range(100):
        perf.blendshapes(ts + k * 0.13)
    block_ms = (time.perf_counter() - t0) * 10.0
    return (f"{voice:24s} releases {len(releases):3d} of {opening:3d} opening /p b/, lips part "
            f"within {worst_ms:.2f} ms of the burst; lead mean {1000 * lead.mean():.1f} ms "
            f"(sd {1000 * lead.std():.0f}); build {build_s:.1f} s; 8 frames {block_ms:.1f} ms")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=40.0)
    ap.add_argument("--voices", nargs="+", default=["kal", "ked", "slt", "espeak:en-us+f3"])
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.1f}")
    for v in args.voices:
        print(measure(v, args.seconds), flush=True)


if __name__ == "__main__":
    main()
