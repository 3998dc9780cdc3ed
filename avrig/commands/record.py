"""Record a take: RGB, depth and audio on one host timeline, into DIR/SUBJECT/TAKE.mcap.

A status line shows frames per second per stream, drops, the audio level, each clock's
drift and the disk rate. Ctrl-C ends the take cleanly (exit code 130); a full disk or an
unplugged device ends it with a message and keeps what was written (exit code 2). From the
simulator the ground truth goes beside the take as TAKE.truth.npz. See docs/recording.md.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

from avrig.pipelines import add_device_arguments


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--backend", choices=("webcam", "oak", "sim"), required=True, help="what to record from"
    )
    parser.add_argument("--subject", required=True, help="subject name (a folder under --out)")
    parser.add_argument("--take", required=True, help="take name (the file name)")
    parser.add_argument(
        "--seconds", type=float, default=None, help="stop after N seconds (default: until Ctrl-C)"
    )
    parser.add_argument("--out", type=Path, required=True, help="recordings folder")
    parser.add_argument("--no-mic", action="store_true", help="colour only: no microphone")
    add_device_arguments(parser)
    parser.add_argument(
        "--status-interval", type=float, default=1.0, help="seconds between status updates"
    )
    parser.add_argument(
        "--label",
        action="store_true",
        help="label the take in the background when it ends (one take at a time), "
        "so the next take can be recorded meanwhile",
    )
    parser.add_argument(
        "--rig", default=None, help="rig for --label (default: the subject's rig.npz, else generic)"
    )


class StatusPrinter:
    """One updating line on a terminal (carriage return), plain lines otherwise.

    The recorder's rates are per second of wall time. From the simulator with virtual
    pacing the take's time runs as fast as the renderer goes, which under load is slower
    than real time: then 60 frames per take second show as, say, 12/s. The line then says
    so, with the pace and the rates per second of take time.
    """

    SLOW_PACE = 0.9  # below this fraction of real time, say that the take runs slow

    def __init__(self, stream: Any = None, *, clock: Any = None) -> None:
        import time

        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._width = 0
        self._clock = clock if clock is not None else time.monotonic
        self._last: tuple[float, float] = (self._clock(), 0.0)  # (wall s, take s)

    def pace_note(self, status: Any) -> str:
        """ "" at real time; else how fast the take runs and its rates in take time."""
        wall, take = self._clock(), float(status.elapsed_s)
        wall0, take0 = self._last
        self._last = (wall, take)
        if wall - wall0 <= 0 or take <= take0:
            return ""
        pace = (take - take0) / (wall - wall0)
        if pace >= self.SLOW_PACE:
            return ""
        rates = " ".join(f"{k} {v / pace:.0f}" for k, v in status.rate_hz.items())
        return (
            f"  [rendering slower than real time: {pace:.2f}x; the rates are per wall "
            f"second, per take second: {rates}]"
        )

    def __call__(self, status: Any) -> None:
        line = status.line() + self.pace_note(status)
        if self.tty:
            pad = max(0, self._width - len(line))
            self.stream.write("\r" + line + " " * pad)
            self._width = len(line)
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def end(self) -> None:
        if self.tty and self._width:
            self.stream.write("\n")
            self.stream.flush()
            self._width = 0


def run(args: argparse.Namespace) -> int:
    from avrig.commands.checks import output_dir
    from avrig.pipelines import backend_from_args
    from sync.recorder import RecordConfig, Recorder
    from sync.router import RouterConfig
    from sync.synchroniser import SyncConfig

    output_dir(args.out, "--out")
    backend = backend_from_args(args)
    cfg = RecordConfig(
        out_dir=args.out,
        subject=args.subject,
        take=args.take,
        seconds=args.seconds,
        backend=backend.name,
        status_interval_s=args.status_interval,
        virtual_time=backend.virtual_time,
        session_extra=backend.session_extra or {},
        router=RouterConfig(
            read_timeout_s=backend.read_timeout_s,
            sync=SyncConfig(expect_depth=backend.expect_depth),
        ),
    )
    printer = StatusPrinter()
    print(f"recording {cfg.path} from {backend.name}; Ctrl-C ends the take", file=sys.stderr)
    try:
        microphone = None if getattr(args, "no_mic", False) else backend.microphone
        result = Recorder(backend.camera, microphone, cfg, status=printer).run()
    finally:
        printer.end()
    truth = None
    if backend.world is not None:
        truth = backend.write_truth(cfg.path.with_name(f"{cfg.take}.truth.npz"))
    from avrig.commands.inspect import format_report
    from capture.errors import AvrigError
    from sync.export import inspect_take

    try:
        print(format_report(inspect_take(result.path)))
    except (AvrigError, OSError) as e:
        print(f"(the take cannot be summarised: {e})")
    print(
        f"{result.stopped}: {result.duration_s:.1f} s recorded; "
        + "  ".join(
            f"{k} {v.get('written', 0)}/{v.get('received', 0)} written"
            for k, v in result.counts.items()
        )
    )
    print(f"take: {result.path}")
    if truth is not None:
        print(f"truth: {truth}")
    if args.label and result.path.exists():
        queue_labelling(result.path, args.rig)
    if result.error is not None:
        raise result.error
    return 130 if result.stopped == "interrupted" else 0


def queue_labelling(take: Path, rig: str | None) -> subprocess.Popen[bytes]:
    """Start ``avrig label TAKE`` in the background, in its own session (a Ctrl-C of the next
    take does not stop it), queued behind other background labellers of the same folder by
    an flock on ``<out>/.avrig-label.lock``. Its output goes to ``<take>.label.log``."""
    if rig is None:
        rig_file = take.parent / "rig.npz"
        if not rig_file.exists():
            print(
                f"no rig for subject {take.parent.name} (run `avrig enroll` first): "
                "labelling with the generic rig"
            )
            rig = "generic"
    log = take.with_name(take.name.removesuffix(".mcap") + ".label.log")
    cmd = [sys.executable, "-m", "avrig", "label", str(take)]
    if rig is not None:
        cmd += ["--rig", str(rig)]
    lock = take.parent.parent / ".avrig-label.lock"
    if shutil.which("flock"):
        cmd = ["flock", str(lock), *cmd]
    with open(log, "wb") as out:
        proc = subprocess.Popen(
            cmd,
            stdout=out,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
        )
    from fitting.labels import labels_path

    print(f"labelling in the background (log: {log}); labels: {labels_path(take)}")
    return proc
