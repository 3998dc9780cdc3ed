"""Non-speech behaviour: blink rate and shape, head-motion bounds, gaze, brows, enrollment."""

from __future__ import annotations

import numpy as np
import pytest

from capture.errors import ConfigError
from fitting.arkit import INDEX, OTHER_INDICES, SPEECH_MASK
from sim.behaviour import (
    Behaviour,
    BehaviourConfig,
    enrollment_head_pose,
)

TEN_MIN_S = 600.0
FPS = 30.0


def _rising_edges(x: np.ndarray, level: float) -> np.ndarray:
    above = x > level
    return np.flatnonzero(above[1:] & ~above[:-1]) + 1


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_blinks_come_every_3_to_5_seconds_with_both_eyes(seed):
    b = Behaviour(seed, TEN_MIN_S)
    t = np.arange(0.0, TEN_MIN_S, 1 / FPS)
    w = b.blendshapes(t)
    n = len(_rising_edges(w[:, INDEX["eyeBlinkLeft"]], 0.5))
    interval_s = TEN_MIN_S / n
    print(f"seed {seed}: {n} blinks, one per {interval_s:.2f} s")
    assert 2.7 <= interval_s <= 5.5  # 3-5 s, with Poisson's spread over 10 minutes
    assert np.array_equal(w[:, INDEX["eyeBlinkLeft"]], w[:, INDEX["eyeBlinkRight"]])


def test_a_blink_lasts_150_to_250_ms_and_closes_fully():
    b = Behaviour(5, 120.0)
    t = np.arange(0.0, 120.0, 0.001)
    blink = b.blink(t)
    starts, ends = _rising_edges(blink, 1e-3), _rising_edges(-blink, -1e-3)
    n = min(len(starts), len(ends))
    durations_s = (ends[:n] - starts[:n]) * 0.001
    assert n >= 15 and np.all((durations_s > 0.14) & (durations_s < 0.26))
    assert blink.max() > 0.99


@pytest.mark.parametrize("seed", range(5))
def test_head_rotation_stays_below_20_degrees_and_translation_within_a_few_cm(seed):
    b = Behaviour(seed, TEN_MIN_S)
    t = np.arange(0.0, TEN_MIN_S, 1 / FPS)
    pose = b.head_pose(t)
    angle_deg = np.degrees(np.linalg.norm(pose[:, :3], axis=1))
    offset_mm = pose[:, 3:] - np.array([0.0, 0.0, 600.0])
    print(f"seed {seed}: max rotation {angle_deg.max():.1f} deg, max offset "
          f"{np.abs(offset_mm).max():.0f} mm")  # fmt: skip
    assert angle_deg.max() < 20.0 and angle_deg.max() > 3.0  # it moves, within bounds
    assert np.abs(offset_mm).max() < 60.0
    # Smooth: angular speed of a calm speaker, below 40 deg/s at every frame.
    speed = np.degrees(np.linalg.norm(np.diff(pose[:, :3], axis=0), axis=1)) * FPS
    assert speed.max() < 40.0


def test_the_rotation_bound_holds_even_for_wild_amplitudes():
    cfg = BehaviourConfig(rotation_amplitude_deg=(40.0, 30.0, 20.0), mean_rotation_deg=10.0)
    pose = Behaviour(3, 300.0, cfg).head_pose(np.arange(0.0, 300.0, 0.05))
    assert np.degrees(np.linalg.norm(pose[:, :3], axis=1)).max() < 20.0


def test_identity_rotation_faces_the_camera_at_600_mm_on_average():
    pose = Behaviour(9, TEN_MIN_S).head_pose(np.arange(0.0, TEN_MIN_S, 0.1))
    assert np.degrees(np.linalg.norm(pose[:, :3].mean(axis=0))) < 5.0
    assert abs(pose[:, 5].mean() - 600.0) < 20.0 and np.abs(pose[:, 3:5].mean(axis=0)).max() < 20


def test_behaviour_is_a_pure_function_of_seed_and_time():
    t = np.arange(0.0, 60.0, 1 / FPS)
    a, b = Behaviour(4, 60.0), Behaviour(4, 60.0)
    assert np.array_equal(a.blendshapes(t), b.blendshapes(t))
    assert np.array_equal(a.head_pose(t), b.head_pose(t))
    # no per-frame state: any subset, in any order, evaluates to the same values
    sub = np.random.default_rng(0).permutation(len(t))[:300]
    assert np.array_equal(a.blendshapes(t[sub]), a.blendshapes(t)[sub])
    assert not np.array_equal(Behaviour(5, 60.0).head_pose(t), a.head_pose(t))


def test_behaviour_writes_only_eyes_and_brows():
    w = Behaviour(2, 120.0).blendshapes(np.arange(0.0, 120.0, 0.05))
    assert np.all(w[:, SPEECH_MASK] == 0.0)
    moving = {i for i in OTHER_INDICES if w[:, i].max() > 0.05}
    names = ("eyeBlinkLeft", "eyeLookOutLeft", "eyeLookInLeft", "eyeLookUpLeft",
             "eyeLookDownLeft", "browInnerUp", "browDownLeft")  # fmt: skip
    assert {INDEX[n] for n in names} <= moving


def test_gaze_fixates_and_jumps_in_saccades():
    b = Behaviour(6, 120.0)
    t = np.arange(0.0, 120.0, 0.005)
    speed = np.linalg.norm(np.diff(b.gaze_deg(t), axis=0), axis=1) / 0.005
    still = np.mean(speed < 1.0)
    saccades = len(_rising_edges(speed, 50.0))
    assert still > 0.9  # fixations most of the time
    assert 120.0 / 4 < saccades < 120.0 / 0.3  # one every 0.3-4 s


def test_brow_raises_follow_speech_emphasis():
    emphasis = np.arange(5.0, 115.0, 10.0)
    cfg = BehaviourConfig(brow_emphasis_p=1.0, brow_interval_s=1e6)
    b = Behaviour(1, 120.0, cfg, emphasis_times_s=emphasis)
    up = b.blendshapes(emphasis + 0.2)[:, INDEX["browInnerUp"]]
    between = b.blendshapes(emphasis + 5.0)[:, INDEX["browInnerUp"]]
    assert np.all(up > 0.2) and np.all(between == 0.0)


def test_enrollment_head_turns_within_its_bounds():
    t_all = np.arange(0.0, 70.0, 0.05)
    pose = enrollment_head_pose(3, t_all)
    yaw, pitch = np.degrees(pose[:, 1]), np.degrees(pose[:, 0])
    assert yaw.max() > 18 and yaw.min() < -18 and pitch.max() > 8 and pitch.min() < -8
    assert np.degrees(np.linalg.norm(pose[:, :3], axis=1)).max() <= 22.5
    from fitting.enrollment import enrollment_script

    for seg in enrollment_script():  # every hold of the protocol sees the head turn
        t = np.linspace(seg.hold_start_s, seg.hold_end_s, 50)
        turn = np.degrees(enrollment_head_pose(3, t)[:, :2])  # pitch, yaw
        # by yaw or by pitch (the last hold, jaw_small, meets seed 3's yaw at its extreme)
        assert np.ptp(turn, axis=0).max() > 5.0, seg.name


def test_bad_behaviour_config_is_a_config_error():
    with pytest.raises(ConfigError, match="blink_interval_s"):
        BehaviourConfig(blink_interval_s=(5.0, 3.0))
