"""Enroll a subject: record the enrollment take and build the subject's rig DIR/S/rig.npz.

The subject is guided through a neutral face and a set of prototypical expressions (open
jaw, smile, pucker, ...) while turning the head, then says "pa-ba-pa" (the session's A/V
calibration); each prompt is announced with a countdown and shown while it is held. The
protocol is ``fitting.enrollment``'s; prompts and hold windows are both timed from the take's
own timeline (its first written message), on every backend. From the simulator the synthetic
subject performs the script as a person does (late, inexact, drifting).
Then the generic rig is fitted to the neutral holds (identity), its blendshapes are carried
over (deformation transfer) and refined from the expression holds. See docs/labeller.md.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--backend", choices=("oak", "sim"), required=True)
    parser.add_argument("--subject", required=True, help="subject name (a folder under --out)")
    parser.add_argument("--out", type=Path, required=True, help="recordings folder")
    parser.add_argument("--take", default="enroll", help="the enrollment take's name")
    parser.add_argument("--sim-config", type=Path, default=None, help="sim config TOML (sim only)")
    parser.add_argument("--mic", default=None, help="audio input (oak backend)")
    parser.add_argument("--device", default=None, help="OAK device id or name")
    parser.add_argument("--cache", type=Path, default=None, help="sim speech cache folder")
    parser.add_argument(
        "--frames-per-hold", type=int, default=3, help="depth frames used per expression hold"
    )
    parser.add_argument(
        "--map-frames-per-hold", type=int, default=6,
        help="depth frames per hold the label map reads (personalization step 6)",
    )  # fmt: skip
    parser.add_argument(
        "--reuse-take", action="store_true", help="build the rig from an existing enrollment take"
    )


class Prompter:
    """Prints each prompt on time: a 3-2-1 countdown before it, then the prompt while held.

    Called with the recorder's status. Take time counts from the take's first written
    message, the zero of :func:`fitting.enrollment.take_t0_ns` that the holds are read on:
    in real time ``take_clock`` gives it from the host clock (the status's ``elapsed_s``, the
    newest written message, lags while the synchroniser waits for a late stream); in virtual
    time (the sim) ``elapsed_s`` is it."""

    def __init__(
        self,
        segments: list[Any],
        stream: Any = None,
        take_clock: Callable[[], float | None] | None = None,
    ) -> None:
        self.segments = segments
        self.stream = stream or sys.stdout
        self.take_clock = take_clock
        self._said: set[tuple[int, str]] = set()

    def __call__(self, status: Any) -> None:
        now = self.take_clock() if self.take_clock is not None else None
        t = float(status.elapsed_s) if now is None else now
        for i, seg in enumerate(self.segments):
            for k in (3, 2, 1):
                if seg.start_s - k <= t < seg.start_s - k + 1 and (i, f"c{k}") not in self._said:
                    self._said.add((i, f"c{k}"))
                    self._say(f"  next: {seg.prompt}  in {k}...")
            if seg.start_s <= t < seg.end_s and (i, "go") not in self._said:
                self._said.add((i, "go"))
                how = (
                    "now" if seg.kind == "calibration" else f"hold {seg.end_s - seg.start_s:.0f} s"
                )
                self._say(f"[{i + 1}/{len(self.segments)}] {seg.prompt} ({how})")
            if t >= seg.end_s and (i, "end") not in self._said:
                self._said.add((i, "end"))
                self._say("  relax.")

    def _say(self, line: str) -> None:
        self.stream.write(line + "\n")
        self.stream.flush()


def prompted_recorder(
    camera: Any, microphone: Any, rc: Any, segments: list[Any], stream: Any = None
) -> Any:
    """A recorder whose status drives a :class:`Prompter` on the take's own timeline."""
    from sync.recorder import Recorder

    prompter = Prompter(segments, stream)
    recorder = Recorder(camera, microphone, rc, status=prompter)
    if not rc.virtual_time:

        def take_clock() -> float | None:
            first = recorder.sink.first_ns if recorder.sink is not None else None
            return None if first is None else (time.monotonic_ns() - first) / 1e9

        prompter.take_clock = take_clock
    return recorder


def hold_frames(
    take: Path, segments: list[Any], t0_ns: int, per_hold: int, neutral_frames: int = 8
) -> list[Any]:
    """The enrollment frames: depth frames inside each hold's fit window (``t0_ns`` is the
    take's time zero, :func:`fitting.enrollment.take_t0_ns`), evenly spread."""
    import numpy as np

    from capture.messages import DepthFrame
    from fitting.enrollment import fit_window_s
    from fitting.personalize import EnrollFrame, locked_for
    from sync.session_reader import SessionReader

    wanted = [(*w, seg) for seg in segments if (w := fit_window_s(seg)) is not None]
    times: list[int] = []
    with SessionReader(take) as reader:
        for _s, _c, msg in reader.raw_messages(["/depth"]):
            times.append(msg.log_time)
        t_s = (np.array(times, dtype=np.int64) - t0_ns) / 1e9
        chosen: dict[int, Any] = {}
        for a, b, seg in wanted:
            idx = np.nonzero((t_s >= a) & (t_s <= b))[0]
            if idx.size == 0:
                continue
            k = neutral_frames if seg.name == "neutral" else per_hold
            for j in idx[np.linspace(0, idx.size - 1, min(k, idx.size)).round().astype(int)]:
                chosen[int(times[j])] = seg
        frames = []
        for rec in reader.messages(["/depth"]):
            seg = chosen.get(rec.t_host_ns)
            if seg is None or not isinstance(rec.message, DepthFrame):
                continue
            w, locked = locked_for(seg.weights)
            frames.append(EnrollFrame(seg.name, rec.message.depth_mm, None, w, locked,
                                      rec.t_host_ns))  # fmt: skip
    return frames


def sim_script(segments: list[Any]) -> tuple[Any, ...]:
    """The protocol's prompts as the sim's script data (the sim never imports the protocol)."""
    from sim.config import ScriptStep

    return tuple(
        ScriptStep(s.name, tuple(sorted(s.weights.items())), s.start_s, s.end_s, s.ramp_s, s.say)
        for s in segments
    )


def record_take(args: argparse.Namespace, segments: list[Any]) -> Path:
    """Record the enrollment take (prompted on its own timeline) and, from the sim, its
    truth sidecar; returns the take's path."""
    from capture.errors import ConfigError
    from fitting.enrollment import enrollment_duration_s
    from sync.recorder import RecordConfig
    from sync.router import RouterConfig

    take_path: Path = args.out / args.subject / f"{args.take}.mcap"
    if args.backend == "sim":
        from avrig.pipelines import sim_backend
        from sim.config import load_sim_config

        base = load_sim_config(args.sim_config)
        cfg = base.replace(kind="enrollment", duration_s=enrollment_duration_s(segments),
                           enrollment=sim_script(segments))  # fmt: skip
        backend = sim_backend(cfg, cache_dir=args.cache, config_label=str(args.sim_config or "(defaults)"),
                              progress=lambda m: print(f"  {m}", file=sys.stderr))  # fmt: skip
        seconds = cfg.duration_s
    else:
        from avrig.pipelines import open_backend

        if args.sim_config is not None:
            raise ConfigError("--sim-config is for the sim backend", hint="Drop it.")
        seconds = enrollment_duration_s(segments)
        backend = open_backend("oak", None, mic_device=args.mic, oak_device=args.device)
    rc = RecordConfig(
        out_dir=args.out, subject=args.subject, take=args.take, seconds=seconds,
        backend=backend.name, status_interval_s=0.1, virtual_time=backend.virtual_time,
        session_extra={**(backend.session_extra or {}), "enrollment": "1"},
        router=RouterConfig(read_timeout_s=backend.read_timeout_s),
    )  # fmt: skip
    n_holds = sum(1 for s in segments if s.kind == "hold")
    print(f"enrollment: {n_holds} expressions and a 'pa-ba-pa', {seconds:.0f} s. Follow the"
          " prompts; keep turning your head slowly left and right.")  # fmt: skip
    result = prompted_recorder(backend.camera, backend.microphone, rc, segments).run()
    if result.error is not None:
        raise result.error
    if backend.world is not None:
        backend.write_truth(take_path.with_name(f"{args.take}.truth.npz"))
    return take_path


def run(args: argparse.Namespace) -> int:
    from avrig import __version__
    from fitting.enrollment import enrollment_script, take_t0_ns
    from fitting.personalize import personalize
    from fitting.rig import generic_rig

    # checked before the take is recorded: a bad number must not cost the subject a take
    if min(args.frames_per_hold, args.map_frames_per_hold) < 1:
        from capture.errors import ConfigError

        raise ConfigError(
            "--frames-per-hold and --map-frames-per-hold must be at least 1",
            hint="Use the defaults (3 and 6), or leave --map-frames-per-hold out.",
        )
    take_path = args.out / args.subject / f"{args.take}.mcap"
    script_file = take_path.with_name(f"{args.take}.enroll.json")
    segments = enrollment_script(0)
    if not (args.reuse_take and take_path.exists()):
        record_take(args, segments)
    # The take's own timeline: the prompter counted from its first written message; so do the holds.
    t0_ns = take_t0_ns(take_path)
    script_file.write_text(json.dumps({"script_t0_host_ns": t0_ns,
                                       "prompts": [s.name for s in segments]}))  # fmt: skip
    print("building the rig (identity, deformation transfer, expressions) ...")
    frames = hold_frames(take_path, segments, t0_ns, args.frames_per_hold)
    map_frames = (
        frames
        if args.map_frames_per_hold == args.frames_per_hold
        else hold_frames(take_path, segments, t0_ns, args.map_frames_per_hold)
    )
    rig, report = personalize(
        generic_rig(), frames, _calibration(take_path), name=args.subject, map_frames=map_frames,
        provenance={"take": str(take_path), "software_version": __version__,
                    "script_t0_host_ns": t0_ns},
        progress=lambda m: print(f"  {m}"),
    )  # fmt: skip
    out = args.out / args.subject / "rig.npz"
    rig.save(out)
    print(f"neutral fit RMS {report.neutral_rms_generic_mm:.2f} mm (generic) -> "
          f"{report.neutral_rms_mm:.2f} mm; expressions {report.expression_rms_transferred_mm:.2f}"
          f" -> {report.expression_rms_mm:.2f} mm; jawOpen scaled by {report.jaw_gain:.2f};"
          f" holds {report.label_map_before:.3f} off their prompts, {report.label_map_after:.3f}"
          " through the label map;"
          f" {report.seconds:.0f} s")  # fmt: skip
    jaw = ", ".join(f"{a:.3f} -> {b:.2f}" for a, b in rig.jaw_map) or "none (jawOpen as fitted)"
    print(f"jaw map (rig -> label jawOpen): {jaw}")
    print(f"rig: {out}")
    return 0


def _calibration(take: Path) -> Any:
    from fitting.labeller import LabelError
    from sync.session_reader import SessionReader

    with SessionReader(take) as reader:
        cal = reader.info.calibration
    if cal is None:
        raise LabelError(f"{take} has no /calibration", hint="Re-record the enrollment.")
    return cal
