"""Log-mel audio features for the network: offline, streaming, windows and normalisation.

The paper's audio input is 40 log-mel bands from 25 ms windows every 10 ms at 16 kHz. Here:

* Frame ``k`` covers samples ``[k * HOP, k * HOP + WIN)`` of the take's audio timeline (sample
  0 is the first sample of the take); its centre is sample ``k * HOP + WIN / 2``. No padding,
  so the offline and the streaming computation see the same samples and give the same frames.
* Power spectrum of a Hann-windowed (periodic) frame, zero-padded to a 512-point FFT.
* Mel filterbank: HTK mel scale (``mel = 2595 log10(1 + f / 700)``), 40 triangles spanning
  0 Hz to 8 kHz (Nyquist), unit peak (not area-normalised, like HTK and Kaldi). Built here, not
  by a library (torchaudio does not import on this platform).
* ``log(max(mel_energy, LOG_FLOOR))`` in natural log; samples are scaled to [-1, 1) first, so
  an int16 full-scale sine gives energies of order ``WIN**2 / 8``.

A video frame at host time ``t`` is paired with the audio frame whose centre is nearest the
sample index of ``t`` (the caller maps ``t`` to a sample index through the take's clock model):
the non-causal window holds 10 frames before it, itself and 10 after (21 frames, 105 ms of
look-ahead), the causal one 10 before and itself (11 frames).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

from capture.messages import exact_div

SAMPLE_RATE_HZ = 16_000
WIN_SAMPLES = exact_div(SAMPLE_RATE_HZ * 25, 1000)  # 25 ms -> 400 samples
HOP_SAMPLES = exact_div(SAMPLE_RATE_HZ * 10, 1000)  # 10 ms -> 160 samples
N_FFT = 512
N_MELS = 40
F_MIN_HZ = 0.0
F_MAX_HZ = SAMPLE_RATE_HZ / 2
LOG_FLOOR = 1e-6

PAST_FRAMES = 10
FUTURE_FRAMES = 10
Context = Literal["causal", "noncausal"]
CONTEXT_FRAMES: dict[str, int] = {
    "noncausal": PAST_FRAMES + 1 + FUTURE_FRAMES,  # 21
    "causal": PAST_FRAMES + 1,  # 11
}


def context_frames(context: str) -> int:
    """Number of log-mel frames in a window for ``context`` ("causal" or "noncausal").

    Raises:
        ValueError: for an unknown context name.
    """
    try:
        return CONTEXT_FRAMES[context]
    except KeyError:
        raise ValueError(f"context must be 'causal' or 'noncausal', got {context!r}") from None


def hz_to_mel(f_hz: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """HTK mel scale."""
    return 2595.0 * np.log10(1.0 + np.asarray(f_hz, dtype=np.float64) / 700.0)


def mel_to_hz(mel: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Inverse of :func:`hz_to_mel`."""
    return 700.0 * (10.0 ** (np.asarray(mel, dtype=np.float64) / 2595.0) - 1.0)


def mel_filterbank(
    n_mels: int = N_MELS,
    n_fft: int = N_FFT,
    rate_hz: int = SAMPLE_RATE_HZ,
    f_min_hz: float = F_MIN_HZ,
    f_max_hz: float = F_MAX_HZ,
) -> npt.NDArray[np.float64]:
    """Triangular HTK-mel filters, ``(n_mels, n_fft // 2 + 1)``, each with peak 1.

    Band ``m`` rises linearly (in Hz) from mel point ``m`` to ``m + 1`` and falls to ``m + 2``,
    with ``n_mels + 2`` points equally spaced in mel between ``f_min_hz`` and ``f_max_hz``.
    """
    edges_hz = mel_to_hz(np.linspace(hz_to_mel(f_min_hz), hz_to_mel(f_max_hz), n_mels + 2))
    bins_hz = np.arange(n_fft // 2 + 1) * rate_hz / n_fft
    lo, mid, hi = edges_hz[:-2, None], edges_hz[1:-1, None], edges_hz[2:, None]
    rising = (bins_hz[None, :] - lo) / (mid - lo)
    falling = (hi - bins_hz[None, :]) / (hi - mid)
    return np.maximum(0.0, np.minimum(rising, falling))


class _LogMelKernel:
    """The per-frame maths, shared by the offline and streaming paths so they agree bit for bit."""

    def __init__(self) -> None:
        n = np.arange(WIN_SAMPLES)
        self.window = (0.5 - 0.5 * np.cos(2.0 * np.pi * n / WIN_SAMPLES)).astype(np.float64)
        self.fbank_t = mel_filterbank().T.copy()  # (257, 40)

    def __call__(self, frames: npt.NDArray[np.float64]) -> npt.NDArray[np.float32]:
        """``(n, WIN_SAMPLES)`` float64 samples in [-1, 1) -> ``(n, N_MELS)`` float32 log-mel."""
        out = np.empty((frames.shape[0], N_MELS), dtype=np.float32)
        # One frame at a time: pocketfft's result for a row must not depend on how many rows
        # share the call, or the streaming path (few frames per block) would drift from this one.
        for i in range(frames.shape[0]):
            spec = np.fft.rfft(frames[i] * self.window, n=N_FFT)
            power = spec.real**2 + spec.imag**2
            out[i] = np.log(np.maximum(power @ self.fbank_t, LOG_FLOOR))
        return out


_KERNEL: _LogMelKernel | None = None


def _kernel() -> _LogMelKernel:
    global _KERNEL
    if _KERNEL is None:
        _KERNEL = _LogMelKernel()
    return _KERNEL


def to_float_samples(samples: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """int16 samples -> float64 in [-1, 1); float input is taken as already in that range.

    Raises:
        ValueError: for input that is not one-dimensional (mono).
    """
    a = np.asarray(samples)
    if a.ndim != 1:
        raise ValueError(f"expected mono samples (1-D), got shape {a.shape}")
    if a.dtype == np.int16:
        return a.astype(np.float64) / 32768.0
    return a.astype(np.float64)


def n_frames_for(n_samples: int) -> int:
    """How many whole frames ``n_samples`` samples hold (no padding)."""
    if n_samples < WIN_SAMPLES:
        return 0
    return 1 + (n_samples - WIN_SAMPLES) // HOP_SAMPLES


def log_mel(samples: npt.ArrayLike) -> npt.NDArray[np.float32]:
    """Offline log-mel of a whole take, ``(n_frames, 40)`` float32; frame k as in the module doc.

    Raises:
        ValueError: for input that is not mono.
    """
    x = to_float_samples(samples)
    n = n_frames_for(x.size)
    if n == 0:
        return np.zeros((0, N_MELS), dtype=np.float32)
    frames = np.lib.stride_tricks.sliding_window_view(x, WIN_SAMPLES)[::HOP_SAMPLES][:n]
    return _kernel()(frames)


def frame_centre_sample(k: int) -> float:
    """Sample index (on the take's audio timeline) of the centre of log-mel frame ``k``."""
    return k * HOP_SAMPLES + WIN_SAMPLES / 2


def frame_at_sample(sample_index: float) -> int:
    """The log-mel frame whose centre is nearest ``sample_index`` (ties go to the later one)."""
    return int(np.floor((sample_index - WIN_SAMPLES / 2) / HOP_SAMPLES + 0.5))


def window_bounds(sample_index: float, context: str) -> tuple[int, int]:
    """``[first, stop)`` frame indices of the window for a video frame at ``sample_index``.

    Raises:
        ValueError: for an unknown context.
    """
    current = frame_at_sample(sample_index)
    future = FUTURE_FRAMES if context_frames(context) == CONTEXT_FRAMES["noncausal"] else 0
    return current - PAST_FRAMES, current + future + 1


def extract_window(
    logmel: npt.NDArray[np.floating], sample_index: float, context: str = "noncausal"
) -> npt.NDArray[np.floating]:
    """The ``(21 | 11, 40)`` window of ``logmel`` (a take's frames) for a video frame.

    ``sample_index`` is the video frame's time on the audio timeline, which the caller gets
    from the take's fitted clock model (never from ``index / fps``).

    Raises:
        ValueError: if the window reaches outside the take's frames (the caller drops such
            video frames, typically the first and last 0.1 s of a take), or for a bad context.
    """
    first, stop = window_bounds(sample_index, context)
    if first < 0 or stop > logmel.shape[0]:
        raise ValueError(
            f"audio window [{first}, {stop}) for sample {sample_index} is outside the "
            f"take's {logmel.shape[0]} log-mel frames"
        )
    return logmel[first:stop]


class StreamingLogMel:
    """Log-mel for live audio: feed blocks of any size, get each frame once it is complete.

    Frames are numbered from the first sample pushed (sample 0 of the stream), exactly as
    :func:`log_mel` numbers them for the same samples, and the values are identical. Keeps at
    most ``WIN_SAMPLES - 1`` samples between calls, and the last ``keep_frames`` frames for
    :meth:`window` (live use: a video frame's window once its future frames are in).

    Raises:
        ValueError: for ``keep_frames`` smaller than a non-causal window.
    """

    def __init__(self, keep_frames: int = 64) -> None:
        if keep_frames < CONTEXT_FRAMES["noncausal"]:
            raise ValueError(f"keep_frames must be >= {CONTEXT_FRAMES['noncausal']}")
        self._buf = np.zeros(0, dtype=np.float64)
        self._buf_start = 0  # stream sample index of _buf[0]
        self.frames_emitted = 0
        self._keep = keep_frames
        self._recent = np.zeros((0, N_MELS), dtype=np.float32)  # frames [emitted - len, emitted)

    @property
    def next_frame_index(self) -> int:
        """Index of the next frame :meth:`push` will return."""
        return self.frames_emitted

    def push(self, samples: npt.ArrayLike) -> npt.NDArray[np.float32]:
        """Append a block (int16 or float in [-1, 1)); returns the new frames, ``(k, 40)``.

        Raises:
            ValueError: for a block that is not mono.
        """
        self._buf = np.concatenate([self._buf, to_float_samples(samples)])
        n = n_frames_for(self._buf.size)
        if n == 0:
            return np.zeros((0, N_MELS), dtype=np.float32)
        frames = np.lib.stride_tricks.sliding_window_view(self._buf, WIN_SAMPLES)[::HOP_SAMPLES][:n]
        out = _kernel()(frames)
        consumed = n * HOP_SAMPLES
        self._buf = self._buf[consumed:].copy()
        self._buf_start += consumed
        self.frames_emitted += n
        self._recent = np.concatenate([self._recent, out])[-self._keep :]
        return out

    def window(
        self, sample_index: float, context: str = "noncausal"
    ) -> npt.NDArray[np.float32] | None:
        """The window :func:`extract_window` would give for ``sample_index``, from the stream.

        Returns None while the window's last frame has not been computed yet (the non-causal
        window waits for 10 future frames: 100 ms plus the 25 ms window).

        Raises:
            ValueError: if the window starts before the stream or has left ``keep_frames``.
        """
        first, stop = window_bounds(sample_index, context)
        if stop > self.frames_emitted:
            return None
        oldest = self.frames_emitted - self._recent.shape[0]
        if first < oldest:
            raise ValueError(
                f"audio window [{first}, {stop}) is before the stream or older than the "
                f"{self._keep} frames kept (oldest kept: {oldest})"
            )
        return self._recent[first - oldest : stop - oldest].copy()


@dataclass(frozen=True)
class NormStats:
    """Per-band mean and standard deviation of log-mel frames, from the training data.

    Stored with the model (checkpoint sidecar, ONNX metadata): the network sees
    ``(logmel - mean) / std``, so a dropped audio input (zeros) is the training-set mean.
    """

    mean: tuple[float, ...]
    std: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.mean) != N_MELS or len(self.std) != N_MELS:
            raise ValueError(f"NormStats needs {N_MELS} means and stds")
        if min(self.std) <= 0:
            raise ValueError("NormStats std must be > 0 in every band")

    @classmethod
    def identity(cls) -> NormStats:
        return cls(mean=(0.0,) * N_MELS, std=(1.0,) * N_MELS)

    @classmethod
    def from_frames(cls, frames: npt.NDArray[np.floating], min_std: float = 1e-3) -> NormStats:
        """Statistics of ``(..., 40)`` log-mel frames (float64 accumulation).

        Raises:
            ValueError: for an empty array or one whose last axis is not 40 bands.
        """
        x = np.asarray(frames, dtype=np.float64).reshape(-1, np.shape(frames)[-1])
        if x.shape[1] != N_MELS or x.shape[0] == 0:
            raise ValueError(f"need (n, {N_MELS}) frames with n > 0, got {np.shape(frames)}")
        mean = x.mean(axis=0)
        std = np.maximum(x.std(axis=0), min_std)
        return cls(mean=tuple(float(v) for v in mean), std=tuple(float(v) for v in std))

    def apply(self, logmel: npt.NDArray[np.floating]) -> npt.NDArray[np.float32]:
        """Normalise ``(..., 40)`` frames to float32."""
        mean = np.asarray(self.mean, dtype=np.float32)
        std = np.asarray(self.std, dtype=np.float32)
        return ((np.asarray(logmel, dtype=np.float32) - mean) / std).astype(np.float32)

    def to_json(self) -> str:
        return json.dumps({"mean": list(self.mean), "std": list(self.std)})

    @classmethod
    def from_json(cls, text: str) -> NormStats:
        d = json.loads(text)
        return cls(mean=tuple(d["mean"]), std=tuple(d["std"]))
