"""The paper experiment's four checks on hand-made figures: each says yes, no or not measured
as the figures say, and a closure score cannot be gamed by closing the lips everywhere."""

from __future__ import annotations

from typing import Any

from inference.experiment_report import (
    balanced_closure,
    check_av_beats_video_only,
    check_causal,
    check_closure_score,
    check_energy_rises,
)


def _row(
    w: int = 0, t: int = 0, lo: int = 0, *, clean: tuple[int, int, int] = (0, 1, 0), **kw: Any
) -> dict[str, Any]:
    tally = lambda a, b, c: {"wins": a, "ties": b, "losses": c, "n": a + b + c}  # noqa: E731
    row: dict[str, Any] = {
        "vs_video_only": {"challenging": tally(w, t, lo), "clean": tally(*clean)},
        "lip_error_mean": {"challenging": kw.get("err", 0.03)},
        "closure_balanced": {"challenging": kw.get("closure", 0.0)},
    }
    if "energy" in kw:
        row["jaw_audio_only"] = {"energy_ratio": kw["energy"]}
    return row


BASE = {"closure_balanced": {"challenging": 0.1}, "lip_error_mean": {"challenging": 0.04}}


def test_av_beats_video_only_needs_wins_over_losses_on_challenging_and_no_worse_clean() -> None:
    rows = {"video-only": BASE, "av": _row(3, 1, 1), "av-drop0.4": _row(2, 0, 1, clean=(0, 2, 0))}
    assert check_av_beats_video_only(rows)["passed"] is True
    rows["av-drop0.4"] = _row(2, 0, 2)  # as many losses as wins
    res = check_av_beats_video_only(rows)
    assert res["passed"] is False and "av-drop0.4" in res["detail"]
    rows["av-drop0.4"] = _row(3, 0, 0, clean=(0, 0, 1))  # worse on clean
    assert check_av_beats_video_only(rows)["passed"] is False


def test_energy_ratio_must_rise_strictly_along_the_dropouts() -> None:
    rows = {
        "video-only": BASE,
        "av": _row(energy=0.30),
        "av-drop0.25": _row(energy=0.35),
        "av-drop0.4": _row(energy=0.40),
        "av-drop0.5": _row(energy=0.45),
    }
    assert check_energy_rises(rows)["passed"] is True
    rows["av-drop0.4"] = _row(energy=0.34)
    assert check_energy_rises(rows)["passed"] is False
    del rows["av-drop0.25"]  # three of the four points: not the claim
    partial = check_energy_rises(rows)
    assert partial["passed"] is None and partial["figures"]["av-drop0.5"] == 0.45


def test_causal_must_beat_video_only_and_trail_the_noncausal_one() -> None:
    rows = {
        "video-only": BASE,
        "av-drop0.4": _row(3, 0, 0, err=0.020),
        "av-causal-drop0.4": _row(2, 0, 1, err=0.025),
    }
    res = check_causal(rows)
    assert res["passed"] is True
    assert res["figures"]["av-causal-drop0.4"]["noncausal"] == "av-drop0.4"
    rows["av-causal-drop0.4"] = _row(2, 0, 1, err=0.015)  # better than non-causal: no trail
    assert check_causal(rows)["passed"] is False
    rows["av-causal-drop0.4"] = _row(0, 1, 2, err=0.03)  # loses to video-only
    assert check_causal(rows)["passed"] is False
    assert check_causal({"video-only": BASE, "av": _row()})["passed"] is None


def test_closure_score_is_the_best_av_system_against_the_threshold() -> None:
    rows = {"video-only": BASE, "av": _row(closure=0.5), "av-drop0.4": _row(closure=0.85)}
    res = check_closure_score(rows)
    assert res["passed"] is True and res["figures"]["best"] == "av-drop0.4"
    rows["av-drop0.4"] = _row(closure=0.79)
    assert check_closure_score(rows)["passed"] is False
    # closing the lips on every frame hits every closure and scores nothing
    assert balanced_closure({"hit_rate": 1.0, "false_closure_rate": 1.0}) == 0.0
