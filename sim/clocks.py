"""The simulated devices' clocks: when each sample truly happened, what its stamps say,
and when it reaches the host.

Everything here is a pure function of the config and a seed, evaluated per sample index,
so a take is the same however fast it is read and the truth is known exactly.

The camera's sensor runs at ``rgb_fps`` on the camera's own crystal, so frame ``k`` is
exposed at ``k / rgb_fps`` *device* seconds; in host time the period is longer or shorter by
the drift. The device stamp is exact on the device clock (as the OAK's hardware stamps are);
the SDK's host-synced stamp (depthai's ``getTimestamp``) is unbiased but jittery; arrival is
later by a transport latency that is never negative.

The microphone's sample clock runs at ``rate_hz * (1 + drift)`` in host time. Its "device
time" is the sample count (``first_sample / rate_hz``); the ADC stamp PortAudio reports is
on the host clock and jittery. ``mic.latency_ms`` delays the *sound* against every stamp: a
real A/V lag that no timestamp reveals, which the labeller's A/V check must find.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from sim.config import CameraSection, MicSection

NS = 1_000_000_000
# A reset OAK's device clock counts from its boot: its first frame after the reset is stamped
# about this much device time after zero.
DEVICE_BOOT_NS = 400_000_000
# Noise and drops of a device's later sessions come from other hash streams than its first.
_SESSION_SEED_STEP = 7919
I64 = npt.NDArray[np.int64]

# Stereo depth is computed on the device after both images are read out: it reaches the
# host this much later than the colour frame of the same instant (measured order of an OAK-D).
DEPTH_EXTRA_LATENCY_NS = 6_000_000


@dataclass(frozen=True)
class CameraClock:
    """Frame timing of a simulated camera started at true host time ``t_start_ns``."""

    cfg: CameraSection
    t_start_ns: int
    seed: int
    device_t0_ns: int = 0
    device_origin_ns: int | None = None
    """Device stamp of frame 0; None: the host start plus ``offset_s`` (a device clock
    that has run since long before the take)."""

    @property
    def period_host_ns(self) -> float:
        return NS / self.cfg.rgb_fps / (1.0 + self.cfg.drift_ppm * 1e-6)

    @property
    def clock_id(self) -> str:
        return "sim:camera:device"

    def true_time(self, k: npt.ArrayLike) -> I64:
        """True host time (ns) of the middle of frame ``k``'s exposure."""
        k = np.asarray(k, dtype=np.int64)
        return self.t_start_ns + np.round(k * self.period_host_ns).astype(np.int64)

    def device_time(self, k: npt.ArrayLike) -> I64:
        """The device stamp of frame ``k``: exact on the device clock."""
        k = np.asarray(k, dtype=np.int64)
        base = self.device_origin_ns
        if base is None:
            base = self.device_t0_ns + round(self.cfg.offset_s * NS) + self.t_start_ns
        return base + np.round(k * (NS / self.cfg.rgb_fps)).astype(np.int64)

    def host_stamp(self, k: npt.ArrayLike, stream: int) -> I64:
        """The SDK's host-synced stamp: the true time plus zero-mean jitter."""
        k = np.atleast_1d(np.asarray(k, dtype=np.int64))
        jitter = self._noise(k, stream * 2 + 1) * (self.cfg.jitter_ms * 1e6)
        return self.true_time(k) + np.round(jitter).astype(np.int64)

    def arrival(self, k: npt.ArrayLike, stream: int) -> I64:
        """Arrival on the host: after the second half of the exposure, a fixed latency and a
        positive random extra (half-normal with the jitter's scale)."""
        k = np.atleast_1d(np.asarray(k, dtype=np.int64))
        extra = np.abs(self._noise(k, stream * 2 + 2)) * (self.cfg.jitter_ms * 1e6)
        fixed = self.cfg.exposure_us * 500 + self.cfg.latency_ms * 1e6
        if stream == 1:
            fixed += DEPTH_EXTRA_LATENCY_NS
        return self.true_time(k) + np.round(fixed + extra).astype(np.int64)

    def dropped(self, k: npt.ArrayLike, stream: int) -> npt.NDArray[np.bool_]:
        """Whether frame ``k`` of ``stream`` (0 RGB, 1 depth) is lost in transport."""
        k = np.atleast_1d(np.asarray(k, dtype=np.int64))
        if self.cfg.drop_rate <= 0:
            return np.zeros(k.shape, dtype=bool)
        return _hash_uniform(self.seed, 10 + stream, k) < self.cfg.drop_rate

    def _noise(self, k: I64, stream: int) -> npt.NDArray[np.float64]:
        return _hash_normal(self.seed, stream, k)


@dataclass(frozen=True)
class MicClock:
    """Sample timing of a simulated microphone whose sample 0 is at true host ``t_start_ns``."""

    cfg: MicSection
    t_start_ns: int
    seed: int

    @property
    def rate_true_hz(self) -> float:
        """The sample rate measured in host time."""
        return self.cfg.rate_hz * (1.0 + self.cfg.drift_ppm * 1e-6)

    @property
    def clock_id(self) -> str:
        return "sim:mic:samples"

    def true_time(self, n: npt.ArrayLike) -> I64:
        """True host time (ns) at which sample ``n`` was digitised."""
        n = np.asarray(n, dtype=np.int64)
        return self.t_start_ns + np.round(n * (NS / self.rate_true_hz)).astype(np.int64)

    def sound_time(self, n: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """True host time (ns, float) of the sound that sample ``n`` carries."""
        n = np.asarray(n, dtype=np.float64)
        return self.t_start_ns + n * (NS / self.rate_true_hz) - self.cfg.latency_ms * 1e6

    def device_time(self, n: npt.ArrayLike) -> I64:
        """The sample-count time of sample ``n``: the audio timeline."""
        n = np.asarray(n, dtype=np.int64)
        return np.round(n * (NS / self.cfg.rate_hz)).astype(np.int64)

    def adc_stamp(self, block: npt.ArrayLike) -> I64:
        """PortAudio-like ADC time of a block's first sample: true plus zero-mean jitter."""
        b = np.atleast_1d(np.asarray(block, dtype=np.int64))
        jitter = _hash_normal(self.seed, 21, b) * (self.cfg.jitter_ms * 1e6)
        return self.true_time(b * self.cfg.block_frames) + np.round(jitter).astype(np.int64)

    def arrival(self, block: npt.ArrayLike) -> I64:
        """A block reaches the host after its last sample, a transport delay and a positive extra."""
        b = np.atleast_1d(np.asarray(block, dtype=np.int64))
        extra = np.abs(_hash_normal(self.seed, 22, b)) * (self.cfg.jitter_ms * 1e6)
        last = self.true_time((b + 1) * self.cfg.block_frames)
        return last + np.round(self.cfg.transport_ms * 1e6 + extra).astype(np.int64)

    def overflowed(self, block: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        """Whether a block is lost to an input overflow (the next one is flagged)."""
        b = np.atleast_1d(np.asarray(block, dtype=np.int64))
        if self.cfg.overflow_rate <= 0:
            return np.zeros(b.shape, dtype=bool)
        return _hash_uniform(self.seed, 23, b) < self.cfg.overflow_rate


def _hash_uniform(seed: int, stream: int, k: I64) -> npt.NDArray[np.float64]:
    """Counter-based uniform noise in [0, 1): the value for index k never depends on which
    other indices are asked for (SplitMix64 finaliser over seed, stream and k)."""
    with np.errstate(over="ignore"):
        x = np.asarray(k, dtype=np.uint64) + np.uint64(0x9E3779B97F4A7C15) * np.uint64(stream + 1)
        x = x + np.uint64(seed & 0xFFFFFFFF) * np.uint64(0xBF58476D1CE4E5B9)
        x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        x = x ^ (x >> np.uint64(31))
    return (x >> np.uint64(11)).astype(np.float64) / float(1 << 53)


def _hash_normal(seed: int, stream: int, k: I64) -> npt.NDArray[np.float64]:
    """Counter-based standard normal noise (Box-Muller over two hashed uniforms)."""
    u1 = _hash_uniform(seed, stream * 2 + 100, k)
    u2 = _hash_uniform(seed, stream * 2 + 101, k)
    return np.sqrt(-2.0 * np.log1p(-u1)) * np.cos(2.0 * np.pi * u2)


@dataclass(frozen=True)
class CameraSession:
    """One session of the simulated camera, between its start, a reset and the take's end.

    Frame ``j`` of the session is the take's frame ``first_frame + j`` (what is rendered);
    ``clock`` times it by ``j``. A later session's clock starts at zero (the device
    rebooted) and its sequence numbers count from 0 again.
    """

    index: int
    first_frame: int
    n_rgb: int
    n_depth: int
    clock: CameraClock


def camera_sessions(
    cfg: CameraSection, t_start_ns: int, seed: int, n_frames: int, t_perf0_ns: int
) -> list[CameraSession]:
    """The camera's sessions over a take of ``n_frames`` frames on one exposure grid:
    ``camera.reset_at_s`` (performance time) ends the first, and the next begins with the
    first frame of the grid after ``reset_outage_s``, on a depth instant (a synced OAK
    starts its streams together)."""
    base = CameraClock(cfg, t_start_ns, seed)
    every = cfg.depth_every

    def n_depth(n_rgb: int) -> int:
        return -(-n_rgb // every)

    t_reset = t_perf0_ns + round(cfg.reset_at_s * NS)
    t_back = t_reset + round(cfg.reset_outage_s * NS)
    p = base.period_host_ns
    k0 = max(1, math.ceil((t_reset - t_start_ns) / p))
    k1 = math.ceil(math.ceil((t_back - t_start_ns) / p) / every) * every
    if cfg.reset_at_s == 0 or k0 >= n_frames or k1 >= n_frames:
        return [CameraSession(0, 0, n_frames, n_depth(n_frames), base)]
    later = CameraClock(
        cfg,
        int(base.true_time(k1)),
        seed + _SESSION_SEED_STEP,
        device_origin_ns=DEVICE_BOOT_NS,
    )
    return [
        CameraSession(0, 0, k0, n_depth(k0), base),
        CameraSession(1, k1, n_frames - k1, n_depth(n_frames - k1), later),
    ]


@dataclass(frozen=True)
class MicSession:
    """One session of the simulated microphone: its sample count starts at 0 at
    ``clock.t_start_ns`` (true host time)."""

    index: int
    n_blocks: int
    clock: MicClock


def mic_sessions(
    cfg: MicSection, t_start_ns: int, seed: int, n_blocks: int, t_perf0_ns: int, t_end_ns: int
) -> list[MicSession]:
    """The microphone's sessions: ``mic.unplug_at_s`` (performance time) ends the first
    after its last whole block; it is plugged back ``unplug_s`` later and its stream starts
    again from sample 0, until ``t_end_ns``."""
    base = MicClock(cfg, t_start_ns, seed)
    block_ns = cfg.block_frames * NS / base.rate_true_hz
    t_unplug = t_perf0_ns + round(cfg.unplug_at_s * NS)
    t_back = t_unplug + round(cfg.unplug_s * NS)
    b0 = int((t_unplug - t_start_ns) // block_ns)
    n1 = int((t_end_ns - t_back) // block_ns)
    if cfg.unplug_at_s == 0 or b0 >= n_blocks or b0 < 1 or n1 < 1:
        return [MicSession(0, n_blocks, base)]
    later = MicClock(cfg, t_back, seed + _SESSION_SEED_STEP)
    return [MicSession(0, b0, base), MicSession(1, n1, later)]
