"""Microphone driver: a USB (or any) audio input through PortAudio, via ``sounddevice``.

What avrig asks of a microphone: mono int16 at 16 kHz, in blocks of 10 ms (160 samples).
Where the device cannot open at 16 kHz, the driver captures at the device's default rate
and resamples to 16 kHz here, with a polyphase filter that keeps its state across blocks.

Real-time rule: the PortAudio callback runs on PortAudio's thread; it copies the block and
enqueues it with its timing, nothing more (no printing, no resampling, no locks, never
blocks). A full queue drops the block and counts it. Everything else runs in :meth:`read`,
on the consumer's thread.

Clocks. Each block is stamped with PortAudio's ``inputBufferAdcTime``: the time the first
sample of the block was captured, on PortAudio's clock, which for the ALSA host API is
CLOCK_MONOTONIC, i.e. the host clock (``time.monotonic_ns()``). It is about one period
early and jittery, so the audio timeline is the sample count (``first_sample``), and
``sync/`` maps it to host time with a fitted clock model; the per-block stamps are the
readings that model is fitted from, never used one by one. Where a backend reports 0 for
``inputBufferAdcTime`` (some do), the driver falls back to the callback's ``currentTime``
minus the block's duration, and says so in ``info.details["timestamps"]``.

``sounddevice`` is imported lazily, in this module only: importing ``capture`` never needs
PortAudio.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import numpy as np
import numpy.typing as npt

from capture.errors import (
    ConfigError,
    DeviceBusy,
    DeviceDisconnected,
    DeviceNotFound,
    DevicePermissionDenied,
    DeviceTimeout,
    MissingBackend,
    ModeMismatch,
)
from capture.messages import NS_PER_S, AudioBlock, AudioMode, DeviceInfo, Stamp
from capture.protocols import OpenCloseContext

log = logging.getLogger(__name__)

INSTALL_HINT = "sudo apt-get install libportaudio2 && pip install sounddevice"
FIND_HINT = "Plug the microphone in, then run `avrig devices` to see the inputs avrig can open."

# PortAudio's PaErrorCode values that mean something to the operator.
PA_UNANTICIPATED_HOST_ERROR = -9999
PA_INVALID_CHANNEL_COUNT = -9998
PA_INVALID_SAMPLE_RATE = -9997
PA_INVALID_DEVICE = -9996
PA_DEVICE_UNAVAILABLE = -9985
# errno values ALSA hands back through PortAudio's host error (negated there).
_EPERM, _ENOENT, _EACCES, _EBUSY, _ENODEV = 1, 2, 13, 16, 19


def import_sounddevice() -> ModuleType:
    """Import ``sounddevice``, translating a missing PortAudio into :class:`MissingBackend`.

    ``sounddevice`` loads the PortAudio shared library at import and raises ``OSError`` when
    it is absent. Tests replace this function to hand the driver a fake module where a real
    situation (a busy device, no permission) cannot be made on a machine without hardware.

    Raises:
        MissingBackend: ``sounddevice`` or PortAudio is not installed.
    """
    try:
        import sounddevice
    except ImportError as e:
        raise MissingBackend("sounddevice", hint=INSTALL_HINT) from e
    except OSError as e:  # "PortAudio library not found"
        raise MissingBackend("sounddevice", hint=INSTALL_HINT) from e
    return sounddevice


# --------------------------------------------------------------------------- configuration


@dataclass(frozen=True, slots=True)
class MicrophoneConfig:
    """What to open and how.

    Attributes:
        device: PortAudio device index, a substring of its name (as ``avrig devices`` lists
            it), or ``None`` for the system's default input.
        rate_hz: the rate of the blocks :meth:`SoundDeviceMicrophone.read` returns.
        block_frames: samples per block at ``rate_hz`` (160 = 10 ms at 16 kHz).
        queue_blocks: how many blocks may wait between the callback and ``read`` before the
            callback drops (2 s at the defaults).
        latency_s: PortAudio's suggested input latency: seconds, or ``"low"``/``"high"``.
        capture_rate_hz: the rate to open the device at; ``None`` means ``rate_hz`` where the
            device accepts it and the device's default rate otherwise (then resampled).
        stall_timeout_s: no block for this long while the stream says it runs is a stall
            (a USB microphone that dropped off the bus often leaves its stream "active" and
            silent): ``read`` then raises DeviceDisconnected, and :meth:`reconnect
            <SoundDeviceMicrophone.reconnect>` reopens it.
    """

    device: int | str | None = None
    rate_hz: int = 16_000
    block_frames: int = 160
    queue_blocks: int = 200
    latency_s: float | str = "low"
    capture_rate_hz: int | None = None
    stall_timeout_s: float = 1.0

    def __post_init__(self) -> None:
        if not 0 < self.stall_timeout_s <= 60:
            raise ConfigError(
                f"stall_timeout_s must be in (0, 60] s, got {self.stall_timeout_s}",
                hint="use 1 s: a 10 ms block stream silent for a second has stopped",
            )
        if self.rate_hz <= 0 or self.block_frames <= 0 or self.queue_blocks <= 0:
            raise ConfigError(
                "rate_hz, block_frames and queue_blocks must be positive",
                hint=f"got {self.rate_hz}, {self.block_frames}, {self.queue_blocks}",
            )
        if isinstance(self.latency_s, str):
            if self.latency_s not in ("low", "high"):
                raise ConfigError(
                    f"latency_s must be seconds, 'low' or 'high', got {self.latency_s!r}",
                    hint="use latency_s='low' unless the input overflows",
                )
        elif not 0 < self.latency_s <= 1.0:
            raise ConfigError(
                f"latency_s must be in (0, 1] s, got {self.latency_s}",
                hint="use latency_s='low' unless the input overflows",
            )
        if self.capture_rate_hz is not None and self.capture_rate_hz <= 0:
            raise ConfigError(
                f"capture_rate_hz must be positive, got {self.capture_rate_hz}",
                hint="leave capture_rate_hz=None to let the driver choose",
            )

    @property
    def mode(self) -> AudioMode:
        return AudioMode(rate_hz=self.rate_hz, block_frames=self.block_frames)


# --------------------------------------------------------------------------- resampling


class StreamingResampler:
    """Rational-ratio polyphase resampler that keeps its state across blocks.

    It computes, block by block, the same output as ``scipy.signal.resample_poly(x, up,
    down)`` over the whole signal (same Kaiser-windowed FIR, same zero-phase alignment):
    output sample ``m`` is the signal at input position ``m * down / up``, so no clicks at
    block edges and no shift of the timeline. The price is a look-ahead of half the filter
    (30 input samples, 0.6 ms, at 48 kHz -> 16 kHz): an output sample is returned once the
    input it depends on has arrived.
    """

    def __init__(self, in_rate_hz: int, out_rate_hz: int, *, start_input: int = 0) -> None:
        from scipy.signal import firwin  # lazily: scipy only where resampling is needed

        g = math.gcd(in_rate_hz, out_rate_hz)
        self.up = out_rate_hz // g
        self.down = in_rate_hz // g
        max_rate = max(self.up, self.down)
        half_len = 10 * max_rate  # resample_poly's default filter length
        h = firwin(2 * half_len + 1, 1.0 / max_rate, window=("kaiser", 5.0)) * self.up
        self._delay = half_len  # group delay, in up-sampled samples
        taps_per_phase = -(-h.size // self.up)
        padded = np.zeros(taps_per_phase * self.up)
        padded[: h.size] = h
        # _phases[p, t] = h[p + t * up]: the taps that meet input sample n - t for phase p.
        self._phases = padded.reshape(taps_per_phase, self.up).T.copy()
        self._taps = taps_per_phase
        self.reset(start_input)

    def reset(self, start_input: int) -> None:
        """Start afresh at input sample ``start_input`` (after a gap), as if zeros came before.

        The next output index is the first whose input position is at or after
        ``start_input``.
        """
        # Input history, kept from absolute input index self._buf_start; zeros before start.
        self._buf = np.zeros(self._taps, dtype=np.float64)
        self._buf_start = start_input - self._taps
        self.next_output = -(-start_input * self.up // self.down)
        self._end = start_input  # one past the last input sample received

    @property
    def lookahead_outputs(self) -> int:
        """At most this many output samples wait for input not yet pushed."""
        return -(-self._delay // self.down) + 1

    def output_position(self, m: int) -> float:
        """Input sample position (fractional) of output sample ``m``."""
        return m * self.down / self.up

    def push(self, x: npt.NDArray[Any]) -> tuple[int, npt.NDArray[np.float64]]:
        """Feed the next input samples; return ``(first output index, output samples)``."""
        self._buf = np.concatenate([self._buf, np.asarray(x, dtype=np.float64)])
        self._end += len(x)
        first = self.next_output
        # Output m needs input up to n_m = (m * down + delay) // up, available while
        # n_m < end, i.e. m * down + delay < end * up.
        last = (self._end * self.up - self._delay - 1) // self.down
        if last < first:
            return first, np.zeros(0)
        m = np.arange(first, last + 1, dtype=np.int64)
        j = m * self.down + self._delay
        n = j // self.up - self._buf_start
        phase = j % self.up
        idx = n[:, None] - np.arange(self._taps)[None, :]
        y = np.einsum("mt,mt->m", self._phases[phase], self._buf[idx])
        self.next_output = last + 1
        # Keep only the history the next output can still reach.
        keep_from = (self.next_output * self.down + self._delay) // self.up - self._taps + 1
        drop = max(0, keep_from - self._buf_start)
        if drop:
            self._buf = self._buf[drop:]
            self._buf_start += drop
        return first, y


def to_int16(y: npt.NDArray[np.float64]) -> npt.NDArray[np.int16]:
    """Round and clip to int16 (a resampled full-scale signal can overshoot by a little)."""
    return np.clip(np.rint(y), -32768, 32767).astype(np.int16)


# --------------------------------------------------------------------------- errors


def _pa_code(e: BaseException) -> int | None:
    args: tuple[Any, ...] = e.args
    return args[1] if len(args) > 1 and isinstance(args[1], int) else None


def _pa_host_errno(e: BaseException) -> int | None:
    args: tuple[Any, ...] = e.args
    if len(args) > 2 and isinstance(args[2], tuple) and len(args[2]) == 3:
        code = args[2][1]
        return abs(code) if isinstance(code, int) else None
    return None


def translate_error(e: BaseException, device: str, rate_hz: int | None = None) -> Exception:
    """Our error type for a ``sounddevice``/PortAudio exception on ``device``.

    PortAudio reports a busy ALSA device as ``paDeviceUnavailable`` (-9985) or as a host
    error with EBUSY; a missing one as ``paInvalidDevice`` (-9996), "Error querying device"
    or sounddevice's ``ValueError`` ("No input device matching"); no permission as a host
    error with EACCES/EPERM (then the device usually is not listed at all).
    """
    text = str(e.args[0]) if e.args else str(e)
    code = _pa_code(e)
    host_errno = _pa_host_errno(e)
    lower = text.lower()
    if isinstance(e, ValueError) or code == PA_INVALID_DEVICE or "querying device" in lower:
        return DeviceNotFound(f"No audio input {device} ({text}).", hint=FIND_HINT)
    if code == PA_DEVICE_UNAVAILABLE or host_errno == _EBUSY or "busy" in lower:
        return DeviceBusy(
            f"Audio input {device} is busy ({text}).",
            hint="Close the other program using it (`fuser -v /dev/snd/*` shows which), "
            "or pick another input with `avrig devices`.",
        )
    if host_errno in (_EACCES, _EPERM) or "permission" in lower:
        return DevicePermissionDenied(
            f"No permission to open audio input {device} ({text}).",
            hint="Add yourself to the audio group (`sudo usermod -aG audio $USER`), then log "
            "out and in again.",
        )
    if host_errno in (_ENODEV, _ENOENT):
        return DeviceDisconnected(
            f"Audio input {device} went away ({text}).",
            hint="Check the USB cable, then run `avrig devices`.",
        )
    if code == PA_INVALID_SAMPLE_RATE:
        return ModeMismatch(
            f"Audio input {device} does not support {rate_hz} Hz ({text}).",
            hint="Leave capture_rate_hz unset so avrig resamples from the device's own rate.",
        )
    if code == PA_INVALID_CHANNEL_COUNT:
        return ModeMismatch(
            f"Audio input {device} cannot record one channel ({text}).",
            hint="Pick a capture device (not an output) with `avrig devices`.",
        )
    return DeviceNotFound(f"Could not open audio input {device} ({text}).", hint=FIND_HINT)


# --------------------------------------------------------------------------- listing


def _hostapi_name(sd: ModuleType, device: dict[str, Any]) -> str:
    try:
        return str(sd.query_hostapis(device["hostapi"])["name"])
    except Exception:  # an unknown host API index must not break a listing
        return "unknown"


def list_input_devices() -> list[DeviceInfo]:
    """The audio inputs PortAudio sees, as ``DeviceInfo(backend="sounddevice", ...)``.

    ``serial`` is the PortAudio device index (the only stable handle PortAudio offers
    within a session); ``details`` holds the host API, channel count and default rate.

    Raises:
        MissingBackend: PortAudio is not installed.
    """
    sd = import_sounddevice()
    found = []
    for d in sd.query_devices():
        if d["max_input_channels"] < 1:
            continue
        found.append(
            DeviceInfo(
                backend="sounddevice",
                name=str(d["name"]),
                serial=str(d["index"]),
                details={
                    "hostapi": _hostapi_name(sd, d),
                    "channels": str(d["max_input_channels"]),
                    "default_rate_hz": str(int(d["default_samplerate"])),
                },
            )
        )
    return found


# --------------------------------------------------------------------------- the driver


# What the callback enqueues: block (frames x 1 int16), inputBufferAdcTime, currentTime,
# host arrival ns, index of the block's first sample at the capture rate, overflow flag.
_Item = tuple[npt.NDArray[np.int16], float, float, int, int, bool]


class SoundDeviceMicrophone(OpenCloseContext):
    """A mono audio input through PortAudio (``sounddevice``), delivering 16 kHz int16 blocks.

    ``with SoundDeviceMicrophone(cfg) as mic: block = mic.read(1.0)``. The granted sample
    rate is read back from the stream after opening; a mismatch raises ``ModeMismatch``.

    Counters: ``overflows`` (PortAudio reported input overflow: samples lost before the
    callback), ``dropped_blocks``/``dropped_samples`` (the queue to ``read`` was full). The
    block after a drop skips ahead in ``first_sample`` by exactly the samples lost; after an
    overflow the loss is unknown, so the timeline cannot skip, only the flag is set.

    When the stream errors or stalls (the microphone was unplugged), ``read`` raises
    DeviceDisconnected; :meth:`reconnect` then finds the same microphone by name (its
    PortAudio index may have changed) and reopens it; its ``first_sample`` starts again at 0.

    Raises (from ``open``): MissingBackend, DeviceNotFound, DeviceBusy,
    DevicePermissionDenied, ModeMismatch. From ``read``: DeviceTimeout, DeviceDisconnected.
    """

    def __init__(
        self,
        config: MicrophoneConfig | None = None,
        *,
        _import: Callable[[], ModuleType] | None = None,
    ) -> None:
        self.config = config or MicrophoneConfig()
        self._import = _import or import_sounddevice
        self._stream: Any = None
        self._queue: queue.Queue[_Item] = queue.Queue(maxsize=self.config.queue_blocks)
        self._finished = threading.Event()
        self._next_index = 0  # at the capture rate; written by the callback only
        self._overflows = 0
        self._dropped_blocks = 0
        self._dropped_samples = 0
        self._capture_rate_hz = self.config.rate_hz
        self._capture_block = self.config.block_frames
        self._resampler: StreamingResampler | None = None
        self._expected_input = 0  # next capture-rate index read() expects (gap detection)
        self._info = DeviceInfo(backend="sounddevice", name="")
        self._clock_id = ""
        self._on_alsa = False
        self._timestamp_fallback_logged = False
        self._last_block_s = 0.0  # monotonic s of the last block read (stall detection)
        self._name: str | None = None  # of the device opened, to find it again
        self._seen_gone = False  # reconnect: it was missing from the device list

    # ----------------------------------------------------------------- lifetime

    def open(self) -> None:
        """Open and start the stream; read back the granted rate.

        Raises:
            MissingBackend, DeviceNotFound, DeviceBusy, DevicePermissionDenied, ModeMismatch.
        """
        if self._stream is not None:
            return
        sd = self._import()
        cfg = self.config
        wanted = "the default input" if cfg.device is None else f"{cfg.device!r}"
        try:
            dev = sd.query_devices(cfg.device, kind="input")
        except (ValueError, sd.PortAudioError) as e:
            raise translate_error(e, wanted) from e
        self._start(sd, dev)

    def reconnect(self, timeout_s: float) -> str:
        """Reopen the microphone after its stream stopped: the same device, found by name
        (PortAudio may number it differently once it is plugged back in).

        Returns:
            ``"unplugged"`` when it was missing from the device list before it came back,
            else ``"reopened"`` (a stream error; the device stayed).

        Raises:
            DeviceNotFound: no input of that name within ``timeout_s``.
            DeviceBusy, DevicePermissionDenied, ModeMismatch: as ``open``.
            RuntimeError: it was never opened.
        """
        name = self._name
        if name is None:
            raise RuntimeError("SoundDeviceMicrophone.reconnect: the microphone was never opened")
        self.close()
        sd = self._import()
        deadline = time.monotonic() + timeout_s
        while True:
            dev = self._find_input(sd, name)
            if dev is not None:
                break
            self._seen_gone = True
            if time.monotonic() >= deadline:
                raise DeviceNotFound(
                    f"Audio input {name!r} is not connected.",
                    hint="Plug the microphone back in; recording goes on without audio meanwhile.",
                )
            time.sleep(min(0.2, max(0.0, deadline - time.monotonic())))
        self._queue = queue.Queue(maxsize=self.config.queue_blocks)
        self._finished = threading.Event()
        self._next_index = self._expected_input = 0
        self._start(sd, dev)
        reason = "unplugged" if self._seen_gone else "reopened"
        self._seen_gone = False
        return reason

    @staticmethod
    def _find_input(sd: ModuleType, name: str) -> dict[str, Any] | None:
        """The input device called ``name`` after PortAudio lists the devices again (it
        lists them once per initialisation, so a replugged device needs a fresh one)."""
        terminate, initialize = getattr(sd, "_terminate", None), getattr(sd, "_initialize", None)
        if terminate is not None and initialize is not None:
            try:
                terminate()
                initialize()
            except sd.PortAudioError as e:
                log.debug("re-initialising PortAudio: %s", e)
                return None
        try:
            devices = list(sd.query_devices())
        except sd.PortAudioError:
            return None
        for d in devices:
            if str(d["name"]) == name and int(d.get("max_input_channels", 1)) > 0:
                return dict(d)
        return None

    def _start(self, sd: ModuleType, dev: Any) -> None:
        """Open and start a stream on ``dev`` (a ``query_devices`` entry)."""
        cfg = self.config
        name = str(dev["name"])
        index = int(dev["index"])
        hostapi = _hostapi_name(sd, dev)
        self._on_alsa = hostapi == "ALSA"
        rate = self._choose_capture_rate(sd, index, name, int(dev["default_samplerate"]))
        self._capture_rate_hz = rate
        self._capture_block = max(1, round(cfg.block_frames * rate / cfg.rate_hz))
        # Before the stream starts: building the filter imports scipy, which can take longer
        # than the queue holds on a loaded machine.
        self._resampler = StreamingResampler(rate, cfg.rate_hz) if rate != cfg.rate_hz else None
        try:
            stream = sd.InputStream(
                device=index,
                samplerate=rate,
                blocksize=self._capture_block,
                channels=1,
                dtype="int16",
                latency=cfg.latency_s,
                callback=self._callback,
                finished_callback=self._finished.set,
            )
        except sd.PortAudioError as e:
            raise translate_error(e, repr(name), rate) from e
        try:
            granted = float(stream.samplerate)
            if granted != rate:
                raise ModeMismatch(
                    f"Audio input {name!r} granted {granted:g} Hz, asked for {rate} Hz.",
                    hint="Set capture_rate_hz to the rate the device offers "
                    "(`avrig devices` lists it).",
                )
            stream.start()
        except sd.PortAudioError as e:
            stream.close()
            raise translate_error(e, repr(name), rate) from e
        except BaseException:
            stream.close()
            raise
        self._stream = stream
        self._name = name
        self._last_block_s = time.monotonic()
        slug = "alsa" if self._on_alsa else hostapi.lower().replace(" ", "-")
        self._clock_id = f"{slug}:{name}:adc"
        self._info = DeviceInfo(
            backend="sounddevice",
            name=name,
            serial=str(index),
            details={
                "hostapi": hostapi,
                "capture_rate_hz": str(rate),
                "rate_hz": str(cfg.rate_hz),
                "block_frames": str(cfg.block_frames),
                "latency_s": f"{float(stream.latency):.4f}",
                "resampled": "yes" if self._resampler else "no",
                "timestamps": "inputBufferAdcTime",
            },
        )
        log.info(
            "microphone %r (%s): %d Hz%s, %d-sample blocks, latency %.1f ms",
            name,
            hostapi,
            rate,
            f" resampled to {cfg.rate_hz} Hz" if self._resampler else "",
            cfg.block_frames,
            float(stream.latency) * 1e3,
        )

    def _choose_capture_rate(self, sd: ModuleType, index: int, name: str, default: int) -> int:
        cfg = self.config
        if cfg.capture_rate_hz is not None:
            candidates = [cfg.capture_rate_hz]
        else:
            candidates = [cfg.rate_hz] + ([default] if default != cfg.rate_hz else [])
        last: Exception | None = None
        for rate in candidates:
            try:
                sd.check_input_settings(device=index, samplerate=rate, channels=1, dtype="int16")
                return rate
            except sd.PortAudioError as e:
                if _pa_code(e) != PA_INVALID_SAMPLE_RATE:
                    raise translate_error(e, repr(name), rate) from e
                last = e
                log.debug("audio input %r refuses %d Hz", name, rate)
        raise ModeMismatch(
            f"Audio input {name!r} supports neither {' nor '.join(map(str, candidates))} Hz.",
            hint="Set capture_rate_hz to a rate it offers (`arecord --dump-hw-params -D ...`).",
        ) from last

    def close(self) -> None:
        """Stop and close the stream (idempotent)."""
        stream, self._stream = self._stream, None
        if stream is not None:
            try:
                stream.abort()
            finally:
                stream.close()

    # ----------------------------------------------------------------- the real-time part

    def _callback(self, indata: Any, frames: int, time_info: Any, status: Any) -> None:
        # PortAudio's thread: copy and enqueue, nothing else. Never blocks.
        first = self._next_index
        self._next_index = first + frames
        try:
            self._queue.put_nowait(
                (
                    indata.copy(),
                    time_info.inputBufferAdcTime,
                    time_info.currentTime,
                    time.monotonic_ns(),
                    first,
                    bool(status.input_overflow),
                )
            )
        except queue.Full:
            self._dropped_blocks += 1
            self._dropped_samples += frames

    # ----------------------------------------------------------------- reading

    @property
    def mode(self) -> AudioMode:
        return self.config.mode

    @property
    def info(self) -> DeviceInfo:
        return self._info

    @property
    def capture_rate_hz(self) -> int:
        """The rate the device was opened at (``rate_hz`` unless resampling)."""
        return self._capture_rate_hz

    @property
    def overflows(self) -> int:
        return self._overflows

    @property
    def dropped_blocks(self) -> int:
        return self._dropped_blocks

    @property
    def dropped_samples(self) -> int:
        """Samples lost because ``read`` fell behind (at the capture rate)."""
        return self._dropped_samples

    def read(self, timeout_s: float) -> AudioBlock:
        """The next block at ``rate_hz``, stamped at its first sample.

        Raises:
            DeviceTimeout: no block within ``timeout_s``.
            DeviceDisconnected: the stream stopped (device unplugged or failed).
        """
        if self._stream is None:
            raise DeviceDisconnected(
                "The microphone is not open.", hint="Use it inside `with SoundDeviceMicrophone()`."
            )
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            try:
                item = self._queue.get(timeout=max(0.0, remaining))
            except queue.Empty:
                if self._finished.is_set() or not self._stream.active:
                    raise DeviceDisconnected(
                        f"Audio input {self._info.name!r} stopped delivering.",
                        hint="Check the USB cable, then run `avrig devices`.",
                    ) from None
                silent_s = time.monotonic() - self._last_block_s
                if silent_s >= self.config.stall_timeout_s:
                    raise DeviceDisconnected(
                        f"Audio input {self._info.name!r} stalled (nothing for {silent_s:.1f} s).",
                        hint="Check the USB cable, then run `avrig devices`.",
                    ) from None
                raise DeviceTimeout(
                    f"No audio from {self._info.name!r} within {timeout_s:g} s.",
                    hint="Check that the input is not muted or held by another program.",
                ) from None
            block = self._convert(item)
            if block is not None:
                self._last_block_s = time.monotonic()
                return block

    def _stamp_ns(self, adc_s: float, current_s: float, arrival_ns: int, frames: int) -> int:
        """Host ns of the block's first sample (see the module docstring for the fallback)."""
        if adc_s > 0.0:
            return round(adc_s * NS_PER_S)
        if not self._timestamp_fallback_logged:
            self._timestamp_fallback_logged = True
            self._info.details["timestamps"] = "currentTime - block duration"
            log.warning("PortAudio reports no ADC time: stamping currentTime - block duration")
        duration_ns = frames * NS_PER_S // self._capture_rate_hz
        if current_s > 0.0:
            return round(current_s * NS_PER_S) - duration_ns
        self._info.details["timestamps"] = "arrival - block duration"
        return arrival_ns - duration_ns

    def _convert(self, item: _Item) -> AudioBlock | None:
        data, adc_s, current_s, arrival_ns, first, overflow = item
        samples = data.reshape(-1)
        t_ns = self._stamp_ns(adc_s, current_s, arrival_ns, samples.shape[0])
        gap = first != self._expected_input
        self._expected_input = first + samples.shape[0]
        if overflow:
            self._overflows += 1
        flagged = overflow or gap
        rs = self._resampler
        if rs is None:
            out, out_first, t_out_ns = samples, first, t_ns
        else:
            if gap:
                rs.reset(first)
            m0, y = rs.push(samples)
            if y.size == 0:
                return None
            out, out_first = to_int16(y), m0
            # The first output sample sits at a fractional input position, usually a little
            # before this block (the filter's look-ahead): extrapolate on the capture clock.
            offset = rs.output_position(m0) - first
            t_out_ns = t_ns + round(offset * NS_PER_S / self._capture_rate_hz)
        t_host = t_out_ns if self._on_alsa else None
        return AudioBlock(
            stamp=Stamp(
                t_device_ns=t_out_ns,
                seq=out_first,
                clock_id=self._clock_id,
                t_arrival_ns=arrival_ns,
                t_host_ns=t_host,
            ),
            samples=out,
            rate_hz=self.config.rate_hz,
            first_sample=out_first,
            overflow=flagged,
        )
