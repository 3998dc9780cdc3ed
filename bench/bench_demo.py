"""The cold ``avrig demo`` wall time, alone or beside a competing CPU-bound process.

    python bench/bench_demo.py [--competitors 1] [--out /tmp/demo-bench] [--quick]

Removes ``--out``, optionally starts N competitors (each one Python busy loop at the
demo's own priority unless ``--nice``: one CPU-bound process per competitor), runs ``avrig demo --out OUT --preview 0
--no-progress`` in a subprocess, and prints the demo's own expectation (its first lines),
the time left it says after each step (beside the bench's own clock), the training steps it
sized to the budget, the labels' and the network's accuracy, the seconds of each step (from
the bench's timestamps of the demo's step lines), the total, and the load average before
and after. The issue's budget: 10 minutes on 2 quiet cores, 15
beside one competitor. Long (6-15 minutes): a benchmark, never a test.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BUSY = "while True: pass"
# the demo's lines shown as they come, with the bench's own clock: the expectation, the time
# left after each step, the training it sized, and the two accuracy figures
SHOWN = ("this will take", "so far", "steps of", "stopping at", "labels vs the simulator",
         "on the held-out subject")  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--competitors", type=int, default=0, help="CPU-bound processes beside it")
    p.add_argument("--nice", type=int, default=0, help="the competitors' niceness (0: as the demo)")
    p.add_argument("--out", type=Path, default=Path("/tmp/demo-bench"))
    p.add_argument("--quick", action="store_true", help="avrig demo --quick (smoke)")
    a = p.parse_args()
    if a.out.exists():
        shutil.rmtree(a.out)
    load0 = os.getloadavg()[0]
    busy = [
        subprocess.Popen(["nice", "-n", str(a.nice), sys.executable, "-c", BUSY])
        for _ in range(a.competitors)
    ]
    cmd = [sys.executable, "-m", "avrig", "demo", "--out", str(a.out), "--preview", "0",
           "--no-progress", *(["--quick"] if a.quick else [])]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(REPO), "DEPTHAI_TELEMETRY": "0"}
    t0 = time.monotonic()
    first: dict[str, float] = {}
    try:
        with subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=env) as proc:
            assert proc.stdout is not None
            for line in proc.stdout:
                now = time.monotonic() - t0
                m = re.match(r"\[demo (\S+ \w+|start|done)\]", line)
                if m and m.group(1) not in first:
                    first[m.group(1)] = now
                if any(k in line for k in SHOWN):
                    print(f"{now:7.1f} s  {line.rstrip()}", flush=True)
            rc = proc.wait()
    finally:
        for b in busy:
            b.kill()
            b.wait()
    total = time.monotonic() - t0
    names = list(first)
    for k, name in enumerate(names[:-1]):
        print(f"  {name:<12} {first[names[k + 1]] - first[name]:7.1f} s")
    print(f"demo exit {rc}: {total:.0f} s ({total / 60:.1f} min) with {a.competitors} "
          f"competitor(s); load average {load0:.1f} before, {os.getloadavg()[0]:.1f} after "
          f"on {os.cpu_count()} cores")  # fmt: skip


if __name__ == "__main__":
    main()
