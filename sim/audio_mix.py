"""The simulated microphone's signal: clean speech plus room noise, hum and babble.

Levels are set against the speech's ACTIVE power (the mean power of 20 ms frames within
40 dB of the loudest frame, a simplified ITU-T P.56), so a take with long pauses gets the
same SNR as one without. Room noise is pink (1/f) with a brown (1/f^2) rumble below
about 100 Hz; mains hum is 50 Hz (or 60) with two harmonics. Babble is other speech
(another voice) looped under the talker at ``babble_db`` relative to the speech.

The room and the microphone colour the sound as a real one does: the talker reaches the
microphone through a room (:func:`room_impulse_response`: the direct sound at delay 0, a few
early reflections and an exponentially decaying diffuse tail of reverberation time
``rt60_s``, at ``drr_db`` direct-to-reverberant ratio), and the microphone's own response
(:func:`mic_response`: a low cut, a high roll-off and a presence bump, drawn from the seed)
shapes everything it hears. The direct path has no delay and the filters are causal with
sub-millisecond group delay above 1 kHz, so a burst is heard where it happened.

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
    rt60_s: float = 0.0
    drr_db: float = 6.0
    mic_colour: bool = False

    def __post_init__(self) -> None:
        if not -10.0 <= self.snr_db <= 80.0:
            raise ConfigError(f"snr_db={self.snr_db} is out of range.", hint="Use -10..80 dB.")
        if self.hum_hz not in (50.0, 60.0):
            raise ConfigError(f"hum_hz={self.hum_hz}.", hint="Mains hum is 50 or 60 Hz.")
        if self.babble_db is not None and not -60.0 <= self.babble_db <= 0.0:
            raise ConfigError(f"babble_db={self.babble_db}.", hint="Use -60..0 dB (e.g. -15).")
        if self.rate_hz <= 0:
            raise ConfigError(f"rate_hz={self.rate_hz}.", hint="Use 16000.")
        if not 0.0 <= self.rt60_s <= 2.0 or not -10.0 <= self.drr_db <= 30.0:
            raise ConfigError(
                f"rt60_s={self.rt60_s}, drr_db={self.drr_db}.",
                hint="Use rt60_s 0..2 (0: no room) and drr_db -10..30.",
            )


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


def room_impulse_response(
    rt60_s: float, drr_db: float, seed: int, rate_hz: int = 16_000
) -> np.ndarray:
    """A synthetic room impulse response (float64, peak 1 at sample 0).

    The direct sound at sample 0; four early reflections 2-15 ms later (each 3-9 dB down);
    then a diffuse tail, noise under an ``exp(-6.91 t / rt60)`` envelope (60 dB down at
    ``rt60_s``) starting at 5 ms, scaled so that its energy is ``drr_db`` below the direct
    sound's. The tail is low-passed a little (air and walls absorb the highs first).
    """
    from scipy.signal import butter, sosfilt

    rng = np.random.default_rng([seed, 0x2008])
    n = max(2, int(1.2 * rt60_s * rate_hz))
    h = np.zeros(n)
    t = np.arange(n) / rate_hz
    tail = rng.standard_normal(n) * np.exp(-6.91 * t / max(rt60_s, 1e-3)) * (t >= 0.005)
    tail = sosfilt(butter(2, 5000.0, fs=rate_hz, output="sos"), tail)
    tail *= np.sqrt(10 ** (-drr_db / 10) / (np.sum(tail**2) + 1e-12))
    h += tail
    for _ in range(4):
        k = int(rng.uniform(0.002, 0.015) * rate_hz)
        if k < n:
            h[k] += rng.choice([-1.0, 1.0]) * 10 ** (-rng.uniform(3, 9) / 20)
    h[0] = 1.0
    return h


def mic_response(x: np.ndarray, seed: int, rate_hz: int = 16_000) -> np.ndarray:
    """``x`` through a microphone drawn from ``seed`` (causal): a 2nd-order low cut at 60-200 Hz,
    a 2nd-order roll-off at 4.5-7.5 kHz, and a presence peak of 0-6 dB at 2-5 kHz."""
    from scipy.signal import butter, iirpeak, sosfilt, tf2sos

    rng = np.random.default_rng([seed, 0x3C])
    y = sosfilt(butter(2, rng.uniform(60, 200), "highpass", fs=rate_hz, output="sos"), x)
    y = sosfilt(butter(2, rng.uniform(4500, 7500), fs=rate_hz, output="sos"), y)
    f0, gain_db = rng.uniform(2000, 5000), rng.uniform(0.0, 6.0)
    b, a = iirpeak(f0, Q=1.5, fs=rate_hz)
    peak = sosfilt(tf2sos(b, a), y)
    return y + (10 ** (gain_db / 20) - 1.0) * peak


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
    if config.rt60_s > 0 and n:
        from scipy.signal import oaconvolve

        rir = room_impulse_response(config.rt60_s, config.drr_db, seed, config.rate_hz)
        x = oaconvolve(x, rir)[:n]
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
    if config.mic_colour and n:
        y = mic_response(y, seed, config.rate_hz)
    peak = float(np.max(np.abs(y))) if n else 0.0
    if peak > _FULL_SCALE:
        y *= _FULL_SCALE / peak
    return np.round(y).astype(np.int16)
