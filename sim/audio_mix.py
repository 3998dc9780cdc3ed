"""The simulated microphone's signal: clean speech plus room noise, hum and babble.

Levels are set against the speech's ACTIVE power (the mean power of 20 ms frames within
40 dB of the loudest frame, a simplified ITU-T P.56), so a take with long pauses gets the
same SNR as one without. Room noise is pink (1/f) with a brown (1/f^2) rumble below
about 100 Hz; mains hum is 50 Hz (or 60) with two harmonics. Babble is other speech
(another voice) looped under the talker at ``babble_db`` relative to the speech.

The mix is int16 and clip-safe: if a peak would pass full scale, the whole mix is scaled
down (a gain, not a clip), so the SNR survives.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from capture.errors import ConfigError

_FULL_SCALE = 32767.0


@dataclass(frozen=True)
class MixConfig:
    """What the microphone hears besides the talker.

    ``snr_db`` is speech active power over noise power (noise = room noise + hum);
    ``hum_db`` is the hum's power relative to the room noise (None: no hum);
    ``babble_db`` is the babble's active power relative to the speech's (None: no babble).
    """

    snr_db: float = 30.0
    hum_hz: float = 50.0
    hum_db: float | None = -6.0
    babble_db: float | None = None
    rate_hz: int = 16_000

    def __post_init__(self) -> None:
        if not -10.0 <= self.snr_db <= 80.0:
            raise ConfigError(f"snr_db={self.snr_db} is out of range.", hint="Use -10..80 dB.")
        if self.hum_hz not in (50.0, 60.0):
            raise ConfigError(f"hum_hz={self.hum_hz}.", hint="Mains hum is 50 or 60 Hz.")
        if self.babble_db is not None and not -60.0 <= self.babble_db <= 0.0:
            raise ConfigError(f"babble_db={self.babble_db}.", hint="Use -60..0 dB (e.g. -15).")
        if self.rate_hz <= 0:
            raise ConfigError(f"rate_hz={self.rate_hz}.", hint="Use 16000.")


def active_power(x: np.ndarray, rate_hz: int = 16_000, floor_db: float = 40.0) -> float:
    """Mean power of the 20 ms frames within ``floor_db`` of the loudest frame."""
    x = np.asarray(x, dtype=np.float64)
    n = max(1, rate_hz // 50)
    frames = len(x) // n
    if frames == 0:
        return float(np.mean(x**2)) if len(x) else 0.0
    power = np.mean(x[: frames * n].reshape(frames, n) ** 2, axis=1)
    top = power.max()
    if top <= 0:
        return 0.0
    return float(power[power >= top * 10 ** (-floor_db / 10)].mean())


def room_noise(n: int, seed: int, rate_hz: int = 16_000) -> np.ndarray:
    """Unit-power pink noise with a brown rumble below ~100 Hz (float64)."""
    rng = np.random.default_rng([seed, 0x401CE])
    spectrum = np.fft.rfft(rng.standard_normal(n))
    f_hz = np.fft.rfftfreq(n, 1.0 / rate_hz)
    f_hz[0] = f_hz[1] if n > 1 else 1.0
    shape = 1.0 / np.sqrt(f_hz) + 10.0 / f_hz * (f_hz < 100.0)  # pink, plus brown rumble
    shape[f_hz < 20.0] *= (f_hz[f_hz < 20.0] / 20.0) ** 2  # a mic's low cut at 20 Hz
    y = np.fft.irfft(spectrum * shape, n)
    return y / (np.sqrt(np.mean(y**2)) + 1e-12)


def hum(n: int, seed: int, hum_hz: float = 50.0, rate_hz: int = 16_000) -> np.ndarray:
    """Unit-power mains hum: the fundamental and two odd harmonics, seeded phases."""
    rng = np.random.default_rng([seed, 0x50])
    t = np.arange(n) / rate_hz
    y = sum(a * np.sin(2 * np.pi * k * hum_hz * t + rng.uniform(0, 2 * np.pi))
            for k, a in ((1, 1.0), (3, 0.4), (5, 0.15)))  # fmt: skip
    y = np.asarray(y, dtype=np.float64)
    return y / (np.sqrt(np.mean(y**2)) + 1e-12)


def mix_microphone(
    speech: np.ndarray,
    config: MixConfig,
    seed: int,
    babble: np.ndarray | None = None,
) -> np.ndarray:
    """The microphone's int16 samples: ``speech`` plus noise (and babble) at the set levels.

    Args:
        speech: the clean int16 track at the mouth.
        config: levels.
        seed: draws the noise and hum phases.
        babble: other speech, looped or cut to the length of ``speech``; used when
            ``config.babble_db`` is set.

    Raises:
        ConfigError: ``babble_db`` is set but no babble was given.
    """
    x = np.asarray(speech, dtype=np.float64)
    n = len(x)
    p_speech = active_power(x, config.rate_hz)
    if p_speech == 0.0:  # a silent take (enrollment): noise at a quiet room's level
        p_speech = (0.05 * _FULL_SCALE) ** 2
    p_noise = p_speech * 10 ** (-config.snr_db / 10)
    noise = room_noise(n, seed, config.rate_hz)
    if config.hum_db is not None:
        g = 10 ** (config.hum_db / 20)
        noise = (noise + g * hum(n, seed, config.hum_hz, config.rate_hz)) / np.sqrt(1 + g * g)
    y = x + np.sqrt(p_noise) * noise
    if config.babble_db is not None:
        if babble is None or len(babble) == 0:
            raise ConfigError(
                "babble_db is set but no babble samples were given.",
                hint="Pass other speech as `babble`, or set babble_db=None.",
            )
        b = np.resize(np.asarray(babble, dtype=np.float64), n)
        p_b = active_power(b, config.rate_hz)
        if p_b > 0:
            y += b * np.sqrt(p_speech * 10 ** (config.babble_db / 10) / p_b)
    peak = float(np.max(np.abs(y))) if n else 0.0
    if peak > _FULL_SCALE:
        y *= _FULL_SCALE / peak
    return np.round(y).astype(np.int16)
