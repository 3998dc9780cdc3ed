"""`avrig demo` checks what fails late before its long work, and never destroys an earlier
result before the new one exists."""

from __future__ import annotations

import socket
from pathlib import Path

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
    from avrig.demo_budget import Calibration, estimate_s

    cfg = demo.DemoConfig(progress=False)
    quiet = Calibration({1: 0.8, 2: 0.45}, 0.0233, 0.0240, load=0.2, cores=2)
    # one competing CPU-bound process: two threads wait on each other at every barrier
    busy = Calibration({1: 0.9, 2: 2.5}, 0.0233, 0.0466, load=2.0, cores=2)
    assert quiet.threads == 2 and busy.threads == 1
    q, b = estimate_s(cfg, quiet), estimate_s(cfg, busy)
    assert q["train"] == pytest.approx(400 * 0.45) and b["train"] == pytest.approx(400 * 0.9)
    frames = (2 * 2 * 12.0 + 10.0) * 30.0
    assert q["record"] == pytest.approx(frames * 0.0240)
    # at the reference's core speed, quiet, the unmeasured steps are the reference's own
    assert q["enroll"] == pytest.approx(106.0, rel=0.01) and q["label"] == pytest.approx(29.0)
    # a second process on two cores: the two worker processes get 2/3 of a core each
    assert b["enroll"] == pytest.approx(106.0 * 1.5, rel=0.01)
    assert b["replay"] == q["replay"] == 10.0
