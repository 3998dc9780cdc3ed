"""Evaluation measures on known signals, the utterance comparison, and a whole run evaluated
on synthetic shards (modes zero the right input, per-utterance rows, eval.json)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from capture.errors import ConfigError
from fitting.arkit import INDEX
from inference.dataset import DATASET_FORMAT, DATASET_VERSION
from inference.evaluate import (
    EVAL_FILE,
    LIPS_CLOSED_GAP,
    closure_stats,
    compare_utterances,
    condition_group,
    evaluate_run,
    jaw_stats,
    lips_closed,
    load_eval_data,
    predict,
)

JAW, CLOSE = INDEX["jawOpen"], INDEX["mouthClose"]


def _bs(jaw: list[float], close: list[float]) -> np.ndarray:
    w = np.zeros((len(jaw), 52), np.float32)
    w[:, JAW], w[:, CLOSE] = jaw, close
    return w


def test_lips_closed_is_the_sims_rule() -> None:
    from sim.visemes import LIPS_CLOSED_GAP as SIM_GAP
    from sim.visemes import lips_closed as sim_lips_closed

    assert LIPS_CLOSED_GAP == SIM_GAP
    w = np.random.default_rng(0).uniform(0, 1, (500, 52))
    w[::3, CLOSE] = w[::3, JAW] - 0.01  # near-closed rows on both sides of the gap
    assert (lips_closed(w) == sim_lips_closed(w)).all()
    assert lips_closed(_bs([0.3, 0.3, 0.0], [0.29, 0.2, 0.0])).tolist() == [True, False, True]


def test_jaw_energy_ratio_and_correlation() -> None:
    rng = np.random.default_rng(1)
    y = rng.normal(0, 1, 400)
    takes = np.repeat([0, 1], 200)
    # Half the amplitude plus a per-take offset: ratio 0.25, perfectly correlated.
    p = 0.5 * y + np.where(takes == 0, 3.0, -2.0)
    s = jaw_stats(p, y, takes)
    assert s["energy_ratio"] == pytest.approx(0.25, rel=1e-9)
    assert s["corr"] == pytest.approx(1.0, abs=1e-9)
    flat = jaw_stats(np.full(400, 0.2), y, takes)
    assert flat["energy_ratio"] == 0.0
    q = rng.normal(0, 1, 400)
    noise = jaw_stats(q, y, takes)
    var = lambda x: sum(x[takes == k].var() * 200 for k in (0, 1))  # noqa: E731
    assert abs(noise["corr"]) < 0.2
    assert noise["energy_ratio"] == pytest.approx(var(q) / var(y), rel=1e-9)


def test_closure_hits_count_only_true_closures_at_bilabials() -> None:
    truth = _bs([0.4, 0.4, 0.4, 0.4, 0.3], [0.4, 0.4, 0.0, 0.4, 0.3])
    pred = _bs([0.4, 0.4, 0.4, 0.4, 0.3], [0.39, 0.1, 0.4, 0.4, 0.0])
    bil = np.array([True, True, True, False, True])
    s = closure_stats(pred, truth, bil)
    # Frames 0, 1, 4 are bilabial and truly closed (frame 2 is open in truth, 3 no bilabial).
    assert s["frames"] == 3 and s["hits"] == 1
    assert s["hit_rate"] == pytest.approx(1 / 3)
    assert s["mean_gap"] == pytest.approx((0.01 + 0.3 + 0.3) / 3, abs=1e-6)
    # Frame 2 is the one open frame; the prediction closes it: a false closure.
    assert s["open_frames"] == 1 and s["false_closure_rate"] == 1.0


def _utt(err: list[float], cond: list[str]) -> list[dict]:
    return [
        {"take": f"s/{c}", "utterance": i, "condition": c, "lip_error": e, "frames": 10}
        for i, (e, c) in enumerate(zip(err, cond, strict=True))
    ]


def test_compare_utterances_wins_ties_losses() -> None:
    cond = ["clean", "clean", "dark", "blur", "noisy"]
    base = _utt([0.10, 0.10, 0.10, 0.10, 0.10], cond)
    sys_ = _utt([0.05, 0.102, 0.2, 0.08, 0.09], cond)
    t = compare_utterances(sys_, base, tie_rel=0.05)
    assert (t["all"]["wins"], t["all"]["ties"], t["all"]["losses"]) == (3, 1, 1)
    assert (t["clean"]["wins"], t["clean"]["ties"]) == (1, 1)
    assert t["challenging"]["n"] == 3 and t["challenging"]["wins_frac"] == pytest.approx(2 / 3)
    with pytest.raises(ConfigError):
        compare_utterances(sys_[:3], base)
    assert condition_group("occluded") == "challenging" and condition_group("clean") == "clean"


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Synthetic shards with the two sidecars the builder writes, two held-out subjects'
    takes labelled clean and dark."""
    from inference.shards import ShardSet, make_synthetic_shards

    d = make_synthetic_shards(tmp_path_factory.mktemp("d") / "ds", n_subjects=3, n_frames=120)
    s = ShardSet(d)
    n = s.n_frames
    bil = np.zeros(n, bool)
    bil[::7] = True
    np.savez(d / "frames.npz", t_host_ns=np.arange(n), audio_sample=np.arange(n) * 266.7,
             audio_s=np.arange(n) / 60, bilabial=bil)  # fmt: skip
    takes = [{"take": t, "condition": "dark" if t.endswith("01") else "clean"} for t in s.takes]
    meta = {"format": DATASET_FORMAT, "version": DATASET_VERSION, "takes": takes,
            "split": {"train": ["synth-00"], "held_out": ["synth-01", "synth-02"]}}  # fmt: skip
    (d / "dataset.json").write_text(json.dumps(meta))
    return d


def _train(data: Path, out: Path, **kw) -> Path:
    from inference.train import TrainConfig, train

    train(TrainConfig(data, out, steps=2, batch_size=4, progress=False,
                      held_out_subjects=("synth-01", "synth-02"), **kw))  # fmt: skip
    return out


def test_evaluate_run_modes_zero_the_other_input(data: Path, tmp_path: Path) -> None:
    from inference.evaluate import TorchModel, model_path
    from inference.runtime import OnnxModel
    from inference.train import latest_checkpoint

    run = _train(data, tmp_path / "av", audio_drop=0.3, video_drop=0.3)
    res = evaluate_run(run, data)
    assert res["subjects"] == ["synth-01", "synth-02"]
    assert set(res["modes"]) == {"av", "audio", "video"}
    assert json.loads((run / EVAL_FILE).read_text())["subjects"] == res["subjects"]
    ev = load_eval_data(data, res["subjects"])
    # Evaluation runs the checkpoint in torch; the exported ONNX model (live inference)
    # gives the same outputs, and "audio only" is the model on a zero crop.
    onnx = OnnxModel(model_path(run))
    zero_crop = onnx.predict(np.zeros_like(ev.crop[:8]), ev.logmel[:8, : onnx.audio_frames])
    ckpt = latest_checkpoint(run)
    assert ckpt is not None
    audio_only = predict(TorchModel(ckpt), ev, video=False)[:8]
    np.testing.assert_allclose(audio_only, zero_crop["blendshapes"], atol=1e-5)
    av = res["modes"]["av"]
    # Synthetic takes have no utterances: fixed segments, every held-out frame in one.
    assert sum(u["frames"] for u in av["utterances"]) == av["frames"] == ev.rows.size
    assert {"clean", "challenging", "all"} <= set(av["lip_closure"])
    assert len(av["per_blendshape_mae"]) == 52


def test_video_only_run_is_evaluated_once_and_needs_held_out(data: Path, tmp_path: Path) -> None:
    run = _train(data, tmp_path / "v", video_only=True)
    assert set(evaluate_run(run, data)["modes"]) == {"av"}
    from inference.train import TrainConfig, train

    train(TrainConfig(data, tmp_path / "all", steps=1, batch_size=4, progress=False))
    with pytest.raises(ConfigError, match="without held-out"):
        evaluate_run(tmp_path / "all", data)


def test_train_and_eval_commands(data: Path, tmp_path: Path, capsys) -> None:
    from avrig.cli import main

    run = tmp_path / "run"

    def train(steps: int, audio_drop: float = 0.25) -> int:
        return main(["train", "--data", str(data), "--out", str(run), "--steps", str(steps),
                     "--batch", "4", "--audio-drop", str(audio_drop), "--video-drop", "0.5",
                     "--no-progress"])  # fmt: skip

    assert train(2) == 0
    assert (run / "model.onnx").is_file()
    assert "held out: synth-01, synth-02" in capsys.readouterr().out  # dataset.json's split
    assert train(3) == 0
    assert "resumed from step 2" in capsys.readouterr().out
    assert train(4, audio_drop=0.3) == 2  # other settings: refused, not silently mixed
    capsys.readouterr()
    assert main(["eval", "--run", str(run), "--data", str(data), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["subjects"] == ["synth-01", "synth-02"] and res["checkpoint"].endswith("3.pt")
