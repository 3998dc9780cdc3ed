"""A real ALSA capture device for tests: the ``file`` plugin reading a FIFO fed in real time.

The device is an ALSA PCM of ``type file`` over the ``null`` plugin, whose capture data come
from ``infile``: a FIFO that a writer thread of the test process fills at real-time pace.
PortAudio and ALSA are the real ones; only the ADC is replaced. Facts this relies on
(measured with alsa-lib 1.2.8 and PortAudio 19.6):

* The null plugin always reports a full buffer, so the capture pace is the FIFO's: a read
  blocks until the writer has written.
* The file plugin does ONE ``read()`` of the infile per transfer and leaves the rest of a
  short read as zeros. So the writer writes whole periods (exactly the frames PortAudio
  asks for per callback), each at most PIPE_BUF = 4096 bytes so that it lands atomically.
* PortAudio opens every device while it enumerates (at ``import sounddevice``), which
  opens and closes the FIFO: the writer then gets ``BrokenPipeError`` and reopens, losing
  the period it had just written. Tests therefore find their data by content, not offset.
* ``ALSA_CONFIG_PATH`` must be set before PortAudio initialises, i.e. before ``import
  sounddevice``, and sounddevice initialises PortAudio once per process: each capture runs
  in a fresh interpreter (:func:`run_capture`, which runs this module as a script).
* The file plugin may be opened twice at once (two readers on one FIFO), unlike an ALSA hw
  device: a busy device cannot be made with it.
"""

from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

REPO = Path(__file__).resolve().parent.parent
SYSTEM_ALSA_CONF = Path("/usr/share/alsa/alsa.conf")
PIPE_BUF_BYTES = 4096


class FifoAlsaDevice:
    """An ALSA capture PCM named ``name`` that plays back ``samples`` (mono int16) in real time.

    After ``samples`` run out the writer sends silence at the same pace (an idle FIFO would
    let the null plugin run free). ``period_frames`` must be what PortAudio reads per
    callback: the driver's block size at the capture rate.
    """

    def __init__(
        self,
        directory: Path,
        samples: npt.NDArray[np.int16],
        *,
        rate_hz: int,
        period_frames: int,
        name: str = "avrigfifo",
    ) -> None:
        if period_frames * 2 > PIPE_BUF_BYTES:
            raise ValueError(f"a period of {period_frames} frames exceeds PIPE_BUF")
        self.directory = Path(directory)
        self.samples = np.ascontiguousarray(samples, dtype="<i2")
        self.rate_hz = rate_hz
        self.period_frames = period_frames
        self.name = name
        self.fifo = self.directory / f"{name}.fifo"
        self.conf = self.directory / f"{name}.conf"
        self.reopens = 0
        self.written_frames = 0
        self.pause_at_frame: int | None = (
            None  # after this many frames to one reader: stop writing (once) for pause_s
        )
        self.pause_s = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def env(self) -> dict[str, str]:
        """The environment a capture process needs to see this device (and only the system's)."""
        env = dict(os.environ)
        env["ALSA_CONFIG_PATH"] = f"{SYSTEM_ALSA_CONF}:{self.conf}"
        return env

    def alsa_conf(self) -> str:
        return (
            f"pcm.{self.name} {{\n"
            "    type file\n"
            '    slave.pcm "null"\n'
            '    file "/dev/null"\n'
            f'    infile "{self.fifo}"\n'
            '    format "raw"\n'
            "}\n"
        )

    def __enter__(self) -> FifoAlsaDevice:
        self.directory.mkdir(parents=True, exist_ok=True)
        if not self.fifo.exists():
            os.mkfifo(self.fifo)
        self.conf.write_text(self.alsa_conf())
        self._thread = threading.Thread(target=self._write, name=f"fifo-{self.name}", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def _open_writer(self) -> int | None:
        # O_NONBLOCK: opening a FIFO for writing fails with ENXIO while no reader has it open;
        # poll instead of blocking so that __exit__ can stop the thread.
        while not self._stop.is_set():
            try:
                fd = os.open(self.fifo, os.O_WRONLY | os.O_NONBLOCK)
            except OSError as e:
                if e.errno != errno.ENXIO:
                    raise
                time.sleep(0.002)
                continue
            os.set_blocking(fd, True)
            return fd
        return None

    def _write(self) -> None:
        period = self.period_frames
        silence = np.zeros(period, dtype="<i2").tobytes()
        pos = 0
        while not self._stop.is_set():
            fd = self._open_writer()
            if fd is None:
                return
            # Pace from this open: a new reader must not get a burst of "late" periods.
            t0 = time.monotonic()
            sent = 0
            try:
                while not self._stop.is_set():
                    if pos < len(self.samples):
                        chunk = self.samples[pos : pos + period]
                        data = chunk.tobytes()
                        if len(chunk) < period:
                            data += silence[: 2 * (period - len(chunk))]
                    else:
                        data = silence
                    if self.pause_at_frame is not None and sent >= self.pause_at_frame:
                        # the microphone goes silent (unplugged): reads block, the stream stalls
                        self.pause_at_frame = None
                        time.sleep(self.pause_s)
                        t0 += self.pause_s
                    os.write(fd, data)
                    pos += period
                    sent += period
                    self.written_frames += period
                    delay = t0 + sent / self.rate_hz - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
            except BrokenPipeError:
                self.reopens += 1
            finally:
                os.close(fd)


def run_capture(
    device: FifoAlsaDevice | None,
    *,
    seconds: float,
    out: Path,
    config: dict[str, Any] | None = None,
    env: dict[str, str] | None = None,
    timeout_s: float = 30.0,
    reconnect: bool = False,
) -> dict[str, Any]:
    """Capture ``seconds`` of audio with SoundDeviceMicrophone in a fresh interpreter.

    Returns the child's JSON summary (``{"error": ...}`` when opening failed with one of
    our errors); the blocks themselves are in ``out`` (npz).
    """
    cmd = [
        sys.executable,
        "-m",
        "tests.alsa_fifo",
        "--seconds",
        str(seconds),
        "--out",
        str(out),
        "--config",
        json.dumps(config or {}),
        *(["--reconnect"] if reconnect else []),
    ]
    child_env = env if env is not None else (device.env if device else dict(os.environ))
    proc = subprocess.run(
        cmd, cwd=REPO, env=child_env, capture_output=True, text=True, timeout=timeout_s
    )
    if proc.returncode != 0:
        raise RuntimeError(f"capture child failed ({proc.returncode}):\n{proc.stderr}")
    result: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    return result


def _child(
    seconds: float, out: Path, config: dict[str, Any], reconnect: bool = False
) -> dict[str, Any]:
    """Runs in the fresh interpreter: open the microphone, read blocks, save them; with
    ``reconnect``, reopen it when its stream stops (the events are in the summary)."""
    from capture.errors import AvrigError, DeviceDisconnected
    from capture.microphone import MicrophoneConfig, SoundDeviceMicrophone, list_input_devices

    try:
        listed = [d.name for d in list_input_devices()]
        mic = SoundDeviceMicrophone(MicrophoneConfig(**config))
        rows = []
        chunks = []
        events: list[dict[str, Any]] = []
        with mic:
            t_end = time.monotonic() + seconds
            while time.monotonic() < t_end:
                try:
                    b = mic.read(timeout_s=1.0 if reconnect else 2.0)  # as the router reads
                except DeviceDisconnected as e:
                    if not reconnect:
                        raise
                    events.append({"error": e.message, "when_ns": time.monotonic_ns()})
                    events[-1]["reason"] = mic.reconnect(10.0)
                    continue
                rows.append(
                    (
                        b.first_sample,
                        b.n_samples,
                        b.stamp.t_device_ns,
                        -1 if b.stamp.t_host_ns is None else b.stamp.t_host_ns,
                        b.stamp.t_arrival_ns,
                        time.monotonic_ns(),
                        int(b.overflow),
                    )
                )
                chunks.append(b.samples)
            info = mic.info
            counters = {
                "overflows": mic.overflows,
                "dropped_blocks": mic.dropped_blocks,
                "dropped_samples": mic.dropped_samples,
                "capture_rate_hz": mic.capture_rate_hz,
            }
    except AvrigError as e:
        return {"error": type(e).__name__, "message": e.message, "hint": e.hint}
    np.savez(
        out,
        blocks=np.array(rows, dtype=np.int64),
        samples=np.concatenate(chunks) if chunks else np.zeros(0, np.int16),
    )
    return {
        "listed": listed,
        "info": {"name": info.name, "serial": info.serial, "details": info.details},
        "clock_id": b.stamp.clock_id if rows else "",
        "events": events,
        **counters,
    }


def main() -> None:
    import argparse

    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--seconds", type=float, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--config", default="{}")
    p.add_argument("--reconnect", action="store_true")
    a = p.parse_args()
    print(json.dumps(_child(a.seconds, a.out, json.loads(a.config), a.reconnect)))


if __name__ == "__main__":
    main()
