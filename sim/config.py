"""The simulator's configuration: one TOML file, every key with a documented default.

Example (every key is optional; these are the defaults)::

    seed = 0                 # seeds clocks, drops, noise and the performance
    pacing = "virtual"       # "realtime": messages arrive on the host's clock, as from a device;
                             # "virtual": as fast as possible on a virtual host clock (tests)
    duration_s = 30.0        # how long the performance lasts; the devices end after it
    kind = "speech"          # "speech" (sentences) or "enrollment" (held expressions)

    [subject]
    seed = 7                 # identity: the sim face's proportions, age, skin tone, extras
    facial_hair_p = 0.3      # probability of facial hair (stubble or a beard)
    glasses_p = 0.15         # probability of glasses
    asymmetry = 1.0          # scale of the left/right differences (0: a symmetric face)
    age_min = 0.0            # age-like factor range drawn from (0 about 20 years, 1 about 75)
    age_max = 1.0
    monk_min = 1.0           # Monk skin tone range drawn from (1 light .. 10 dark)
    monk_max = 10.0

    [speech]
    voice = "kal"            # Festival "kal", "ked" or "slt"; an espeak-ng voice with its variant,
                             # "espeak:en-us+f3" (`espeak-ng --voices=en`, variants in its !v);
                             # or "any": per take (seed), Festival or espeak-ng at even odds,
                             # then any of its voices
    lead_ms = 80.0           # the lips lead the sound by this much on average (mean over the
                             # take's speech phones; each phone's lead depends on its context)
    lead_jitter = 0.25       # std of the log of each phone's lead (seeded per phone)
    snr_db = 30.0            # speech to room noise at the microphone
    babble = false           # a second voice in the background
    articulation_min = 0.75  # per-subject articulation gain on every speech target, drawn
    articulation_max = 1.25  #   in [min, max] from subject.seed (hypo- to hyper-articulation)
    jaw_gain_min = 0.5       # per-subject jaw range, drawn in [min, max] from subject.seed
    jaw_gain_max = 1.5
    asymmetry_max = 0.25     # per-subject left/right imbalance, drawn in [-max, max]
    utterance_gain_sd = 0.12 # std of the log of each utterance's gain (and, apart, its jaw's)
    pitch_sd_st = 1.5        # per take: the voice's pitch shift, std in semitones
    formant_sd = 0.05        # per take: vocal-tract (formant) ratio, std of its log
    tempo_sd = 0.06          # per take: speaking rate, std of its log (phone times follow)
    rt60_max_s = 0.5         # per take: room reverberation time drawn in [0, max] (0: dry)
    drr_min_db = 3.0         # per take: direct-to-reverberant ratio drawn in [min, max]
    drr_max_db = 15.0
    mic_colour = true        # per take: a microphone response (low cut, roll-off, presence)

    [behaviour]
    emotion_p = 0.5          # chance that an utterance wears an emotion (smile, frown, ...)
    emotion_min = 0.3        # its intensity, drawn in [min, max]
    emotion_max = 1.0
    mouth_actions_per_min = 6.0  # silent lip presses, bites, pouts, smiles, jaw drops and
                             # swallows, in pauses lengthened to hold them (per minute of take)
    enroll_reaction_min_s = 0.25 # enrollment: the subject starts each hold late after its
    enroll_reaction_max_s = 0.7  #   prompt, by a reaction drawn in [min, max]
    enroll_gain_sd = 0.15    # under/overshoot: std of the log of each hold's intensity
    enroll_coactivation = 1.0  # scale of the muscles that come along (a smile lifts the cheeks)
    enroll_drift = 0.1       # std of the intensity's relative drift over a hold
    enroll_tremor = 0.02     # amplitude of a 4-9 Hz tremor on the held controls

    [camera]
    width = 640              # RGB and (registered) depth resolution
    height = 400
    rgb_fps = 60.0
    depth_fps = 30.0
    offset_s = 1234.5        # device clock minus host clock at the start
    drift_ppm = 40.0         # device clock rate error
    jitter_ms = 0.5          # std of host-side timestamp jitter (arrival and SDK host stamps)
    latency_ms = 8.0         # mean transport latency, device to host (always positive)
    drop_rate = 0.0          # fraction of frames lost in transport (sequence gaps)
    host_stamps = true       # the SDK's host-synced stamp (depthai's getTimestamp) is given
    exposure_us = 8000
    reset_at_s = 0.0         # the camera resets this far into the take (0: never): its link
                             # errors, it is off the bus for reset_outage_s, then comes back
                             # with its device clock and sequence numbers restarted from zero
    reset_outage_s = 1.5     # how long a reset camera is gone (an OAK reboots in 1-3 s)

    [mic]
    rate_hz = 16000
    block_frames = 160
    drift_ppm = -25.0        # sample clock rate error against the host clock
    jitter_ms = 1.0          # std of the ADC time stamp jitter (PortAudio's inputBufferAdcTime)
    latency_ms = 0.0         # acoustic/ADC latency: the sound is recorded this late, which no
                             # timestamp shows (a real A/V lag)
    transport_ms = 10.0      # block arrival after its last sample
    overflow_rate = 0.0      # fraction of blocks lost to input overflows
    unplug_at_s = 0.0        # the microphone is unplugged this far into the take (0: never):
                             # its stream errors, it is gone for unplug_s, then it is back
                             # (same name; its sample count restarts from zero)
    unplug_s = 1.0           # how long it stays unplugged

    [video]
    condition = "clean"      # clean | noisy | dark | blur | occluded
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from capture.errors import ConfigError
from capture.messages import exact_div
from sim.speech import VOICES, is_voice

PACINGS = ("realtime", "virtual")
KINDS = ("speech", "enrollment")
CONDITIONS = ("clean", "noisy", "dark", "blur", "occluded")


def _check(ok: bool, key: str, msg: str) -> None:
    if not ok:
        raise ConfigError(f"sim config: {key} {msg}.", hint="Fix the value in the sim config file.")


@dataclass(frozen=True)
class SubjectSection:
    """Who is in front of the camera: ``sim.face``'s generator, seeded (see the keys above)."""

    seed: int = 7
    facial_hair_p: float = 0.3
    glasses_p: float = 0.15
    asymmetry: float = 1.0
    age_min: float = 0.0
    age_max: float = 1.0
    monk_min: float = 1.0
    monk_max: float = 10.0

    def __post_init__(self) -> None:
        _check(self.seed >= 0, "subject.seed", "must be >= 0")
        _check(0.0 <= self.facial_hair_p <= 1.0, "subject.facial_hair_p", "must be within 0..1")
        _check(0.0 <= self.glasses_p <= 1.0, "subject.glasses_p", "must be within 0..1")
        _check(0.0 <= self.asymmetry <= 2.0, "subject.asymmetry", "must be within 0..2")
        _check(0.0 <= self.age_min <= self.age_max <= 1.0, "subject.age_min/age_max",
               "must satisfy 0 <= age_min <= age_max <= 1")  # fmt: skip
        _check(1.0 <= self.monk_min <= self.monk_max <= 10.0, "subject.monk_min/monk_max",
               "must satisfy 1 <= monk_min <= monk_max <= 10")  # fmt: skip


@dataclass(frozen=True)
class SpeechSection:
    voice: str = "kal"
    lead_ms: float = 80.0
    lead_jitter: float = 0.25
    snr_db: float = 30.0
    babble: bool = False
    articulation_min: float = 0.75
    articulation_max: float = 1.25
    jaw_gain_min: float = 0.5
    jaw_gain_max: float = 1.5
    asymmetry_max: float = 0.25
    utterance_gain_sd: float = 0.12
    pitch_sd_st: float = 1.5
    formant_sd: float = 0.05
    tempo_sd: float = 0.06
    rt60_max_s: float = 0.5
    drr_min_db: float = 3.0
    drr_max_db: float = 15.0
    mic_colour: bool = True

    def __post_init__(self) -> None:
        _check(is_voice(self.voice) or self.voice == "any", "speech.voice",
               f"must be one of {(*VOICES, 'any')} or an espeak-ng voice like 'espeak:en-us+f3'")  # fmt: skip
        _check(-50.0 <= self.lead_ms <= 300.0, "speech.lead_ms", "must be within -50..300 ms")
        _in(self.lead_jitter, 0.0, 1.0, "speech.lead_jitter")
        _check(-10.0 <= self.snr_db <= 80.0, "speech.snr_db", "must be within -10..80 dB")
        _check(0.2 <= self.articulation_min <= self.articulation_max <= 2.0,
               "speech.articulation_min/max", "must satisfy 0.2 <= min <= max <= 2")  # fmt: skip
        _check(0.2 <= self.jaw_gain_min <= self.jaw_gain_max <= 2.0,
               "speech.jaw_gain_min/max", "must satisfy 0.2 <= min <= max <= 2")  # fmt: skip
        _in(self.asymmetry_max, 0.0, 1.0, "speech.asymmetry_max")
        _in(self.utterance_gain_sd, 0.0, 0.5, "speech.utterance_gain_sd")
        _in(self.pitch_sd_st, 0.0, 4.0, "speech.pitch_sd_st")
        _in(self.formant_sd, 0.0, 0.1, "speech.formant_sd")
        _in(self.tempo_sd, 0.0, 0.15, "speech.tempo_sd")
        _in(self.rt60_max_s, 0.0, 1.5, "speech.rt60_max_s")
        _check(-10.0 <= self.drr_min_db <= self.drr_max_db <= 30.0, "speech.drr_min_db/max_db",
               "must satisfy -10 <= min <= max <= 30")  # fmt: skip


def _in(value: float, lo: float, hi: float, key: str) -> None:
    _check(lo <= value <= hi, key, f"must be within {lo}..{hi}")


@dataclass(frozen=True)
class BehaviourSection:
    emotion_p: float = 0.5
    emotion_min: float = 0.3
    emotion_max: float = 1.0
    mouth_actions_per_min: float = 6.0
    enroll_reaction_min_s: float = 0.25
    enroll_reaction_max_s: float = 0.7
    enroll_gain_sd: float = 0.15
    enroll_coactivation: float = 1.0
    enroll_drift: float = 0.1
    enroll_tremor: float = 0.02

    def __post_init__(self) -> None:
        _in(self.emotion_p, 0.0, 1.0, "behaviour.emotion_p")
        _check(0.0 <= self.emotion_min <= self.emotion_max <= 1.5, "behaviour.emotion_min/max",
               "must satisfy 0 <= min <= max <= 1.5")  # fmt: skip
        _in(self.mouth_actions_per_min, 0.0, 60.0, "behaviour.mouth_actions_per_min")
        _check(0.0 <= self.enroll_reaction_min_s <= self.enroll_reaction_max_s <= 2.0,
               "behaviour.enroll_reaction_min_s/max_s", "must satisfy 0 <= min <= max <= 2")  # fmt: skip
        _in(self.enroll_gain_sd, 0.0, 0.5, "behaviour.enroll_gain_sd")
        _in(self.enroll_coactivation, 0.0, 2.0, "behaviour.enroll_coactivation")
        _in(self.enroll_drift, 0.0, 0.5, "behaviour.enroll_drift")
        _in(self.enroll_tremor, 0.0, 0.1, "behaviour.enroll_tremor")


@dataclass(frozen=True)
class CameraSection:
    width: int = 640
    height: int = 400
    rgb_fps: float = 60.0
    depth_fps: float = 30.0
    offset_s: float = 1234.5
    drift_ppm: float = 40.0
    jitter_ms: float = 0.5
    latency_ms: float = 8.0
    drop_rate: float = 0.0
    host_stamps: bool = True
    exposure_us: int = 8000
    reset_at_s: float = 0.0
    reset_outage_s: float = 1.5

    def __post_init__(self) -> None:
        _check(160 <= self.width <= 1920 and 120 <= self.height <= 1080, "camera.width/height",
               "must be within 160x120..1920x1080")  # fmt: skip
        _check(0 < self.rgb_fps <= 120, "camera.rgb_fps", "must be within 0..120")
        ratio = self.rgb_fps / self.depth_fps if self.depth_fps > 0 else 0.0
        _check(ratio >= 1 and abs(ratio - round(ratio)) < 1e-9, "camera.depth_fps",
               "must divide rgb_fps (depth is rendered with every n-th RGB frame)")  # fmt: skip
        _check(abs(self.drift_ppm) <= 1000, "camera.drift_ppm", "must be within +-1000")
        _check(0 <= self.jitter_ms <= 50, "camera.jitter_ms", "must be within 0..50")
        _check(0 <= self.latency_ms <= 500, "camera.latency_ms", "must be within 0..500")
        _check(0 <= self.drop_rate < 0.5, "camera.drop_rate", "must be within 0..0.5")
        _check(0 < self.exposure_us < 1e6 / self.rgb_fps, "camera.exposure_us",
               "must be positive and shorter than a frame")  # fmt: skip
        _check(self.reset_at_s == 0 or self.reset_at_s >= 0.5, "camera.reset_at_s",
               "must be 0 (never) or at least 0.5 s into the take")  # fmt: skip
        _check(
            0.1 <= self.reset_outage_s <= 60, "camera.reset_outage_s", "must be within 0.1..60 s"
        )

    @property
    def depth_every(self) -> int:
        """Depth is rendered with every n-th RGB frame (same instant, as a synced OAK)."""
        return round(self.rgb_fps / self.depth_fps)


@dataclass(frozen=True)
class MicSection:
    rate_hz: int = 16_000
    block_frames: int = 160
    drift_ppm: float = -25.0
    jitter_ms: float = 1.0
    latency_ms: float = 0.0
    transport_ms: float = 10.0
    overflow_rate: float = 0.0
    unplug_at_s: float = 0.0
    unplug_s: float = 1.0

    def __post_init__(self) -> None:
        _check(self.rate_hz == 16_000, "mic.rate_hz", "must be 16000 (the simulator's speech rate)")
        _check(16 <= self.block_frames <= 8192, "mic.block_frames", "must be within 16..8192")
        _check(abs(self.drift_ppm) <= 1000, "mic.drift_ppm", "must be within +-1000")
        _check(0 <= self.jitter_ms <= 50, "mic.jitter_ms", "must be within 0..50")
        _check(-100 <= self.latency_ms <= 500, "mic.latency_ms", "must be within -100..500")
        _check(0 <= self.transport_ms <= 500, "mic.transport_ms", "must be within 0..500")
        _check(0 <= self.overflow_rate < 0.5, "mic.overflow_rate", "must be within 0..0.5")
        _check(self.unplug_at_s == 0 or self.unplug_at_s >= 0.5, "mic.unplug_at_s",
               "must be 0 (never) or at least 0.5 s into the take")  # fmt: skip
        _check(0.05 <= self.unplug_s <= 60, "mic.unplug_s", "must be within 0.05..60 s")

    @property
    def block_s(self) -> float:
        return self.block_frames / self.rate_hz


@dataclass(frozen=True)
class VideoSection:
    condition: str = "clean"

    def __post_init__(self) -> None:
        _check(self.condition in CONDITIONS, "video.condition", f"must be one of {CONDITIONS}")


@dataclass(frozen=True)
class ScriptStep:
    """One prompt of an enrollment script, as the sim performs it (set by the CLI wiring from
    the production protocol; not a TOML key). ``weights`` are the prompted controls as
    ``(name, value)`` pairs; ``say`` is text to speak (a calibration prompt) or empty."""

    name: str
    weights: tuple[tuple[str, float], ...]
    start_s: float
    end_s: float
    ramp_s: float
    say: str = ""

    def __post_init__(self) -> None:
        _check(0.0 <= self.start_s < self.end_s and self.ramp_s > 0,
               f"enrollment step {self.name!r}", "needs 0 <= start_s < end_s and ramp_s > 0")  # fmt: skip


@dataclass(frozen=True)
class SimConfig:
    seed: int = 0
    pacing: str = "virtual"
    duration_s: float = 30.0
    kind: str = "speech"
    subject: SubjectSection = field(default_factory=SubjectSection)
    speech: SpeechSection = field(default_factory=SpeechSection)
    behaviour: BehaviourSection = field(default_factory=BehaviourSection)
    camera: CameraSection = field(default_factory=CameraSection)
    mic: MicSection = field(default_factory=MicSection)
    video: VideoSection = field(default_factory=VideoSection)
    # The script an enrollment take performs (kind = "enrollment"): passed in by the wiring
    # that records it (avrig enroll), never read from TOML. Empty: a neutral face.
    enrollment: tuple[ScriptStep, ...] = ()

    def __post_init__(self) -> None:
        _check(self.pacing in PACINGS, "pacing", f"must be one of {PACINGS}")
        _check(self.kind in KINDS, "kind", f"must be one of {KINDS}")
        _check(0.5 <= self.duration_s <= 4 * 3600, "duration_s", "must be within 0.5..14400 s")
        exact_div(self.mic.rate_hz, 100)  # 10 ms hops must be whole samples
        _check(self.camera.reset_at_s + self.camera.reset_outage_s < self.duration_s
               or self.camera.reset_at_s == 0, "camera.reset_at_s",
               "plus reset_outage_s must end before duration_s")  # fmt: skip
        _check(self.mic.unplug_at_s + self.mic.unplug_s < self.duration_s
               or self.mic.unplug_at_s == 0, "mic.unplug_at_s",
               "plus unplug_s must end before duration_s")  # fmt: skip

    def replace(self, **changes: Any) -> SimConfig:
        """A copy with top-level keys or dotted section keys changed: ``replace(**{"camera.drift_ppm": 5})``."""
        top: dict[str, Any] = {}
        sections: dict[str, dict[str, Any]] = {}
        for key, value in changes.items():
            if "." in key:
                sec, sub = key.split(".", 1)
                sections.setdefault(sec, {})[sub] = value
            else:
                top[key] = value
        for sec, sub in sections.items():
            top[sec] = dataclasses.replace(getattr(self, sec), **sub)
        return dataclasses.replace(self, **top)


def _build(cls: type, data: dict[str, Any], where: str = "") -> Any:
    """``cls(**data)`` with sections built recursively, ints widened to floats, and an error
    naming the key for an unknown key or a value of the wrong type."""
    defaults = cls()
    known = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ConfigError(
            f"sim config: unknown key(s) {', '.join(where + k for k in unknown)}.",
            hint=f"Known keys here: {', '.join(where + k for k in known)}.",
        )
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        if cls is SimConfig and name == "enrollment":
            raise ConfigError(
                "sim config: enrollment is not a file key.",
                hint="The enrollment script comes from `avrig enroll`; drop it from the file.",
            )
        default = getattr(defaults, name)
        if dataclasses.is_dataclass(default):
            if not isinstance(value, dict):
                raise ConfigError(
                    f"sim config: [{where}{name}] must be a table.",
                    hint="Write it as a [section] with its keys below.",
                )
            kwargs[name] = _build(type(default), value, f"{where}{name}.")
            continue
        if isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if type(value) is not type(default):
            raise ConfigError(
                f"sim config: {where}{name} must be a {type(default).__name__}, got {value!r}.",
                hint="Fix the value in the sim config file.",
            )
        kwargs[name] = value
    return cls(**kwargs)


def load_sim_config(path: str | Path | None = None, **overrides: Any) -> SimConfig:
    """Read a sim config TOML file (``None``: all defaults), then apply dotted overrides.

    Raises:
        ConfigError: the file is missing, is not TOML, has an unknown key or a bad value.
    """
    data: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text())
        except FileNotFoundError:
            raise ConfigError(
                f"sim config {p} does not exist.", hint="Check the path given to --sim-config."
            ) from None
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(
                f"sim config {p} is not valid TOML: {e}.",
                hint="Fix the syntax (see docs/simulator.md).",
            ) from None
    cfg: SimConfig = _build(SimConfig, data)
    return cfg.replace(**overrides) if overrides else cfg
