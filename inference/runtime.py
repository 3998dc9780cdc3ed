"""ONNX Runtime session for the exported network: checked on load, numpy in, named outputs out.

The ONNX graph takes the network's own inputs (``crop`` float in [0, 1], ``logmel``
normalised); :meth:`OnnxModel.predict` takes what the live pipeline has (a uint8 crop, raw
log-mel window) and applies the normalisation statistics stored in the model's metadata, so
a model always runs with the statistics it was trained with. A missing modality is fed as the
zero input the network saw under modality dropout.
"""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from capture.errors import AvrigError
from fitting.arkit import BLENDSHAPE_NAMES
from inference.features import N_MELS, NormStats, context_frames

MODEL_FORMAT = "avrig.avnet"
MODEL_VERSION = "1"
INPUT_NAMES = ("crop", "logmel")
OUTPUT_NAMES = ("blendshapes", "head_pose", "landmarks")
CROP_PX = 128


class ModelError(AvrigError):
    """A model file (checkpoint or ONNX) is missing, corrupt or not the one expected."""


BACKGROUND_NICE = 10
"""How much nicer than the process a background thread of the live path runs (the periodic
face detection, the preview's encoder): under CPU contention the worker's frames come first."""


def lower_thread_priority(nice: int = BACKGROUND_NICE) -> bool:
    """Make the calling thread ``nice`` steps nicer than it is (Linux schedules threads one
    by one: ``setpriority`` on a thread id leaves the process's other threads alone).
    Lowering one's own priority needs no privilege; returns False where it is not supported."""
    setpriority = getattr(os, "setpriority", None)
    if setpriority is None or not hasattr(threading, "get_native_id"):
        return False
    tid = threading.get_native_id()
    try:
        setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + nice))
    except OSError:
        return False
    return True


_REEXPORT = "Give the RUN/model.onnx that `avrig train --out RUN` writes."


class OnnxModel:
    """One ONNX Runtime CPU session of an exported :class:`inference.model.AVNet`.

    Attributes:
        net_config: the exported network's config (``context``, ``video_only``).
        norm: the log-mel normalisation statistics from the metadata.
        audio_frames: 21 (non-causal) or 11 (causal).
        metadata: all ``avrig.*`` metadata of the file.

    Raises:
        ModelError: if the file is missing, not ONNX, not an avrig model, of another version,
            or its inputs/outputs/metadata do not agree with each other.
    """

    def __init__(self, path: Path | str, threads: int = 2) -> None:
        import onnxruntime as ort

        self.path = Path(path)
        if not self.path.is_file():
            raise ModelError(f"No model file at {self.path}.", hint=_REEXPORT)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        # With more than one thread, the pool's threads spin between calls by default: on
        # cores shared with other busy processes that spinning takes the CPU the call needs.
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        try:
            self.session = ort.InferenceSession(
                str(self.path), opts, providers=["CPUExecutionProvider"]
            )
        except Exception as e:  # onnxruntime raises its own Fail/InvalidProtobuf/... types
            raise ModelError(
                f"{self.path} is not a readable ONNX model ({e}).", hint=_REEXPORT
            ) from e
        meta = dict(self.session.get_modelmeta().custom_metadata_map)
        self.metadata = {k: v for k, v in meta.items() if k.startswith("avrig.")}
        self._check(meta)

    def _check(self, meta: dict[str, str]) -> None:
        def bad(why: str) -> ModelError:
            return ModelError(f"{self.path} is not a usable avrig model: {why}.", hint=_REEXPORT)

        if meta.get("avrig.format") != MODEL_FORMAT:
            raise bad(
                f"metadata avrig.format is {meta.get('avrig.format')!r}, not {MODEL_FORMAT!r}"
            )
        if meta.get("avrig.version") != MODEL_VERSION:
            raise bad(
                f"format version {meta.get('avrig.version')!r}, this avrig reads {MODEL_VERSION}"
            )
        try:
            self.net_config: dict[str, Any] = json.loads(meta["avrig.net_config"])
            self.norm = NormStats.from_json(meta["avrig.norm_stats"])
            names = tuple(json.loads(meta["avrig.blendshape_names"]))
            self.audio_frames = context_frames(self.net_config["context"])
        except (KeyError, ValueError, TypeError) as e:
            raise bad(f"metadata incomplete or malformed ({e})") from e
        if names != BLENDSHAPE_NAMES:
            raise bad("its blendshape order is not fitting.arkit.BLENDSHAPE_NAMES")
        inputs = {i.name: i.shape for i in self.session.get_inputs()}
        outputs = [o.name for o in self.session.get_outputs()]
        # The video-only baseline has no audio branch, so the exporter drops its unused
        # ``logmel`` input: such a graph takes the crop alone (and ``feeds`` leaves it out).
        self.video_only = bool(self.net_config.get("video_only", False))
        expected = ("crop",) if self.video_only else INPUT_NAMES
        if set(inputs) != set(expected) or tuple(outputs) != OUTPUT_NAMES:
            raise bad(
                f"inputs {sorted(inputs)} / outputs {outputs}, expected {expected} / {OUTPUT_NAMES}"
            )
        if list(inputs["crop"][1:]) != [1, CROP_PX, CROP_PX]:
            raise bad(f"crop input shape {inputs['crop']}")
        if not self.video_only and list(inputs["logmel"][1:]) != [1, self.audio_frames, N_MELS]:
            raise bad(
                f"logmel input shape {inputs['logmel']} does not fit context {self.net_config['context']}"
            )

    def feeds(
        self,
        crop: npt.ArrayLike,
        logmel: npt.ArrayLike,
        *,
        audio_present: bool = True,
        video_present: bool = True,
    ) -> dict[str, npt.NDArray[np.float32]]:
        """The session's input arrays for a crop (uint8, or float in [0, 1]) and raw log-mel.

        Shapes: ``crop`` (128, 128) or (B, 128, 128); ``logmel`` (T, 40) or (B, T, 40).

        Raises:
            ValueError: for shapes that do not fit the model.
        """
        c = np.asarray(crop)
        c = c.astype(np.float32) * (1.0 / 255.0) if c.dtype == np.uint8 else c.astype(np.float32)
        m = np.asarray(logmel, np.float32)
        if c.ndim == 2:
            c = c[None]
        if m.ndim == 2:
            m = m[None]
        if c.shape[1:] != (CROP_PX, CROP_PX) or m.shape[1:] != (self.audio_frames, N_MELS):
            raise ValueError(
                f"need crop (B, {CROP_PX}, {CROP_PX}) and logmel (B, {self.audio_frames}, {N_MELS}), "
                f"got {c.shape} and {m.shape}"
            )
        if c.shape[0] != m.shape[0]:
            raise ValueError(f"batch sizes differ: crop {c.shape[0]}, logmel {m.shape[0]}")
        m = self.norm.apply(m)
        if not video_present:
            c = np.zeros_like(c)
        if not audio_present:
            m = np.zeros_like(m)
        if self.video_only:
            return {"crop": np.ascontiguousarray(c[:, None])}
        return {
            "crop": np.ascontiguousarray(c[:, None]),
            "logmel": np.ascontiguousarray(m[:, None]),
        }

    def run_feeds(
        self, feeds: dict[str, npt.NDArray[np.float32]]
    ) -> dict[str, npt.NDArray[np.float32]]:
        """Run the session on ready inputs (from :meth:`feeds`)."""
        outs = self.session.run(list(OUTPUT_NAMES), feeds)
        return dict(zip(OUTPUT_NAMES, outs, strict=True))

    def predict(
        self,
        crop: npt.ArrayLike,
        logmel: npt.ArrayLike,
        *,
        audio_present: bool = True,
        video_present: bool = True,
    ) -> dict[str, npt.NDArray[np.float32]]:
        """``blendshapes`` (B, 52) ARKit order, ``head_pose`` (B, 6), ``landmarks`` (B, 68, 2).

        An unbatched input (a single crop and window) gives outputs without the batch axis.

        Raises:
            ValueError: for shapes that do not fit the model.
        """
        single = np.ndim(crop) == 2
        out = self.run_feeds(
            self.feeds(crop, logmel, audio_present=audio_present, video_present=video_present)
        )
        return {k: v[0] for k, v in out.items()} if single else out
