"""The enrollment protocol: what the subject is asked to do, when, and which frames fit the rig.

An enrollment take is a fixed script of prompts on the take's own timeline: second 0 is the
take's first written message (whichever device delivered first), which is also the instant
the recorder's status starts counting (``RecordStatus.elapsed_s``) and so the instant the
prompter shows its first countdown. Holds are timed from the same zero on every backend, so a
device that boots for seconds (an OAK) or a microphone that starts late moves the whole
timeline, never the holds against the prompts.

The script: a neutral face, prototypical expressions (after example-based facial rigging's
training poses) while the head turns slowly, and a short "pa-ba-pa" (three bilabial releases
with lips open between them: a precise A/V calibration of the session, measured from the
lips parting against the bursts in the audio).

A person does not perform a prompt at its instant: they start late (a reaction of a few
hundred ms), ramp at their own pace and drift. So the frames that fit the rig are taken from
the middle of each hold: from ``settle_s`` after the hold's scheduled start to ``margin_s``
before its end (:func:`fit_window_s`); ``settle_s`` (0.6 s) covers a human reaction time
(about 0.2-0.5 s to a visual prompt) plus the end of the ramp.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np

from capture.errors import ConfigError

HOLD = "hold"
CALIBRATION = "calibration"
SETTLE_S = 0.6  # from a hold's scheduled start to its first fitted frame (reaction + ramp)
MARGIN_S = 0.2  # from the last fitted frame to the hold's scheduled end
CALIBRATION_TEXT = "pa, ba, pa."


@dataclass(frozen=True)
class EnrollmentSegment:
    """One prompt of the script, on the take's timeline (seconds from its first message).

    For a hold, the face ramps from neutral over ``ramp_s`` from ``start_s``, holds ``weights``
    and ramps back to neutral by ``end_s``; a calibration prompt (``kind == "calibration"``)
    asks the subject to say ``say`` within ``[start_s, end_s]`` and has no weights.
    """

    name: str
    prompt: str
    weights: dict[str, float]
    start_s: float
    end_s: float
    ramp_s: float
    kind: str = HOLD
    say: str = ""

    @property
    def hold_start_s(self) -> float:
        return self.start_s + self.ramp_s

    @property
    def hold_end_s(self) -> float:
        return self.end_s - self.ramp_s


def _pair(stem: str, value: float) -> dict[str, float]:
    return {f"{stem}Left": value, f"{stem}Right": value}


class EnrollmentExpressions:
    """The prototypical expressions (after example-based facial rigging's training poses)."""

    TABLE: ClassVar[tuple[tuple[str, str, dict[str, float]], ...]] = (
        ("neutral", "Relax your face and look at the camera.", {}),
        ("jaw_open", "Open your jaw wide.", {"jawOpen": 0.9, **_pair("mouthLowerDown", 0.3)}),
        ("smile", "Smile broadly, showing your teeth.",
         {**_pair("mouthSmile", 0.9), **_pair("cheekSquint", 0.5), **_pair("eyeSquint", 0.3)}),
        ("pucker", "Pucker your lips as if for a kiss.", {"mouthPucker": 0.9}),
        ("funnel", "Round your lips into an 'oo', lips apart.",
         {"mouthFunnel": 0.85, "jawOpen": 0.2}),
        ("brows_up", "Raise your eyebrows as high as you can.",
         {"browInnerUp": 0.9, **_pair("browOuterUp", 0.9), **_pair("eyeWide", 0.4)}),
        ("frown", "Frown: pull your eyebrows down and together.",
         {**_pair("browDown", 0.9), **_pair("eyeSquint", 0.3)}),
        ("eyes_closed", "Close your eyes gently.", _pair("eyeBlink", 1.0)),
        ("mouth_stretch", "Stretch your lips wide, as in 'eee'.",
         {**_pair("mouthStretch", 0.8), "jawOpen": 0.1}),
        ("cheek_puff", "Puff out your cheeks with air.", {"cheekPuff": 0.9, "mouthClose": 0.05,
                                                          "jawOpen": 0.05}),
        ("lips_pressed", "Press your lips together firmly.", _pair("mouthPress", 0.9)),
        ("lips_rolled", "Roll both lips in over your teeth.",
         {"mouthRollLower": 0.8, "mouthRollUpper": 0.8}),
        ("mouth_frown", "Pull the corners of your mouth down.",
         {**_pair("mouthFrown", 0.85), "mouthShrugLower": 0.3}),
        ("jaw_left", "Slide your jaw to the left.", {"jawLeft": 0.8}),
        ("jaw_right", "Slide your jaw to the right.", {"jawRight": 0.8}),
        ("jaw_forward", "Push your jaw forward.", {"jawForward": 0.8}),
        ("sneer", "Wrinkle your nose.", {**_pair("noseSneer", 0.8), **_pair("mouthUpperUp", 0.3)}),
        ("tongue_out", "Stick out your tongue.", {"tongueOut": 0.9, "jawOpen": 0.35}),
        # the jaw's second opening (with jaw_open's 0.9 and the neutral's 0): speech opens
        # the jaw about 0.1-0.3, where a hinged jaw and a linear rig part most. Last, so the
        # holds before it keep their timing (and an older take's holds their place)
        ("jaw_small", "Open your jaw a little, as for a soft 'ah'.",
         {"jawOpen": 0.3, **_pair("mouthLowerDown", 0.1)}),
    )  # fmt: skip
    NAMES: ClassVar[tuple[str, ...]] = tuple(row[0] for row in TABLE)


@dataclass(frozen=True)
class ScriptTiming:
    """How long each part of the script lasts (seconds)."""

    hold_s: tuple[float, float] = (2.0, 3.0)
    ramp_s: float = 0.4
    gap_s: float = 0.6
    calibration_s: float = 3.0
    expressions: tuple[str, ...] = field(default=EnrollmentExpressions.NAMES)
    calibration: bool = True

    def __post_init__(self) -> None:
        if self.ramp_s <= 0 or self.gap_s < 0 or not 0 < self.hold_s[0] <= self.hold_s[1] <= 10:
            raise ConfigError(
                f"enrollment timing ramp_s={self.ramp_s}, gap_s={self.gap_s}, "
                f"hold_s={self.hold_s}.",
                hint="Use ramp_s=0.4, gap_s=0.6, hold_s=(2, 3).",
            )
        unknown = sorted(set(self.expressions) - set(EnrollmentExpressions.NAMES))
        if unknown or "neutral" not in self.expressions:
            raise ConfigError(
                f"enrollment expressions {list(self.expressions)}: unknown {unknown}"
                if unknown
                else "the enrollment script needs its neutral hold.",
                hint=f"Choose from {', '.join(EnrollmentExpressions.NAMES)}, neutral included.",
            )
        if not 1.0 <= self.calibration_s <= 10.0:
            raise ConfigError(
                f"calibration_s={self.calibration_s}.", hint="Use about 3 s for 'pa-ba-pa'."
            )


def enrollment_script(seed: int = 0, timing: ScriptTiming | None = None) -> list[EnrollmentSegment]:
    """The enrollment's prompts: each expression ramps in, holds 2-3 s, ramps out; then the
    "pa-ba-pa" calibration.

    Hold lengths are drawn from ``seed`` (``avrig enroll`` uses 0, so an operator always reads
    the same script); the order is fixed, neutral first.

    Raises:
        ConfigError: a bad timing (see :class:`ScriptTiming`).
    """
    timing = timing or ScriptTiming()
    rng = np.random.default_rng([seed, 0xE2011])
    table = {row[0]: row for row in EnrollmentExpressions.TABLE}
    segments = []
    t = timing.gap_s
    for name in (n for n in EnrollmentExpressions.NAMES if n in timing.expressions):
        _, prompt, weights = table[name]
        hold = float(rng.uniform(*timing.hold_s))
        end = t + 2 * timing.ramp_s + hold
        segments.append(EnrollmentSegment(name, prompt, dict(weights), t, end, timing.ramp_s))
        t = end + timing.gap_s
    if timing.calibration:
        segments.append(EnrollmentSegment(
            "pa_ba_pa", "Say 'pa - ba - pa' clearly, lips fully closed on each p and b.", {},
            t, t + timing.calibration_s, timing.ramp_s, CALIBRATION, CALIBRATION_TEXT,
        ))  # fmt: skip
    return segments


def enrollment_duration_s(segments: Sequence[EnrollmentSegment], gap_s: float = 0.6) -> float:
    """How long the take must last to hold the whole script (its last prompt plus a gap)."""
    return segments[-1].end_s + gap_s if segments else 0.0


def fit_window_s(
    seg: EnrollmentSegment, settle_s: float = SETTLE_S, margin_s: float = MARGIN_S
) -> tuple[float, float] | None:
    """Where a hold's frames may fit the rig (take seconds), or None for a calibration prompt
    or a hold too short to settle in."""
    if seg.kind != HOLD:
        return None
    a, b = seg.start_s + settle_s, seg.hold_end_s - margin_s
    return (a, b) if b > a else None


def take_t0_ns(take: Path) -> int:
    """The take's time zero on the host clock: its first written message (any stream).

    This is the instant ``RecordStatus.elapsed_s`` counts from, so the prompts the prompter
    showed and the holds read here share one timeline.

    Raises:
        ConfigError: the take has no messages.
    """
    from sync.session_reader import SessionReader

    first: int | None = None
    with SessionReader(take) as reader:
        for _s, _c, msg in reader.raw_messages(["/rgb", "/depth", "/audio"]):
            first = msg.log_time if first is None else min(first, msg.log_time)
    if first is None:
        raise ConfigError(f"{take} has no messages.", hint="Record the enrollment again.")
    return int(first)
