"""`avrig record` on the simulator, end to end: accounting against the sim's own counts,
host times against the ground truth, and kill -9 in the middle of a recording."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import avrig.pipelines
from avrig.cli import main
from sync.session_reader import SessionReader, SessionTruncatedWarning

pytestmark = pytest.mark.sim
REPO = Path(__file__).resolve().parents[2]

SMALL = """\
seed = 3
pacing = "virtual"
duration_s = 30.0
[camera]
width = 160
height = 120
drop_rate = 0.02
jitter_ms = 2.0
drift_ppm = 250.0
[mic]
overflow_rate = 0.02
drift_ppm = -300.0
"""


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("speech-cache")


@pytest.fixture()
def sim_config(tmp_path: Path) -> Path:
    p = tmp_path / "small.toml"
    p.write_text(SMALL)
    return p


def test_record_from_the_sim_accounts_for_everything_the_sim_delivered(
    tmp_path: Path,
    sim_config: Path,
    cache: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    backends: list[Any] = []
    real_open = avrig.pipelines.open_backend

    def spy(*args: Any, **kw: Any) -> Any:
        backends.append(real_open(*args, **kw))
        return backends[-1]

    monkeypatch.setattr(avrig.pipelines, "open_backend", spy)
    out = tmp_path / "takes"
    rc = main(["record", "--backend", "sim", "--subject", "S01", "--take", "t1",
               "--seconds", "2", "--out", str(out), "--sim-config", str(sim_config),
               "--cache", str(cache)])  # fmt: skip
    printed = capsys.readouterr()
    assert rc == 0, printed.err
    take, truth_path = out / "S01" / "t1.mcap", out / "S01" / "t1.truth.npz"
    assert f"take: {take}" in printed.out and "complete" in printed.out
    assert re.search(r"rgb +\d+\.\d/s", printed.err)  # the status line (plain lines: no TTY)
    with SessionReader(take) as r:
        assert r.complete
        loss, clocks = r.info.loss, r.info.clocks
        rgb = [(rec.message.stamp.seq, rec.t_host_ns) for rec in r.messages(["/rgb"])]
        seqs = {
            topic[1:]: [rec.message.stamp.seq for rec in r.messages([topic])]
            for topic in ("/rgb", "/depth", "/audio")
        }
    sim = backends[0].counts()
    truth = np.load(truth_path)
    lost = {
        "rgb": np.flatnonzero(truth["rgb_dropped"]),
        "depth": np.flatnonzero(truth["depth_dropped"]),
        "audio": truth["audio_blocks_lost"],
    }
    for stream in ("rgb", "depth", "audio"):
        c = loss[stream]
        # received = written + dropped (with a reason), and received = what the sim delivered
        assert c["received"] == c["written"] + sum(c["dropped"].values()), (stream, c)
        assert c["received"] == sim[stream].delivered, (stream, c, sim[stream])
        assert c["written"] == len(seqs[stream])
        # what the sim lost in transport, between the first and last message recorded, shows
        # as missing sequence numbers (a loss after the last message cannot show)
        first, last = seqs[stream][0], seqs[stream][-1]
        inside = int(np.count_nonzero((lost[stream] > first) & (lost[stream] < last)))
        if stream == "audio":  # audio losses are counted on the sample timeline
            assert c["audio_missing_samples"] == 160 * inside, (c, inside)
            runs = np.count_nonzero(np.diff(lost["audio"][lost["audio"] > first]) != 1) + 1
            assert c["audio_overflows"] == c["seq_gaps"] == runs, (c, runs)
        else:
            assert c["seq_missing"] == inside, (stream, c, inside)
        assert sim[stream].dropped >= inside
    assert lost["rgb"].size > 0 and lost["audio"].size > 0  # the test has losses to find
    assert 1.8 <= (rgb[-1][1] - rgb[0][1]) / 1e9 <= 2.05
    # host times against the truth (drift 250 ppm, 2 ms jitter): the fitted clock, not arrivals
    seq = np.array([s for s, _ in rgb])
    t = np.array([h for _, h in rgb])
    assert not np.isin(seq, truth["rgb_seq"][truth["rgb_dropped"]]).any()
    err_ms = np.abs(t - truth["rgb_t_true_ns"][seq]) / 1e6
    assert np.percentile(err_ms, 99) < 2.0, np.percentile(err_ms, [50, 99])
    assert clocks["rgb"]["unit"] == "ns" and clocks["audio"]["unit"] == "sample"


def test_kill_9_mid_record_loses_at_most_a_second_and_the_take_opens(
    tmp_path: Path, sim_config: Path, cache: Path
) -> None:
    out = tmp_path / "takes"
    env = dict(os.environ, DEPTHAI_TELEMETRY="0", PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "avrig", "record", "--backend", "sim", "--subject", "S01",
         "--take", "k9", "--out", str(out), "--sim-config", str(sim_config),
         "--cache", str(cache), "--status-interval", "0.1"],
        cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    last_elapsed = 0.0
    deadline = time.monotonic() + 120
    try:
        assert proc.stderr is not None
        for line in proc.stderr:
            m = re.match(r"\s*(\d+\.\d) s ", line)
            if m:
                last_elapsed = float(m.group(1))
                if last_elapsed >= 2.5:
                    break
            assert time.monotonic() < deadline, "the recording did not get going"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == -signal.SIGKILL and last_elapsed >= 2.5
    take = out / "S01" / "k9.mcap"
    with pytest.warns(SessionTruncatedWarning), SessionReader(take) as r:
        assert not r.complete
        times = [rec.t_host_ns for rec in r.messages(["/rgb", "/audio"])]
        assert r.info.subject == "S01"
    kept_s = (max(times) - min(times)) / 1e9
    # the status line showed last_elapsed seconds written when the process was killed
    assert kept_s >= last_elapsed - 1.0, (kept_s, last_elapsed)
    assert main(["recover", str(take)]) == 0
    with SessionReader(take) as r:
        assert r.complete and r.summary().streams["/rgb"].count > 60
