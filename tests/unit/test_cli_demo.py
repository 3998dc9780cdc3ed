"""`avrig demo` checks what fails late before its long work, and never destroys an earlier
result before the new one exists."""

from __future__ import annotations

import json
import socket
import time
from pathlib import Path

import numpy as np
import pytest

from avrig import demo
from avrig.cli import main


def test_a_preview_port_in_use_fails_before_any_work_and_keeps_the_old_csv(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "demo"
    out.mkdir()
    old = "Timecode,BlendShapeCount\nan earlier run's rows\n"
    (out / "demo_live.csv").write_text(old)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        rc = main(["demo", "--quick", "--no-progress", "--out", str(out), "--preview", str(port)])
    captured = capsys.readouterr()
    assert rc == 2
    assert f"preview port {port}" in captured.err and "in use" in captured.err
    assert "[demo 1/6" not in captured.out, "the port must be checked before step 1"
    assert not (out / "takes").exists()
    assert (out / "demo_live.csv").read_text() == old


def test_a_failed_dataset_build_keeps_the_previous_dataset(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = demo.DemoConfig(out_dir=tmp_path, progress=False)
    data = tmp_path / "dataset"
    data.mkdir()
    (data / "index.json").write_text("{}")
    (data / "demo.json").write_text('{"an": "older key"}')

    def fails(config: object) -> None:
        (config.out_dir / "index.json").parent.mkdir(parents=True)  # type: ignore[attr-defined]
        raise RuntimeError("the build died half way")

    import inference.dataset

    monkeypatch.setattr(inference.dataset, "build_dataset", fails)
    monkeypatch.setattr(demo, "_labels_key", lambda takes: {})
    with pytest.raises(RuntimeError, match="half way"):
        demo._dataset(cfg, [tmp_path / "takes" / "s" / "t.mcap"])
    assert (data / "demo.json").read_text() == '{"an": "older key"}'
    assert (data / "index.json").is_file()


def test_replace_swaps_a_folder_only_once_the_new_one_is_complete(tmp_path: Path) -> None:
    final = tmp_path / "run"
    final.mkdir()
    (final / "old.txt").write_text("old")
    tmp = demo._partial(final)
    assert tmp.name == "run.partial" and not tmp.exists()
    tmp.mkdir()
    (tmp / "new.txt").write_text("new")
    demo._replace(tmp, final)
    assert [p.name for p in final.iterdir()] == ["new.txt"] and not tmp.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]
    f = tmp_path / "demo_live.csv"
    f.write_text("old")
    ftmp = demo._partial(f)
    assert ftmp.name == "demo_live.partial.csv"
    ftmp.write_text("new")
    demo._replace(ftmp, f)
    assert f.read_text() == "new" and not ftmp.exists()


def test_the_expectation_follows_what_the_calibration_measured() -> None:
    from avrig.demo_budget import EXPORT_S, REFERENCE, REPLAY_OPEN_S, Calibration, estimate_s

    cfg = demo.DemoConfig(progress=False)
    quiet = Calibration({1: 0.45, 2: 0.25}, 0.0233, 0.0240, load=0.2, cores=2)
    # one competing CPU-bound process: two threads wait on each other at every barrier
    busy = Calibration({1: 0.85, 2: 1.4}, 0.0233, 0.0466, load=2.0, cores=2)
    assert quiet.threads == 2 and busy.threads == 1
    q, b = estimate_s(cfg, quiet), estimate_s(cfg, busy, steps=200)
    assert q["train"] == pytest.approx(800 * 0.25 + EXPORT_S)
    assert b["train"] == pytest.approx(200 * 0.85 + EXPORT_S)
    frames = (2 * 2 * 12.0 + 10.0) * 30.0
    assert q["record"] == pytest.approx(frames * 0.0240)
    # at the reference's core speed, quiet, the unmeasured steps are the reference's own
    enroll = REFERENCE["enroll_s"]
    assert q["enroll"] == pytest.approx(enroll, rel=0.01) and q["label"] == pytest.approx(29.0)
    # a second process on two cores: the two worker processes get 2/3 of a core each
    assert b["enroll"] == pytest.approx(enroll * 1.5, rel=0.01)
    assert b["replay"] == q["replay"] == 10.0 + REPLAY_OPEN_S
    # a competitor started just before: the load average has not risen yet, but two threads
    # no faster than one say a core is taken
    fresh = Calibration({1: 0.85, 2: 1.4}, 0.0233, 0.0240, load=0.3, cores=2)
    assert fresh.share(2) == pytest.approx(1.5) and quiet.share(2) == 1.0
    assert estimate_s(cfg, fresh)["enroll"] == pytest.approx(b["enroll"])


def _fixed_s(cfg: demo.DemoConfig, cal: object) -> float:
    """The estimate of everything but the training steps themselves."""
    from avrig.demo_budget import EXPORT_S, estimate_s

    est = estimate_s(cfg, cal)  # type: ignore[arg-type]
    return sum(est.values()) - est["train"] + EXPORT_S


def test_the_training_is_sized_to_fill_the_budget_from_the_measured_speed() -> None:
    from avrig.demo_budget import PLAN_FRACTION, Calibration, plan

    cfg = demo.DemoConfig(progress=False)
    assert cfg.budget_s == 600.0
    # quiet: the most steps fit with room to spare
    quiet = Calibration({1: 0.45, 2: 0.25}, 0.0233, 0.0240, load=0.2, cores=2)
    q = plan(cfg, quiet, spent_s=8.0)
    assert q.steps == cfg.steps and q.fits and q.total_s < PLAN_FRACTION * 600
    assert q.estimate_s["calibrate"] == 8.0 and next(iter(q.estimate_s)) == "calibrate"
    # beside a competitor: as many steps as fill PLAN_FRACTION of the budget, no more
    busy = Calibration({1: 0.85, 2: 1.4}, 0.0233, 0.0466, load=2.0, cores=2)
    b = plan(cfg, busy, spent_s=20.0)
    room = PLAN_FRACTION * 600 - 20.0 - _fixed_s(cfg, busy)
    assert cfg.min_steps < b.steps < cfg.steps
    assert b.steps == int(room // 0.85)
    assert PLAN_FRACTION * 600 - 0.85 < b.total_s <= PLAN_FRACTION * 600 and b.fits
    # a budget of 15 minutes: more steps; a step twice as slow: half of them, the same total
    cfg15 = demo.DemoConfig(budget_s=900.0)
    room15 = PLAN_FRACTION * 900 - 20.0 - _fixed_s(cfg15, busy)
    b15 = plan(cfg15, busy, 20.0)
    assert b15.steps == int(room15 // 0.85) > b.steps
    slower = Calibration({1: 1.7, 2: 2.8}, 0.0233, 0.0466, load=2.0, cores=2)
    s = plan(cfg15, slower, spent_s=20.0)
    assert s.steps == int(room15 // 1.7) and abs(s.total_s - b15.total_s) < 1.7
    # too slow for the budget: the fewest steps that show something, and it says so
    crawl = Calibration({1: 6.0, 2: 11.0}, 0.04, 0.13, load=20.0, cores=2)
    c = plan(cfg, crawl, spent_s=60.0)
    assert c.steps == cfg.min_steps and not c.fits and c.total_s > 600


def test_without_a_budget_the_configured_steps_and_done_steps_cost_nothing() -> None:
    from avrig.demo_budget import Calibration, plan

    busy = Calibration({1: 0.85, 2: 1.4}, 0.0233, 0.0466, load=2.0, cores=2)
    fixed = plan(demo.DemoConfig(budget_s=None, steps=123, min_steps=5), busy, spent_s=3.0)
    assert fixed.steps == 123 and fixed.fits
    # a retrain after the start found a model (calibrated then, the first steps behind)
    cfg = demo.DemoConfig()
    late = plan(cfg, busy, 300.0, done=("enroll", "record", "label", "dataset"))
    assert [late.estimate_s[k] for k in ("enroll", "record", "label", "dataset")] == [0.0] * 4
    assert late.left_after_s("dataset") == pytest.approx(
        late.estimate_s["train"] + late.estimate_s["replay"]
    )
    # the 300 s spent already count; the steps behind are in them, not estimated again
    from avrig.demo_budget import EXPORT_S, PLAN_FRACTION

    room = PLAN_FRACTION * 600 - 300.0 - late.estimate_s["replay"] - EXPORT_S
    assert late.steps == int(room // 0.85) > plan(cfg, busy, 300.0).steps


def test_training_stops_when_the_budgets_time_for_it_is_up_but_not_before_min_steps(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from avrig.demo_budget import Calibration, plan

    cfg = demo.DemoConfig(min_steps=20, steps=100)
    busy = Calibration({1: 0.85, 2: 1.4}, 0.0233, 0.0466, load=2.0, cores=2)
    p = plan(cfg, busy, 1.0)
    on_time = demo._Clock(time.perf_counter())
    step = on_time.training_step(cfg, p)
    assert not any(step(k, {"loss": 1.0}) for k in range(1, p.steps))
    late = demo._Clock(time.perf_counter() - 600.0)  # the budget is spent already
    step = late.training_step(cfg, p)
    assert [step(k, {"loss": 1.0}) for k in (1, 19, 20)] == [False, False, True]
    assert "stopping at step 20" in capsys.readouterr().out
    unbudgeted = demo._Clock(time.perf_counter() - 6000.0)
    free = demo.DemoConfig(min_steps=20, steps=100, budget_s=None)
    step = unbudgeted.training_step(free, plan(free, busy, 1.0))
    assert not any(step(k, {"loss": 1.0}) for k in range(1, 100))


def test_a_trainer_stopped_by_on_step_checkpoints_that_step(tmp_path: Path) -> None:
    from inference.shards import make_synthetic_shards
    from inference.train import TrainConfig, Trainer, latest_checkpoint, read_checkpoint

    data = make_synthetic_shards(tmp_path / "data", n_subjects=1, n_frames=60, seed=0)
    cfg = TrainConfig(data_dir=data, out_dir=tmp_path / "run", steps=50, batch_size=2,
                      num_threads=1, log_every=10, progress=False)  # fmt: skip
    seen: list[int] = []
    result = Trainer(cfg).run(on_step=lambda k, row: seen.append(k) or k == 3)
    assert seen == [1, 2, 3] and result.steps == 3
    ckpt = latest_checkpoint(cfg.out_dir)
    assert ckpt == result.checkpoint and read_checkpoint(ckpt)[1]["step"] == 3
    assert result.history[-1]["step"] == 3.0


def test_the_live_score_is_against_the_truth_by_sequence_number(tmp_path: Path) -> None:
    from fitting.arkit import INDEX

    rng = np.random.default_rng(0)
    truth = rng.uniform(0, 0.5, (40, 52)).astype(np.float32)
    seq = np.arange(100, 140)
    take = tmp_path / "take0.mcap"
    np.savez(tmp_path / "take0.truth.npz", rgb_seq=seq, blendshapes=truth)
    j = INDEX["jawOpen"]

    class Frame:
        def __init__(self, s: int, bs: np.ndarray) -> None:
            self.seq, self.blendshapes = s, bs

    # frames out of order and one the truth does not have: matched by seq, not by position
    frames = [Frame(int(s), truth[i] + 0.1) for i, s in enumerate(seq)][::-1]
    frames.append(Frame(999, np.ones(52)))
    a = demo.live_accuracy(frames, take)
    assert a.frames == 40
    assert a.jaw_mae == pytest.approx(0.1, abs=1e-6) and a.jaw_r == pytest.approx(1.0)
    assert a.speech_mae == pytest.approx(0.1, abs=1e-6)
    assert a.zero_jaw_mae == pytest.approx(float(truth[:, j].mean()), abs=1e-6)
    # a still output has no correlation
    still = demo.live_accuracy([Frame(int(s), np.zeros(52)) for s in seq], take)
    assert np.isnan(still.jaw_r) and still.jaw_mae == pytest.approx(still.zero_jaw_mae)


def test_the_cli_budget_and_steps_flags(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    seen: list[demo.DemoConfig] = []
    monkeypatch.setattr(demo, "run_demo", seen.append)
    out = str(tmp_path / "d")
    assert main(["demo", "--out", out, "--no-preview"]) == 0
    assert main(["demo", "--out", out, "--no-preview", "--budget", "15"]) == 0
    assert main(["demo", "--out", out, "--no-preview", "--budget", "0"]) == 0
    assert main(["demo", "--out", out, "--no-preview", "--steps", "40"]) == 0
    assert main(["demo", "--out", out, "--no-preview", "--quick"]) == 0
    assert [c.budget_s for c in seen] == [600.0, 900.0, None, None, None]
    assert (seen[3].steps, seen[3].min_steps) == (40, 40) and seen[4].steps == 30


def _two_session_truth(tmp_path: Path) -> tuple[Path, np.ndarray]:
    """A truth of 20 frames over two camera sessions whose sequence numbers collide."""
    rng = np.random.default_rng(1)
    truth = rng.uniform(0, 0.5, (20, 52)).astype(np.float32)
    session = np.repeat([0, 1], 10)
    device_seq = np.concatenate([np.arange(10), np.arange(10)])  # restarts after the reset
    take = tmp_path / "take0.mcap"
    np.savez(tmp_path / "take0.truth.npz", rgb_seq=np.arange(20), rgb_session=session,
             rgb_device_seq=device_seq, blendshapes=truth)  # fmt: skip
    return take, truth


def test_the_label_score_matches_frames_by_segment_and_sequence_number(tmp_path: Path) -> None:
    from fitting.labels import FrameLabel, LabelsWriter, labels_path

    take, truth = _two_session_truth(tmp_path)
    w = LabelsWriter(labels_path(take), {"source": "test"})
    for i in range(20):  # each label is its own truth + 0.1, second session first
        k = (i + 10) % 20
        w.write(FrameLabel(t_host_ns=1_000 * (k + 1), rgb_seq=k % 10, rgb_segment=k // 10,
                           blendshapes=truth[k] + 0.1, head_pose=np.zeros(6),
                           landmarks_px=np.zeros((68, 2)), trusted=True, source="test"))  # fmt: skip
    w.close()
    a = demo.label_accuracy([take])
    assert (a.frames, a.trusted) == (20, 20)
    # by sequence number alone half the labels would meet the other session's truth
    assert a.mae == pytest.approx(0.1, abs=1e-6) and a.jaw_mae == pytest.approx(0.1, abs=1e-6)


def test_the_live_score_refuses_a_take_with_a_camera_reset(tmp_path: Path) -> None:
    from inference.dataset import DatasetError

    take, truth = _two_session_truth(tmp_path)

    class Frame:
        def __init__(self, s: int, bs: np.ndarray) -> None:
            self.seq, self.blendshapes = s, bs

    with pytest.raises(DatasetError, match="2 camera sessions"):
        demo.live_accuracy([Frame(i, truth[i]) for i in range(10)], take)


def test_a_rig_built_before_the_label_map_is_built_again() -> None:
    """The demo keeps a subject's rig while its enroll key matches; a key written by a demo
    before personalization step 6 (no ``rig_steps``) does not match today's."""
    cfg = demo.DemoConfig(progress=False)
    key = cfg.enroll_key()
    old = {k: v for k, v in key.items() if k != "rig_steps"}
    assert key["rig_steps"] == 6
    assert json.dumps(old, sort_keys=True) != json.dumps(key, sort_keys=True)
