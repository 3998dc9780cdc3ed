"""Wiring: the backends the CLI records from, built from their configs.

This is the one place outside ``sim/`` and ``tests/`` that imports the simulator (lazily),
so production code (``capture/``, ``sync/``, ...) never depends on it.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from capture.errors import ConfigError
from capture.protocols import Microphone, RGBDCamera

BACKENDS = ("oak", "sim", "webcam")


@dataclass
class Backend:
    """A camera and a microphone to record from, and what the backend adds.

    Attributes:
        name: ``oak``, ``webcam`` or ``sim``.
        camera, microphone: not yet opened.
        virtual_time: the devices run on a virtual host clock (the sim with virtual pacing).
        world: the sim's ``SimWorld`` (ground truth, its own counts); ``None`` for hardware.
        session_extra: entries for the take's ``avrig.session`` record.
        read_timeout_s: how long a device read may wait before the take fails with
            DeviceTimeout: a second for hardware (60 fps; a silent second is a dead link),
            longer for the sim, whose first frames wait for its renderer under CPU load.
        expect_depth: the camera delivers depth (False for a webcam): the synchroniser
            then does not wait for it.
    """

    name: str
    camera: RGBDCamera
    microphone: Microphone
    virtual_time: bool = False
    world: Any = None
    session_extra: dict[str, Any] | None = None
    read_timeout_s: float = 1.0
    expect_depth: bool = True

    def write_truth(self, path: Path) -> Path | None:
        """The sim's ground truth sidecar (``<take>.truth.npz``); nothing for hardware."""
        if self.world is None:
            return None
        written: Path = self.world.write_truth(path)
        return written

    def counts(self) -> dict[str, Any] | None:
        """The sim's own per-stream counts (generated, delivered, dropped)."""
        return None if self.world is None else self.world.counts()


def open_backend(
    name: str,
    sim_config_path: Path | None = None,
    *,
    seconds: float | None = None,
    mic_device: int | str | None = None,
    oak_device: str | None = None,
    camera: int | str | None = None,
    camera_latency_ms: float | None = None,
    cache_dir: Path | None = None,
    progress: Callable[[str], None] | None = None,
) -> Backend:
    """Build the devices of backend ``name`` (they are opened by whoever records).

    For the sim, ``seconds`` becomes the performance's length, so the simulated devices end
    where the take should.

    Raises:
        ConfigError: an unknown backend, a bad sim config, or sim-only options for ``oak``.
    """
    if name == "webcam":
        if sim_config_path is not None:
            raise ConfigError(
                "--sim-config is for the sim backend", hint="Drop it, or use --backend sim."
            )
        from capture.microphone import MicrophoneConfig, SoundDeviceMicrophone
        from capture.webcam import WebcamCamera, WebcamConfig

        latency_ns = None if camera_latency_ms is None else round(camera_latency_ms * 1e6)
        return Backend(
            name="webcam",
            camera=WebcamCamera(
                WebcamConfig(source=0 if camera is None else camera, latency_ns=latency_ns)
            ),
            microphone=SoundDeviceMicrophone(MicrophoneConfig(device=mic_device)),
            expect_depth=False,
        )
    if name == "oak":
        if sim_config_path is not None:
            raise ConfigError(
                "--sim-config is for the sim backend", hint="Drop it, or use --backend sim."
            )
        from capture.microphone import MicrophoneConfig, SoundDeviceMicrophone
        from capture.oak import OakCamera, OakConfig

        return Backend(
            name="oak",
            camera=OakCamera(OakConfig(device_id=oak_device)),
            microphone=SoundDeviceMicrophone(MicrophoneConfig(device=mic_device)),
        )
    if name == "sim":
        from sim.config import load_sim_config

        overrides: dict[str, Any] = {}
        if seconds is not None:
            overrides["duration_s"] = float(seconds)
        return sim_backend(
            load_sim_config(sim_config_path, **overrides),
            cache_dir=cache_dir,
            progress=progress,
            config_label=str(sim_config_path) if sim_config_path else "(defaults)",
        )
    raise ConfigError(f"unknown backend {name!r}", hint=f"Use one of {', '.join(BACKENDS)}.")


def sim_backend(
    cfg: Any,
    *,
    cache_dir: Path | None = None,
    progress: Callable[[str], None] | None = None,
    config_label: str = "(defaults)",
) -> Backend:
    """The sim backend from a ready ``SimConfig`` (e.g. ``kind="enrollment"`` for
    ``avrig enroll``), rather than from a config file."""
    from sim.devices import SimWorld

    world = SimWorld(cfg, cache_dir=cache_dir, progress=progress)
    return Backend(
        name="sim",
        camera=world.camera,
        microphone=world.microphone,
        virtual_time=cfg.pacing == "virtual",
        world=world,
        read_timeout_s=15.0,
        session_extra={
            "sim_config": config_label,
            "sim_seed": str(cfg.seed),
            "sim_subject_seed": str(cfg.subject.seed),
            "sim_pacing": cfg.pacing,
            "sim_kind": cfg.kind,
        },
    )


def add_device_arguments(parser: argparse.ArgumentParser) -> None:
    """The options that pick a backend's devices (``--sim-config``, ``--cache``, ``--mic``,
    ``--device``), shared by the commands that read devices."""
    parser.add_argument("--sim-config", type=Path, default=None, help="sim config TOML (sim only)")
    parser.add_argument("--cache", type=Path, default=None, help="speech cache folder (sim only)")
    parser.add_argument(
        "--mic", default=None, help="audio input: index or part of its name (oak, webcam)"
    )
    parser.add_argument("--device", default=None, help="OAK device id or name (default: first)")
    parser.add_argument(
        "--camera",
        default=None,
        metavar="INDEX|PATH",
        help="webcam: a V4L2 index, a /dev/video path, or a video file or pipe (default 0)",
    )
    parser.add_argument(
        "--camera-latency-ms",
        type=float,
        default=None,
        help="webcam without buffer timestamps: its measured latency (default: assume 1.5 "
        "frame intervals)",
    )


def backend_from_args(args: argparse.Namespace) -> Backend:
    """:func:`open_backend` from the options of :func:`add_device_arguments` plus
    ``--backend`` and ``--seconds``, with progress on stderr."""
    from capture.webcam import parse_source

    mic: int | str | None = args.mic
    if isinstance(mic, str) and mic.isdigit():
        mic = int(mic)
    camera = getattr(args, "camera", None)
    return open_backend(
        args.backend,
        args.sim_config,
        seconds=args.seconds,
        mic_device=mic,
        oak_device=args.device,
        camera=None if camera is None else parse_source(camera),
        camera_latency_ms=getattr(args, "camera_latency_ms", None),
        cache_dir=args.cache,
        progress=lambda m: print(f"  {m}", file=sys.stderr),
    )
