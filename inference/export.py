"""ONNX export of a trained network, with its config and normalisation as metadata; int8.

The graph has inputs ``crop`` (B, 1, 128, 128) float in [0, 1] and ``logmel`` (B, 1, T, 40)
normalised, outputs ``blendshapes``, ``head_pose``, ``landmarks``; batch is dynamic. Opset 17,
through the TorchScript exporter (``dynamo=False``: the dynamo exporter needs onnxscript, which
is not installed). Metadata (``metadata_props``): ``avrig.format``, ``avrig.version``,
``avrig.net_config``, ``avrig.norm_stats``, ``avrig.blendshape_names``, ``avrig.train_config``
(when known), ``avrig.quantization``.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from fitting.arkit import BLENDSHAPE_NAMES
from inference.features import N_MELS, NormStats
from inference.runtime import INPUT_NAMES, MODEL_FORMAT, MODEL_VERSION, OUTPUT_NAMES, ModelError

OPSET = 17


def _tuple_outputs(net: Any) -> Any:
    """The network wrapped so the exporter sees a tuple in OUTPUT_NAMES order (not a dict)."""
    import torch

    class TupleOutputs(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.net = net

        def forward(self, crop: torch.Tensor, logmel: torch.Tensor) -> tuple[torch.Tensor, ...]:
            out = self.net(crop, logmel)
            return tuple(out[k] for k in OUTPUT_NAMES)

    return TupleOutputs()


def _set_metadata(model: Any, props: dict[str, str]) -> None:
    existing = {p.key: p for p in model.metadata_props}
    for k, v in props.items():
        if k in existing:
            existing[k].value = v
        else:
            entry = model.metadata_props.add()
            entry.key, entry.value = k, v


def export_onnx(
    net: Any,
    norm: NormStats,
    path: Path | str,
    *,
    train_config: dict[str, Any] | None = None,
    opset: int = OPSET,
) -> Path:
    """Write ``net`` (an ``AVNet``) to ``path`` as ONNX with avrig metadata; returns the path."""
    import onnx
    import torch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    net = net.eval()
    wrapped = _tuple_outputs(net).eval()
    crop = torch.zeros(1, 1, 128, 128)
    logmel = torch.zeros(1, 1, net.cfg.audio_frames, N_MELS)
    axes = {name: {0: "batch"} for name in (*INPUT_NAMES, *OUTPUT_NAMES)}
    with torch.no_grad(), warnings.catch_warnings():
        # The TorchScript exporter warns that it is legacy; it is the one that works offline.
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            wrapped,
            (crop, logmel),
            str(path),
            input_names=list(INPUT_NAMES),
            output_names=list(OUTPUT_NAMES),
            dynamic_axes=axes,
            opset_version=opset,
            dynamo=False,
        )
    model = onnx.load(str(path))
    props = {
        "avrig.format": MODEL_FORMAT,
        "avrig.version": MODEL_VERSION,
        "avrig.net_config": json.dumps(net.cfg.to_dict()),
        "avrig.norm_stats": norm.to_json(),
        "avrig.blendshape_names": json.dumps(list(BLENDSHAPE_NAMES)),
        "avrig.quantization": "none",
    }
    if train_config is not None:
        props["avrig.train_config"] = json.dumps(train_config)
    _set_metadata(model, props)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def export_checkpoint(checkpoint: Path | str, path: Path | str) -> Path:
    """Export a training checkpoint (``step-*.pt`` + sidecar) to ONNX.

    Raises:
        ModelError: for an unreadable checkpoint.
    """
    from inference.train import load_model

    net, norm, meta = load_model(checkpoint)
    return export_onnx(net, norm, path, train_config=meta.get("train_config"))


def _calibration_reader(feeds: Iterable[dict[str, npt.NDArray[np.float32]]]) -> Any:
    """onnxruntime's CalibrationDataReader over ready session inputs."""
    from onnxruntime.quantization import CalibrationDataReader

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self._it: Iterator[dict[str, npt.NDArray[np.float32]]] = iter(feeds)

        def get_next(self) -> dict[str, npt.NDArray[np.float32]] | None:
            return next(self._it, None)

    return Reader()


def quantize_int8(
    src: Path | str, dst: Path | str, calibration: Iterable[tuple[npt.ArrayLike, npt.ArrayLike]]
) -> Path:
    """Static int8 quantisation (QDQ, per-channel weights) of an exported model.

    ``calibration`` yields (crop, raw logmel window) pairs like those ``OnnxModel.predict``
    takes (a few hundred frames of real data are enough); activations are calibrated on them
    with min/max. Metadata is carried over, with ``avrig.quantization`` = ``int8-static-qdq``.

    Raises:
        ModelError: if ``src`` is not a usable avrig model.
    """
    import onnx
    from onnxruntime.quantization import QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    from inference.runtime import OnnxModel

    src, dst = Path(src), Path(dst)
    ref = OnnxModel(src)
    feeds = (ref.feeds(c, m) for c, m in calibration)
    pre = dst.with_suffix(".pre.onnx")
    quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
    quantize_static(
        str(pre),
        str(dst),
        _calibration_reader(feeds),
        quant_format=QuantFormat.QDQ,
        activation_type=QuantType.QUInt8,
        weight_type=QuantType.QInt8,
        per_channel=True,
    )
    pre.unlink(missing_ok=True)
    model = onnx.load(str(dst))
    props = dict(ref.metadata)
    props["avrig.quantization"] = "int8-static-qdq"
    _set_metadata(model, props)
    onnx.save(model, str(dst))
    try:
        OnnxModel(dst)
    except ModelError as e:
        raise ModelError(
            f"quantised model {dst} failed its own check: {e.message}", hint=e.hint
        ) from e
    return dst


def _main(argv: list[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m inference.export", description="checkpoint -> ONNX")
    p.add_argument("checkpoint", type=Path)
    p.add_argument("out", type=Path)
    a = p.parse_args(argv)
    print(export_checkpoint(a.checkpoint, a.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
