"""The enrollment protocol (fitting.enrollment) and the sim performing it as a person does:
late, inexact, with co-activation, drift and tremor; and the spoken "pa-ba-pa" calibration
whose bilabial releases the truth records."""

from __future__ import annotations

import itertools
import shutil

import numpy as np
import pytest

from avrig.commands.enroll import sim_script
from capture.errors import ConfigError
from fitting.arkit import INDEX
from fitting.enrollment import (
    CALIBRATION,
    ScriptTiming,
    enrollment_duration_s,
    enrollment_script,
    fit_window_s,
)
from sim.config import load_sim_config
from sim.performance import PerformanceConfig, build_performance
from sim.visemes import lips_closed

needs_festival = pytest.mark.skipif(
    shutil.which("festival") is None,
    reason="needs festival: sudo apt-get install festival festvox-kallpc16k festvox-us-slt-hts",
)


def test_script_holds_each_expression_then_asks_for_pa_ba_pa():
    script = enrollment_script()
    names = [s.name for s in script]
    assert names[0] == "neutral" and len(script) >= 13
    assert {"jaw_open", "smile", "pucker", "funnel", "brows_up", "frown", "eyes_closed",
            "cheek_puff", "lips_pressed", "mouth_stretch"} <= set(names)  # fmt: skip
    for a, b in itertools.pairwise(script):
        assert b.start_s >= a.end_s  # no overlap
    holds = [s for s in script if s.kind == "hold"]
    for seg in holds:
        assert seg.prompt and 2.0 <= seg.hold_end_s - seg.hold_start_s <= 3.0
        a, b = fit_window_s(seg)
        assert seg.start_s + 0.5 <= a < b <= seg.hold_end_s  # a person's reaction is left out
    cal = script[-1]
    assert cal.kind == CALIBRATION and "pa" in cal.say and fit_window_s(cal) is None
    assert enrollment_duration_s(script) > cal.end_s
    assert [s.start_s for s in enrollment_script(0)] == [s.start_s for s in script]


def test_bad_script_timing_is_a_config_error():
    with pytest.raises(ConfigError, match="unknown"):
        ScriptTiming(expressions=("neutral", "wink"))
    with pytest.raises(ConfigError, match="neutral"):
        ScriptTiming(expressions=("smile",))
    with pytest.raises(ConfigError, match="hold_s"):
        ScriptTiming(hold_s=(3.0, 2.0))


@pytest.fixture(scope="module")
def performed(tmp_path_factory):
    script = enrollment_script()
    cfg = load_sim_config(None, seed=2, kind="enrollment",
                          duration_s=enrollment_duration_s(script), enrollment=sim_script(script))  # fmt: skip
    return script, build_performance(PerformanceConfig.from_sim(cfg))


@needs_festival
def test_the_sim_holds_like_a_person(performed):
    script, perf = performed
    onsets, ratios, wobble = [], [], []
    for seg in (s for s in script if s.kind == "hold" and s.weights):
        main = max(seg.weights, key=seg.weights.get)
        i = INDEX[main]
        t = np.arange(seg.start_s - 0.2, seg.end_s + 0.2, 1 / 120)
        w = perf.blendshapes(t)[:, i].astype(np.float64)
        onsets.append(t[np.argmax(w > 0.1 * seg.weights[main])] - seg.start_s)
        mid = (t > seg.hold_start_s + 0.7) & (t < seg.hold_end_s - 0.2)
        ratios.append(np.median(w[mid]) / seg.weights[main])
        # residual after a straight line (the drift): the tremor
        fit = np.polyval(np.polyfit(t[mid], w[mid], 1), t[mid])
        wobble.append(np.std(w[mid] - fit))
    onsets, ratios = np.array(onsets), np.array(ratios)
    print(
        f"onsets {1000 * onsets.min():.0f}..{1000 * onsets.max():.0f} ms after the prompt; "
        f"held {ratios.min():.2f}..{ratios.max():.2f} of the prompt; tremor {np.median(wobble):.3f}"
    )
    assert np.all(onsets > 0.2) and np.ptp(onsets) > 0.1  # late, and not by a constant
    assert np.mean(np.abs(ratios - 1) > 0.03) > 0.5  # under- and overshoot
    assert ratios.min() > 0.4 and np.median(wobble) > 0.003
    # co-activation: a pucker brings the funnel, a smile the dimples, unprompted
    for name, other in (("pucker", "mouthFunnel"), ("smile", "mouthDimpleLeft")):
        seg = next(s for s in script if s.name == name)
        assert other not in seg.weights
        w = perf.blendshapes([0.5 * (seg.hold_start_s + seg.hold_end_s)])
        assert w[0, INDEX[other]] > 0.1, name


@needs_festival
def test_pa_ba_pa_is_spoken_with_releases_in_the_truth(performed):
    script, perf = performed
    cal = script[-1]
    a, b = round(cal.start_s * 16000), round(cal.end_s * 16000)
    assert np.abs(perf.audio[a:b].astype(float)).max() > 1000  # it is heard
    assert np.all(perf.audio[:a] == 0)  # and nothing else is
    rel = perf.bilabial_release_s()
    rel = rel[(rel > cal.start_s) & (rel < cal.end_s)]
    assert len(rel) >= 3  # pa, ba, pa
    for r in rel:
        closed = lips_closed(perf.blendshapes([r - 0.003, r + 0.003]))
        assert closed.tolist() == [True, False]
