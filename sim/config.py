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
    voice = "kal"            # Festival voice: "kal" or "slt"
    lead_ms = 80.0           # the lips lead the sound by this much
    snr_db = 30.0            # speech to room noise at the microphone
    babble = false           # a second voice in the background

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

    [mic]
    rate_hz = 16000
    block_frames = 160
    drift_ppm = -25.0        # sample clock rate error against the host clock
    jitter_ms = 1.0          # std of the ADC time stamp jitter (PortAudio's inputBufferAdcTime)
    latency_ms = 0.0         # acoustic/ADC latency: the sound is recorded this late, which no
                             # timestamp shows (a real A/V lag)
    transport_ms = 10.0      # block arrival after its last sample
    overflow_rate = 0.0      # fraction of blocks lost to input overflows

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

PACINGS = ("realtime", "virtual")
KINDS = ("speech", "enrollment")
VOICES = ("kal", "slt")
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
    snr_db: float = 30.0
    babble: bool = False

    def __post_init__(self) -> None:
        _check(self.voice in VOICES, "speech.voice", f"must be one of {VOICES}")
        _check(-50.0 <= self.lead_ms <= 300.0, "speech.lead_ms", "must be within -50..300 ms")
        _check(-10.0 <= self.snr_db <= 80.0, "speech.snr_db", "must be within -10..80 dB")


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

    def __post_init__(self) -> None:
        _check(self.rate_hz == 16_000, "mic.rate_hz", "must be 16000 (the simulator's speech rate)")
        _check(16 <= self.block_frames <= 8192, "mic.block_frames", "must be within 16..8192")
        _check(abs(self.drift_ppm) <= 1000, "mic.drift_ppm", "must be within +-1000")
        _check(0 <= self.jitter_ms <= 50, "mic.jitter_ms", "must be within 0..50")
        _check(-100 <= self.latency_ms <= 500, "mic.latency_ms", "must be within -100..500")
        _check(0 <= self.transport_ms <= 500, "mic.transport_ms", "must be within 0..500")
        _check(0 <= self.overflow_rate < 0.5, "mic.overflow_rate", "must be within 0..0.5")

    @property
    def block_s(self) -> float:
        return self.block_frames / self.rate_hz


@dataclass(frozen=True)
class VideoSection:
    condition: str = "clean"

    def __post_init__(self) -> None:
        _check(self.condition in CONDITIONS, "video.condition", f"must be one of {CONDITIONS}")


@dataclass(frozen=True)
class SimConfig:
    seed: int = 0
    pacing: str = "virtual"
    duration_s: float = 30.0
    kind: str = "speech"
    subject: SubjectSection = field(default_factory=SubjectSection)
    speech: SpeechSection = field(default_factory=SpeechSection)
    camera: CameraSection = field(default_factory=CameraSection)
    mic: MicSection = field(default_factory=MicSection)
    video: VideoSection = field(default_factory=VideoSection)

    def __post_init__(self) -> None:
        _check(self.pacing in PACINGS, "pacing", f"must be one of {PACINGS}")
        _check(self.kind in KINDS, "kind", f"must be one of {KINDS}")
        _check(0.5 <= self.duration_s <= 4 * 3600, "duration_s", "must be within 0.5..14400 s")
        exact_div(self.mic.rate_hz, 100)  # 10 ms hops must be whole samples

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
