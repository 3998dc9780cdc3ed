"""The peer comparison's scores: known inputs give known figures; the floor is flagged."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from fitting.arkit import INDEX, SPEECH_INDICES
from inference.peer_metrics import (
    MOVING_STD,
    TakeTruth,
    closure_frames,
    floor_flags,
    pearson,
    rank,
    score_pooled,
    score_take,
    verdict,
)

J, C = INDEX["jawOpen"], INDEX["mouthClose"]


def _frames(jaw: np.ndarray, close: np.ndarray | None = None) -> np.ndarray:
    w = np.zeros((len(jaw), 52))
    w[:, J] = jaw
    if close is not None:
        w[:, C] = close
    return w


def test_pearson_of_a_flat_prediction_is_zero_and_of_a_flat_truth_undefined() -> None:
    y = np.array([0.0, 0.2, 0.4, 0.1])
    assert pearson(2 * y + 1, y) == pytest.approx(1.0)
    assert pearson(-y, y) == pytest.approx(-1.0)
    assert pearson(np.zeros(4), y) == 0.0
    assert np.isnan(pearson(y, np.ones(4)))


def test_closure_frames_follow_each_phones_lead_and_need_the_true_lips_closed() -> None:
    times = np.arange(10) * 0.1  # frames at 0.0 .. 0.9 s
    phones = [(0.0, 0.3, "a"), (0.3, 0.5, "m"), (0.5, 1.0, "b")]
    leads = [0.0, 0.1, 0.0]  # /m/ shows 0.1 s before it is heard: frames 0.2 and 0.3
    jaw = np.full(10, 0.3)
    jaw[[2, 3, 6]] = 0.0  # lips closed at frames 2, 3 and 6
    got = closure_frames(_frames(jaw), times, phones, leads)
    # /b/ marks frames 5..9 but only frame 6 is truly closed; frame 4 (in /m/ unshifted) is not
    assert np.flatnonzero(got).tolist() == [2, 3, 6]
    assert not closure_frames(_frames(jaw), times, [], 0.0).any()


def test_closure_score_is_hits_minus_false_closures_and_zero_for_always_closed() -> None:
    # 4 closures, 6 open frames, and 2 closed at rest (no /p b m/): neither hits nor false
    jaw = np.array([0.0, 0.0, 0.0, 0.0, 0.4, 0.4, 0.4, 0.4, 0.4, 0.4, 0.0, 0.0])
    truth = TakeTruth(_frames(jaw), np.array([1, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0], bool))
    # closes 3 of 4 closures, and 1 of 6 open frames: 0.75 - 1/6
    p_jaw = np.array([0.0, 0.01, 0.0, 0.3, 0.0, 0.4, 0.4, 0.4, 0.4, 0.4, 0.0, 0.0])
    s = score_take(_frames(p_jaw), truth)
    assert (s.closure_frames, s.open_frames) == (4, 6)
    assert s.hit_rate == pytest.approx(0.75) and s.false_closure_rate == pytest.approx(1 / 6)
    assert s.closure_score == pytest.approx(0.75 - 1 / 6)
    # mouthClose closes the lips over an open jaw (the rig's rule): frame 3 then counts a hit
    p_close = np.zeros(12)
    p_close[3] = 0.29
    assert score_take(_frames(p_jaw, p_close), truth).hit_rate == pytest.approx(1.0)
    zeros = score_take(np.zeros((12, 52)), truth)
    assert zeros.hit_rate == 1.0 and zeros.false_closure_rate == 1.0 and zeros.closure_score == 0.0


def test_jaw_and_speech_scores_on_known_signals() -> None:
    rng = np.random.default_rng(0)
    n = 200
    y = np.zeros((n, 52))
    y[:, J] = 0.3 + 0.2 * np.sin(np.arange(n) / 5)
    moving = [k for k in SPEECH_INDICES if k != J][:3]
    for k in moving:
        y[:, k] = 0.2 + 0.1 * rng.standard_normal(n)
    y[:, SPEECH_INDICES[-1]] = 0.5 + MOVING_STD / 10 * rng.standard_normal(n)  # barely moves
    truth = TakeTruth(y, np.zeros(n, bool))
    p = y.copy()
    p[:, J] += 0.05  # an offset: r stays 1, MAE is the offset
    p[:, moving[0]] = 0.2 - (y[:, moving[0]] - 0.2)  # inverted: r -1
    s = score_take(p, truth)
    assert s.jaw_r == pytest.approx(1.0) and s.jaw_mae == pytest.approx(0.05)
    assert s.moving_controls == 4  # jaw + the three, not the still one
    assert s.speech_r == pytest.approx((1 + -1 + 1 + 1) / 4)


def test_pooled_r_removes_each_takes_mean() -> None:
    n = 50
    a = 0.2 + 0.1 * np.sin(np.arange(n) / 3)
    t1, t2 = TakeTruth(_frames(a), np.zeros(n, bool)), TakeTruth(_frames(a), np.zeros(n, bool))
    # the same motion in both takes, with a different offset per take: pooled r is still 1
    pooled = score_pooled([_frames(a + 0.3), _frames(a - 0.1)], [t1, t2])
    assert pooled.jaw_r == pytest.approx(1.0)
    assert pooled.frames == 2 * n
    assert pooled.jaw_mae == pytest.approx(0.2)
    with pytest.raises(ValueError):
        score_pooled([_frames(a)], [t1, t2])
    with pytest.raises(ValueError, match=r"\(N, 52\)"):
        score_take(np.zeros((n, 51)), t1)


def test_an_mae_the_floor_beats_is_flagged_and_not_ranked() -> None:
    n = 100
    y = np.zeros((n, 52))
    y[::10, J] = 0.5  # mostly at rest: a still face is close
    truth = TakeTruth(y, np.zeros(n, bool))
    noisy = y.copy()
    noisy[:, J] = y[:, J] + 0.08  # tracks every peak, always a little off
    good = y.copy()
    good[::10, J] = 0.45
    scores = {
        "a": score_take(noisy, truth),
        "b": score_take(good, truth),
        "zeros": score_take(np.zeros_like(y), truth),
    }
    assert scores["zeros"].jaw_mae == pytest.approx(0.05) and scores["a"].jaw_mae > 0.05
    flags = floor_flags(scores)
    assert flags == {"a": {"jaw_mae"}, "b": set(), "zeros": set()}
    ranked, why = rank(scores, "jaw_mae")
    assert ranked == ["b", "zeros"] and why is not None and "a: the floor" in why
    assert verdict(scores, "jaw_mae", "a", "b").startswith("jaw_mae: not ranked")
    # r is never floor-flagged; a (offset, r 1) ties b on it; the floor's flat r 0 ranks last
    ranked_r, _ = rank(scores, "jaw_r")
    assert ranked_r[-1] == "zeros"
    assert "b beats zeros by 1.000" in verdict(scores, "jaw_r", "b", "zeros")


def test_a_difference_within_the_tie_margin_is_a_tie() -> None:
    n = 60
    y = _frames(0.2 + 0.1 * np.sin(np.arange(n) / 4))
    truth = TakeTruth(y, np.zeros(n, bool))
    a, b = y.copy(), y.copy()
    a[:, J] += 0.010
    b[:, J] += 0.015
    scores = {"a": score_take(a, truth), "b": score_take(b, truth)}
    assert verdict(scores, "jaw_mae", "a", "b").startswith("jaw_mae: a beats b by 0.005")
    assert verdict(scores, "jaw_mae", "a", "b", tie_below=0.01).startswith("jaw_mae: tie")


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["--conditions", "foggy"], "--conditions 'foggy'"),
        (["--subject-seeds", "four"], "--subject-seeds 'four'"),
        (["--seconds", "0"], "--seconds > 0"),
    ],
)
def test_bench_peer_bad_input_is_one_line_with_the_fix(
    argv: list[str], says: str, tmp_path: Path
) -> None:
    spec = importlib.util.spec_from_file_location(
        "bench_peer", Path(__file__).resolve().parents[2] / "bench" / "bench_peer.py"
    )
    assert spec is not None and spec.loader is not None
    bench = importlib.util.module_from_spec(spec)
    sys.modules["bench_peer"] = bench
    spec.loader.exec_module(bench)
    model = tmp_path / "m.onnx"
    model.write_bytes(b"x")  # checked for existence before anything runs
    with pytest.raises(SystemExit) as e:
        bench.main(["--out", str(tmp_path / "o"), "--model", str(model), *argv])
    msg = str(e.value)
    assert msg.startswith("error: ") and says in msg and "\n" not in msg
    assert not (tmp_path / "o").exists()  # nothing recorded
