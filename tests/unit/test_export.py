"""ONNX export against torch for both contexts, metadata checks, int8 quantisation."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
import torch

from inference.export import export_onnx, quantize_int8
from inference.features import NormStats
from inference.model import AVNet, NetConfig
from inference.runtime import ModelError, OnnxModel


def norm_stats() -> NormStats:
    return NormStats(mean=tuple(np.linspace(-9, -2, 40)), std=tuple(np.linspace(1, 3, 40)))


def inputs(n: int, frames: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    crop = rng.integers(0, 256, (n, 128, 128), dtype=np.uint8)
    mel = rng.normal(-6, 2, (n, frames, 40)).astype(np.float32)
    return crop, mel


def torch_outputs(
    net: AVNet, norm: NormStats, crop: np.ndarray, mel: np.ndarray
) -> dict[str, np.ndarray]:
    with torch.no_grad():
        out = net(
            torch.from_numpy(crop).float().div(255.0)[:, None],
            torch.from_numpy(norm.apply(mel))[:, None],
        )
    return {k: v.numpy() for k, v in out.items()}


@pytest.fixture(scope="module", params=["noncausal", "causal"])
def exported(request, tmp_path_factory):
    torch.manual_seed(1)
    net = AVNet(NetConfig(request.param)).eval()
    net.set_pose_stats([0.0, 0.1, 0.0, 5.0, -3.0, 600.0], [0.1, 0.2, 0.1, 20.0, 20.0, 40.0])
    path = export_onnx(
        net, norm_stats(), tmp_path_factory.mktemp("onnx") / "m.onnx", train_config={"steps": 1}
    )
    return net, path


def test_onnx_runtime_matches_torch_within_1e_4(exported):
    net, path = exported
    model = OnnxModel(path, threads=2)
    for n in (1, 5):  # dynamic batch
        crop, mel = inputs(n, net.cfg.audio_frames, seed=n)
        ort_out = model.predict(crop, mel)
        ref = torch_outputs(net, norm_stats(), crop, mel)
        for k in ref:
            assert ort_out[k].shape == ref[k].shape
            assert np.abs(ort_out[k] - ref[k]).max() < 1e-4 * max(1.0, np.abs(ref[k]).max()), k
    single = model.predict(crop[0], mel[0])
    assert single["blendshapes"].shape == (52,) and single["landmarks"].shape == (68, 2)


def test_metadata_carries_config_and_normalisation(exported):
    net, path = exported
    meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    assert json.loads(meta["avrig.net_config"]) == net.cfg.to_dict()
    assert NormStats.from_json(meta["avrig.norm_stats"]) == norm_stats()
    assert json.loads(meta["avrig.train_config"]) == {"steps": 1}
    model = OnnxModel(path)
    assert model.audio_frames == net.cfg.audio_frames and model.norm == norm_stats()


def test_a_missing_modality_is_the_zero_input(exported):
    net, path = exported
    model = OnnxModel(path)
    crop, mel = inputs(1, net.cfg.audio_frames)
    no_audio = model.predict(crop, mel, audio_present=False)
    with torch.no_grad():
        ref = net(
            torch.from_numpy(crop).float().div(255)[:, None],
            torch.zeros(1, 1, net.cfg.audio_frames, 40),
        )
    assert np.abs(no_audio["blendshapes"] - ref["blendshapes"].numpy()).max() < 1e-4


def test_corrupt_or_foreign_model_files_raise_model_error(exported, tmp_path):
    _, path = exported
    with pytest.raises(ModelError, match="No model file"):
        OnnxModel(tmp_path / "missing.onnx")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(path.read_bytes()[:5000])
    with pytest.raises(ModelError, match="not a readable ONNX") as e:
        OnnxModel(junk)
    assert "avrig train" in str(e.value)  # the hint says how to fix it
    m = onnx.load(str(path))
    for p in m.metadata_props:
        if p.key == "avrig.blendshape_names":
            p.value = json.dumps(list(reversed(json.loads(p.value))))
    reordered = tmp_path / "reordered.onnx"
    onnx.save(m, str(reordered))
    with pytest.raises(ModelError, match="blendshape order"):
        OnnxModel(reordered)
    del m.metadata_props[:]
    bare = tmp_path / "bare.onnx"
    onnx.save(m, str(bare))
    with pytest.raises(ModelError, match=r"avrig\.format"):
        OnnxModel(bare)


def test_wrong_input_shapes_are_refused(exported):
    _, path = exported
    model = OnnxModel(path)
    crop, _ = inputs(1, 21)
    with pytest.raises(ValueError, match="logmel"):
        model.predict(crop, np.zeros((1, 5, 40), np.float32))


def test_static_int8_stays_close_to_fp32(exported, tmp_path):
    net, path = exported
    calib = [(c, m) for c, m in zip(*inputs(16, net.cfg.audio_frames, seed=7), strict=True)]
    q = quantize_int8(path, tmp_path / "q.onnx", calib)
    fp32, int8 = OnnxModel(path), OnnxModel(q)
    assert int8.metadata["avrig.quantization"] == "int8-static-qdq"
    crop, mel = inputs(8, net.cfg.audio_frames, seed=9)
    a, b = fp32.predict(crop, mel), int8.predict(crop, mel)
    assert np.abs(a["blendshapes"] - b["blendshapes"]).max() < 0.05
    assert np.abs(a["landmarks"] - b["landmarks"]).max() < 0.05


def test_video_only_baseline_exports_and_runs_without_audio(tmp_path):
    """The baseline has no audio branch, so its graph has no logmel input: it must still load."""
    torch.manual_seed(2)
    net = AVNet(NetConfig("noncausal", video_only=True)).eval()
    path = export_onnx(net, norm_stats(), tmp_path / "video_only.onnx")
    graph_inputs = [i.name for i in onnx.load(str(path)).graph.input]
    assert graph_inputs == ["crop"]
    model = OnnxModel(path)
    crop, mel = inputs(3, net.cfg.audio_frames, seed=3)
    ref = torch_outputs(net, norm_stats(), crop, mel)
    out = model.predict(crop, mel)
    for k in ref:
        assert np.abs(out[k] - ref[k]).max() < 1e-4 * max(1.0, np.abs(ref[k]).max()), k
    # The audio cannot matter to it; the zero crop still does (modality dropout's input).
    silent = model.predict(crop, mel, audio_present=False)
    assert np.array_equal(silent["blendshapes"], out["blendshapes"])
    blind = model.predict(crop, mel, video_present=False)
    assert not np.allclose(blind["blendshapes"], out["blendshapes"])
