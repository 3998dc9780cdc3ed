"""`avrig record`'s status line says when the take runs slower than real time (the sim's
renderer under load) and gives the rates per second of take time, not only of wall time."""

from __future__ import annotations

import io

from avrig.commands.record import StatusPrinter
from sync.recorder import RecordStatus


def status(elapsed_s: float, rgb: float, depth: float, audio: float) -> RecordStatus:
    return RecordStatus(
        elapsed_s=elapsed_s,
        rate_hz={"rgb": rgb, "depth": depth, "audio": audio},
        written={"rgb": 1, "depth": 1, "audio": 1},
        dropped={},
        audio_dbfs=-20.0,
        audio_peak_dbfs=-6.0,
        drift_ppm={},
        disk_mb_s=1.0,
        file_bytes=1,
    )


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_a_take_rendered_at_a_fifth_of_real_time_says_so_with_take_time_rates() -> None:
    out, clock = io.StringIO(), Clock()
    p = StatusPrinter(out, clock=clock)
    clock.t += 5.0  # 5 s of wall time for 1 s of take: 60/30/100 show as 12/6/20 per wall s
    p(status(1.0, 12.0, 6.0, 20.0))
    line = out.getvalue().strip()
    assert "rendering slower than real time: 0.20x" in line
    assert "per take second: rgb 60 depth 30 audio 100" in line


def test_at_real_time_the_line_is_the_recorders_own() -> None:
    out, clock = io.StringIO(), Clock()
    p = StatusPrinter(out, clock=clock)
    for k in range(1, 4):
        clock.t += 1.0
        s = status(float(k), 60.0, 30.0, 100.0)
        p(s)
    assert out.getvalue().splitlines()[-1] == s.line()
    assert "slower than real time" not in out.getvalue()
