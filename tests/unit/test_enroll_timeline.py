"""`avrig enroll`'s timeline: prompts and hold windows both count from the take's first
written message, so a camera that boots for seconds (as an OAK does) and a microphone that
starts late move the whole take, never the holds against the prompts.

The stand-in person watches the prompter's lines and performs each prompt a reaction time
after it is shown; the stand-in camera's depth says which prompt the person is performing (a code per
prompt), so each frame picked for a hold shows whether it really is that hold."""

from __future__ import annotations

import io
import time
from pathlib import Path

import numpy as np

from avrig.commands.enroll import hold_frames, prompted_recorder
from capture.messages import NS_PER_S, DepthFrame
from fitting.enrollment import ScriptTiming, enrollment_script, take_t0_ns
from sync.recorder import RecordConfig
from tests.unit.test_recorder import Script, StandInCamera, StandInMicrophone

BOOT_S = 2.5  # the camera's open() takes this long
MIC_LATE_S = 0.8  # the microphone's first sample comes this long after it opened
REACTION_S = 0.2
RELAXED_MM = 500


class Person:
    """Reads the prompter's output; performs prompt ``i`` from REACTION_S after it is shown."""

    def __init__(self, names: list[str]) -> None:
        self.names = names
        self.events: list[tuple[int, int]] = []  # (host ns the person acts, depth code)
        self._buf = io.StringIO()

    def write(self, text: str) -> int:
        now = time.monotonic_ns() + round(REACTION_S * NS_PER_S)
        for line in text.splitlines():
            if line.startswith("["):
                i = int(line[1 : line.index("/")]) - 1
                self.events.append((now, self.code(i)))
            elif line.strip() == "relax.":
                self.events.append((now, RELAXED_MM))
        return len(text)

    def flush(self) -> None:
        pass

    @staticmethod
    def code(i: int) -> int:
        return RELAXED_MM + 20 * (i + 1)

    def depth_at(self, t_ns: int) -> int:
        code = RELAXED_MM
        for when, c in self.events:
            if when <= t_ns:
                code = c
        return code


class BootingCamera(StandInCamera):
    """Takes BOOT_S to open; its frames start then and show the person's expression."""

    def __init__(self, person: Person, seconds: float) -> None:
        self.person, self.seconds = person, seconds
        super().__init__(Script(t0_ns=time.monotonic_ns(), seconds=seconds))

    def open(self) -> None:
        time.sleep(BOOT_S)
        super().__init__(Script(t0_ns=time.monotonic_ns() + 50_000_000, seconds=self.seconds))
        super().open()

    def read(self, timeout_s: float):  # type: ignore[no-untyped-def]
        msg = super().read(timeout_s)
        if isinstance(msg, DepthFrame):
            code = self.person.depth_at(msg.stamp.t_host_ns or msg.stamp.t_arrival_ns)
            msg = DepthFrame(msg.stamp, np.full_like(msg.depth_mm, code))
        return msg


class LateMicrophone(StandInMicrophone):
    def __init__(self, seconds: float) -> None:
        self.seconds = seconds
        super().__init__(Script(t0_ns=time.monotonic_ns(), seconds=seconds))

    def open(self) -> None:
        super().__init__(Script(t0_ns=time.monotonic_ns(), seconds=self.seconds,
                                mic_start_ns=round(MIC_LATE_S * NS_PER_S)))  # fmt: skip
        super().open()


def test_holds_land_on_the_frames_of_their_prompts(tmp_path: Path) -> None:
    timing = ScriptTiming(hold_s=(1.2, 1.2), ramp_s=0.2, gap_s=0.6,
                          expressions=("neutral", "jaw_open", "smile"), calibration=False)  # fmt: skip
    segments = enrollment_script(0, timing)
    seconds = segments[-1].end_s + 1.0
    person = Person([s.name for s in segments])
    cam, mic = BootingCamera(person, seconds + 2.0), LateMicrophone(seconds + 2.0)
    rc = RecordConfig(out_dir=tmp_path, subject="S01", take="enroll", backend="standin",
                      seconds=seconds, status_interval_s=0.1)  # fmt: skip
    t_wall0 = time.monotonic_ns()  # what avrig enroll used to take as the script's zero
    result = prompted_recorder(cam, mic, rc, segments, stream=person).run()
    assert result.error is None
    t0 = take_t0_ns(result.path)
    assert (t0 - t_wall0) / NS_PER_S > BOOT_S  # the take starts after the camera booted
    frames = hold_frames(result.path, segments, t0, per_hold=4, neutral_frames=4)
    index = {s.name: i for i, s in enumerate(segments)}
    got = [(f.segment, int(f.depth_mm.flat[0])) for f in frames]
    print(f"take zero {(t0 - t_wall0) / 1e9:.2f} s after the wall clock's; frames {got}")
    assert {name for name, _ in got} == set(index)
    assert all(code == Person.code(index[name]) for name, code in got)
    # the old zero (the wall clock before the devices opened) picks the wrong frames
    stale = hold_frames(result.path, segments, t_wall0, per_hold=4, neutral_frames=4)
    wrong = [f for f in stale if int(f.depth_mm.flat[0]) != Person.code(index[f.segment])]
    assert len(wrong) > len(stale) // 2
