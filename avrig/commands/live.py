"""Run the model live on a camera and a microphone: preview page, VMC, Live Link Face, CSV.

Each RGB frame goes through the synchroniser, the face tracker (128x128 grey crop) and the
streaming log-mel into the ONNX model (causal by default; ``--noncausal`` for a model with
the 100 ms look-ahead), is smoothed, and goes out to every output given. Without a
microphone (``--no-mic``, or none found) the run is video only; when the face is lost the
mouth follows the audio and the rest eases to neutral. A status line shows frames, lost
faces and avrig's latency; the summary at the end gives p50/p99 latencies. See docs/live.md.
"""

from __future__ import annotations

import argparse
import sys
from contextlib import ExitStack
from pathlib import Path
from typing import Any

from avrig.pipelines import add_device_arguments


def host_port(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (or just ``PORT`` for 127.0.0.1) for argparse.

    Raises:
        argparse.ArgumentTypeError: not of that form.
    """
    return _address(text, "127.0.0.1", 1, "HOST:PORT")


def listen_address(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` to listen on for argparse; a bare ``PORT`` listens on every IPv4
    interface (0.0.0.0); port 0 picks a free one.

    Raises:
        argparse.ArgumentTypeError: not of that form.
    """
    return _address(text, "0.0.0.0", 0, "[HOST:]PORT")


def _address(text: str, default_host: str, lowest: int, form: str) -> tuple[str, int]:
    """``[HOST:]PORT`` -> (host, port): ``default_host`` where the host is missing or empty,
    the port within ``lowest..65535``; ``form`` names the expected form in the error."""
    host, _sep, port = text.rpartition(":")
    try:
        n = int(port)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not {form}") from None
    if not lowest <= n <= 65535:
        raise argparse.ArgumentTypeError(f"port {n} is outside {lowest}..65535")
    return host or default_host, n


def add_output_arguments(parser: argparse.ArgumentParser) -> None:
    """The model and output options shared by ``live``, ``replay`` and ``demo``."""
    parser.add_argument("--model", type=Path, required=True, help="exported ONNX model")
    parser.add_argument(
        "--noncausal",
        action="store_true",
        help="the model uses 100 ms of audio look-ahead (adds about 100 ms of latency)",
    )
    add_sink_arguments(parser)


def add_sink_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--preview",
        type=int,
        default=None,
        metavar="PORT",
        help="serve the preview page on http://127.0.0.1:PORT/ (0: any free port)",
    )
    parser.add_argument(
        "--preview-host", default="127.0.0.1", help="interface for the preview page"
    )
    parser.add_argument(
        "--vmc", type=host_port, default=None, metavar="HOST:PORT", help="send VMC (OSC/UDP)"
    )
    parser.add_argument(
        "--livelink",
        type=host_port,
        default=None,
        metavar="HOST:PORT",
        help="send Live Link Face packets (UDP) to Unreal",
    )
    parser.add_argument(
        "--metahuman",
        type=host_port,
        default=None,
        metavar="HOST:PORT",
        help="send MetaHuman Live Link (UE 5.6+ LiveLinkFaceSource) packets (UDP)",
    )
    parser.add_argument(
        "--metahuman-control",
        type=listen_address,
        nargs="?",
        const=("0.0.0.0", 14785),
        default=None,
        metavar="[HOST:]PORT",
        help="serve the Live Link Face control session Unreal 5.6+ opens (TCP; default "
        "0.0.0.0:14785, Live Link Face's port) and stream MetaHuman Live Link to whoever asks",
    )
    parser.add_argument(
        "--no-discovery",
        action="store_true",
        help="with --metahuman-control: do not answer Unreal's Live Link Face discovery "
        "(UDP multicast 239.255.137.139:27838); type the address in Unreal instead",
    )
    parser.add_argument("--csv", type=Path, default=None, help="write a Live Link Face CSV")
    parser.add_argument("--jsonl", type=Path, default=None, help="write one JSON line per frame")
    parser.add_argument("--threads", type=int, default=1, help="ONNX Runtime threads (default 1)")
    parser.add_argument("--no-smoothing", action="store_true", help="send the raw predictions")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--backend", choices=("webcam", "oak", "sim"), required=True, help="the devices"
    )
    add_output_arguments(parser)
    parser.add_argument(
        "--seconds", type=float, default=None, help="stop after N seconds (default: Ctrl-C)"
    )
    parser.add_argument("--no-mic", action="store_true", help="video only: no microphone")
    add_device_arguments(parser)


def metahuman_discovery_config(args: argparse.Namespace) -> Any:
    """The discovery config ``--metahuman-control`` runs with: Unreal's group and port,
    joined on the control address's interface; None with ``--no-discovery`` or a loopback
    control address (no other machine could connect to it)."""
    from inference.metahuman_discovery import MetaHumanDiscoveryConfig

    host = args.metahuman_control[0]
    if getattr(args, "no_discovery", False) or host.startswith("127.") or host == "localhost":
        return None
    return MetaHumanDiscoveryConfig(interface=host)


class Outputs:
    """The outputs a run sends to, opened from the arguments; closes them all on exit.

    Raises (from ``open``): OutputError: a port in use, a host that does not resolve, a CSV
    that cannot be created.
    """

    def __init__(self, args: argparse.Namespace, *, fps: int = 60) -> None:
        self.args = args
        self.fps = fps
        self.senders: list[Any] = []
        self.preview: Any = None
        self.metahuman_control: Any = None
        self.csv_path: Path | None = None
        self._stack = ExitStack()

    def __enter__(self) -> Outputs:
        from inference.outputs import (
            CsvConfig,
            CsvWriter,
            JsonlConfig,
            JsonlWriter,
            LiveLinkConfig,
            LiveLinkSender,
            MetaHumanLinkConfig,
            MetaHumanLinkSender,
            VmcConfig,
            VmcSender,
        )

        a = self.args
        try:
            if a.preview is not None:
                from inference.preview import PreviewServer

                self.preview = self._stack.enter_context(
                    PreviewServer(a.preview_host, a.preview, mesh=preview_mesh())
                )
            if a.vmc is not None:
                host, port = a.vmc
                self.senders.append(
                    self._stack.enter_context(VmcSender(VmcConfig(host=host, port=port)))
                )
            if a.livelink is not None:
                host, port = a.livelink
                self.senders.append(
                    self._stack.enter_context(
                        LiveLinkSender(LiveLinkConfig(host=host, port=port, fps=self.fps))
                    )
                )
            if getattr(a, "metahuman", None) is not None:
                host, port = a.metahuman
                self.senders.append(
                    self._stack.enter_context(
                        MetaHumanLinkSender(MetaHumanLinkConfig(host=host, port=port, fps=self.fps))
                    )
                )
            if getattr(a, "metahuman_control", None) is not None:
                from inference.metahuman_control import (
                    ControlledMetaHumanOutput,
                    MetaHumanControlConfig,
                )

                host, port = a.metahuman_control
                self.metahuman_control = self._stack.enter_context(
                    ControlledMetaHumanOutput(
                        MetaHumanControlConfig(host=host, port=port),
                        MetaHumanLinkConfig(fps=self.fps),
                        metahuman_discovery_config(a),
                    )
                )
                self.senders.append(self.metahuman_control)
            if getattr(a, "jsonl", None) is not None:
                self.senders.append(self._stack.enter_context(JsonlWriter(JsonlConfig(a.jsonl))))
            if a.csv is not None:
                self.csv_path = a.csv
                self.senders.append(
                    self._stack.enter_context(CsvWriter(CsvConfig(a.csv, fps=self.fps)))
                )
        except BaseException:
            self._stack.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self._stack.close()

    def _describe_discovery(self) -> str:
        mc = self.metahuman_control
        if mc.discovery is not None:
            return (
                f"MetaHuman discovery on UDP {mc.discovery.config.host}:{mc.discovery.port}: "
                f"Unreal's Live Link Face source lists '{mc.server.config.server_name}'"
            )
        if mc.discovery_error is not None:
            return f"MetaHuman discovery off: {mc.discovery_error}"
        return "MetaHuman discovery off (--no-discovery or a loopback control address)"

    def describe(self) -> list[str]:
        a = self.args
        out = []
        if self.preview is not None:
            out.append(f"preview page: {self.preview.url}")
        if a.vmc is not None:
            out.append(f"VMC (OSC/UDP) to {a.vmc[0]}:{a.vmc[1]}")
        if a.livelink is not None:
            out.append(f"Live Link Face (UDP) to {a.livelink[0]}:{a.livelink[1]}")
        if getattr(a, "metahuman", None) is not None:
            out.append(f"MetaHuman Live Link (UDP) to {a.metahuman[0]}:{a.metahuman[1]}")
        if self.metahuman_control is not None:
            host = a.metahuman_control[0]
            out.append(
                f"MetaHuman Live Link control session on {host}:"
                f"{self.metahuman_control.server.port} (TCP; Unreal's Live Link Face source "
                "connects here, then gets the UDP stream)"
            )
            out.append(self._describe_discovery())
        if a.csv is not None:
            out.append(f"CSV: {a.csv}")
        if getattr(a, "jsonl", None) is not None:
            out.append(f"JSON lines: {a.jsonl}")
        return out


def preview_mesh() -> Any:
    """The preview page's avatar: the generic ARKit rig."""
    from fitting.rig import generic_rig
    from inference.preview import PreviewMesh

    return PreviewMesh.from_rig(generic_rig())


def live_config(args: argparse.Namespace, **kw: Any) -> Any:
    """A LiveConfig from the shared options (``kw`` adds or overrides fields).

    Raises:
        ConfigError: a value out of range.
    """
    from inference.live import LiveConfig
    from inference.smoothing import SmoothingConfig

    return LiveConfig(
        model_path=args.model,
        context="noncausal" if args.noncausal else "causal",
        threads=args.threads,
        smoothing=SmoothingConfig(enabled=not args.no_smoothing),
        **kw,
    )


def run_with_outputs(
    args: argparse.Namespace,
    cfg: Any,
    camera: Any,
    microphone: Any,
    *,
    what: str,
    before: Any = None,
) -> Any:
    """Check the model, open the outputs, call ``before()`` (slow preparation: the sim's
    speech), run live, print the summary; returns the LiveStats. A bad model or a port in
    use fails before anything slow.

    Raises:
        ModelError, OutputError, device errors: see ``inference.live.run_live``.
    """
    from inference.live import load_model, run_live

    load_model(cfg)  # a bad model fails before any device or port is opened
    with Outputs(args) as outputs:
        if before is not None:
            before()
        lines = outputs.describe() or [
            "no outputs given (see --preview, --vmc, --livelink, --metahuman, "
            "--metahuman-control, --csv, --jsonl)"
        ]
        print(f"{what}; model {cfg.model_path} ({cfg.context}); Ctrl-C stops", file=sys.stderr)
        for line in lines:
            print(f"  {line}", file=sys.stderr)
        stats = run_live(
            cfg,
            camera,
            microphone,
            outputs.senders,
            preview=outputs.preview,
            status=lambda line: print(line, file=sys.stderr),
        )
    for line in stats.summary_lines():
        print(line)
    return stats


def run(args: argparse.Namespace) -> int:
    from avrig.pipelines import backend_from_args

    backend = backend_from_args(args)
    cfg = live_config(
        args,
        seconds=args.seconds,
        virtual_time=backend.virtual_time,
        read_timeout_s=backend.read_timeout_s,
    )
    world = backend.world
    run_with_outputs(
        args,
        cfg,
        backend.camera,
        None if args.no_mic else backend.microphone,
        what=f"live from {backend.name}",
        # the sim's speech and renderer, before its clock starts
        before=world.prepare if world is not None else None,
    )
    return 0
