"""`avrig replay --speed S`: latencies are taken on the replay's own clock.

The synchroniser's clock models follow devices that drift by ppm; a replay at half speed runs
the take's timeline at a factor of two, so latencies through them grew with the position in
the take (p50 4966 ms on a 10 s take at 0.5x). On the replay's clock they do not."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from avrig.cli import main
from tests.unit.test_inspect_export import _write_take


def test_half_speed_latencies_do_not_grow_through_the_take(model: Path, tmp_path: Path) -> None:
    from inference.live import LiveConfig, run_live
    from sync.replay import SessionReplay

    take = tmp_path / "t.mcap"
    _write_take(take, rgb_start_s=0.0, depth_gap=(9.0, 9.0))  # 4 s at 60 fps
    cfg = LiveConfig(model_path=model, read_timeout_s=5.0, replay=True)
    with SessionReplay(take, speed=0.5) as replay:
        stats = run_live(cfg, replay.camera, replay.microphone, [])
    assert stats.n_outputs > 200
    assert len(stats.camera_ns) == 0 and len(stats.microphone_ns) == 0  # not measured
    # Through the clock models the end-to-end latency grew by 1 s per second of take at 0.5x.
    # A worker that falls behind on a loaded machine also makes latencies grow, but then
    # avrig's own share (host clock to host clock) grows alike: the error is the growth of
    # end to end beyond avrig's share, and must be near 0.
    take_s = (stats.seq - stats.seq[0]) / 60.0
    beyond_s = (stats.end_to_end_ns - stats.added_ns) / 1e9
    slope = np.polyfit(take_s, beyond_s, 1)[0]
    assert abs(slope) < 0.25, f"end to end grows {slope:.2f} s per take second beyond avrig's"
    lines = "\n".join(stats.summary_lines())
    assert "on the replay's clock" in lines and "not measured on a replay" in lines


def test_speed_zero_says_as_fast_as_possible(
    model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    take = tmp_path / "t.mcap"
    _write_take(take, rgb_start_s=0.0, depth_gap=(9.0, 9.0))
    assert main(["replay", str(take), "--model", str(model), "--speed", "0"]) == 0
    err = capsys.readouterr().err
    assert "as fast as possible" in err and "maxx" not in err


def test_a_truncated_take_replays_with_a_one_line_warning(model: Path, tmp_path: Path) -> None:
    """In a subprocess: pytest records warnings itself, so only a real run shows how they
    print."""
    import os
    import subprocess
    import sys

    whole = tmp_path / "whole.mcap"
    _write_take(whole, rgb_start_s=0.0, depth_gap=(9.0, 9.0))
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(whole.read_bytes()[: whole.stat().st_size // 2])
    repo = Path(__file__).resolve().parents[2]
    p = subprocess.run(
        [sys.executable, "-m", "avrig", "replay", str(cut), "--model", str(model), "--speed", "0"],
        env={**os.environ, "PYTHONPATH": str(repo), "DEPTHAI_TELEMETRY": "0"},
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    lines = [line for line in p.stderr.splitlines() if "warning" in line.lower()]
    assert lines and all(line.startswith("avrig replay: warning: ") for line in lines), p.stderr
    assert "avrig recover" in lines[0] and "warnings.warn" not in p.stderr
