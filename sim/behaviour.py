"""Non-speech behaviour of a synthetic subject: blinks, brows, gaze and head motion.

Everything is a pure function of time drawn once from a seed: the events of a whole take
(blink times, brow raises, fixations, the head's sinusoids) are sampled when a
:class:`Behaviour` is built, and evaluating at any array of times reads them, with no
per-frame state. So two renders of the same seed agree bit for bit, whatever the frame rate.

Controls written: eyes 0-13 and brows 41-45 (the paper's video-only ``x_v``); nose 49-50
stay 0. Head pose follows the architecture's contract: ``rx ry rz`` axis-angle radians and
``tx ty tz`` millimetres of the head in the RGB camera frame (x right, y down, z forward).
The rig's head frame has the face pointing to -z, so the identity rotation faces the camera.

An enrollment take performs a script it is given (``SimConfig.enrollment``, set from the
production protocol in ``fitting.enrollment`` by the CLI wiring; the sim never reads the
protocol itself): held expressions while the head turns slowly, performed as a person does
(:func:`perform_enrollment`: a late start, under- and overshoot, co-activation, drift and
tremor).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from capture.errors import ConfigError
from fitting.arkit import INDEX, N_BLENDSHAPES
from sim.config import ScriptStep

_DEG = np.pi / 180.0
_SACCADE_S = 0.045  # a 10-20 degree saccade lasts about 40-50 ms


@dataclass(frozen=True)
class BehaviourConfig:
    """Parameters of the non-speech behaviour (defaults: a calm, attentive speaker).

    Blinks are a Poisson process (with a refractory gap) whose mean interval is drawn per
    seed from ``blink_interval_s``; each blink lasts a value drawn from ``blink_duration_s``.
    Brow events (raises and frowns) come every ``brow_interval_s`` on average, and with
    probability ``brow_emphasis_p`` at each emphasis time given by the speech. Gaze fixates
    for ``fixation_s`` on average, within ``gaze_range_deg`` of the camera. The head's
    rotation is a sum of low-frequency sinusoids with the given peak amplitudes per axis
    (yaw, pitch, roll), around a mean pose drawn within ``mean_rotation_deg`` (L1 over the
    three angles); the rotation angle then passes a smooth limiter
    ``L * tanh(angle / L)`` with ``L = max_rotation_deg``, so the bound holds always.
    """

    blink_interval_s: tuple[float, float] = (3.0, 5.0)
    blink_duration_s: tuple[float, float] = (0.15, 0.25)
    blink_refractory_s: float = 0.8
    brow_interval_s: float = 7.0
    brow_emphasis_p: float = 0.4
    fixation_s: float = 1.2
    gaze_range_deg: tuple[float, float] = (12.0, 8.0)
    rotation_amplitude_deg: tuple[float, float, float] = (13.0, 8.0, 4.0)
    mean_rotation_deg: float = 3.0
    max_rotation_deg: float = 20.0
    translation_amplitude_mm: tuple[float, float, float] = (20.0, 15.0, 30.0)
    mean_distance_mm: float = 600.0
    mean_offset_mm: float = 15.0
    head_band_hz: tuple[float, float] = (0.04, 0.5)

    def __post_init__(self) -> None:
        lo, hi = self.blink_interval_s
        if not 0.5 <= lo <= hi <= 30.0:
            raise ConfigError(f"blink_interval_s={self.blink_interval_s}.", hint="Use e.g. (3, 5).")
        lo, hi = self.blink_duration_s
        if not 0.05 <= lo <= hi <= 0.6:
            raise ConfigError(
                f"blink_duration_s={self.blink_duration_s}.", hint="Use e.g. (0.15, 0.25)."
            )
        if self.blink_refractory_s >= self.blink_interval_s[0]:
            raise ConfigError(
                "blink_refractory_s must be below the shortest mean blink interval.",
                hint="Use e.g. 0.8 s.",
            )
        if self.brow_interval_s <= 0 or self.fixation_s <= 0.2:
            raise ConfigError(
                "brow_interval_s must be > 0 and fixation_s > 0.2.", hint="Use the defaults."
            )
        if not 0.0 <= self.brow_emphasis_p <= 1.0:
            raise ConfigError(f"brow_emphasis_p={self.brow_emphasis_p}.", hint="Use [0, 1].")
        if min(self.rotation_amplitude_deg) < 0 or not 0 < self.max_rotation_deg <= 45:
            raise ConfigError(
                f"rotation_amplitude_deg={self.rotation_amplitude_deg}, max_rotation_deg="
                f"{self.max_rotation_deg}.",
                hint="Use amplitudes >= 0 and a bound of at most 45 deg (default 20).",
            )
        if self.mean_distance_mm < 200.0:
            raise ConfigError(
                f"mean_distance_mm={self.mean_distance_mm} is closer than the camera's range.",
                hint="Use about 600 mm.",
            )
        lo, hi = self.head_band_hz
        if not 0.0 < lo < hi <= 2.0:
            raise ConfigError(f"head_band_hz={self.head_band_hz}.", hint="Use e.g. (0.04, 0.5).")


def _bump(t: np.ndarray, t0: np.ndarray, rise_s: np.ndarray, hold_s: np.ndarray,
          fall_s: np.ndarray) -> np.ndarray:  # fmt: skip
    """Raised-cosine rise, hold at 1, raised-cosine fall; (N,) x (E,) -> (N, E)."""
    u = t[:, None] - t0[None, :]
    rise = 0.5 - 0.5 * np.cos(np.pi * np.clip(u / rise_s, 0.0, 1.0))
    fall = 0.5 + 0.5 * np.cos(np.pi * np.clip((u - rise_s - hold_s) / fall_s, 0.0, 1.0))
    return np.where(u < rise_s, rise, fall)


def _sum_envelopes(
    t: np.ndarray, t0: np.ndarray, rise_s: np.ndarray, hold_s: np.ndarray,
    fall_s: np.ndarray, amp: np.ndarray, combine: str = "max",
) -> np.ndarray:  # fmt: skip
    """Envelope of many events at times ``t``, evaluated only near each event (chunked)."""
    out = np.zeros(len(t))
    if len(t0) == 0:
        return out
    end = t0 + rise_s + hold_s + fall_s
    order = np.argsort(t0)
    t0, rise_s, hold_s, fall_s, amp, end = (
        a[order] for a in (t0, rise_s, hold_s, fall_s, amp, end)
    )
    longest = float(np.max(end - t0))
    for lo in range(0, len(t), 4096):
        tc = t[lo : lo + 4096]
        a = np.searchsorted(t0, tc.min() - longest, side="left")
        b = np.searchsorted(t0, tc.max(), side="right")
        if b <= a:
            continue
        v = _bump(tc, t0[a:b], rise_s[a:b], hold_s[a:b], fall_s[a:b]) * amp[a:b]
        out[lo : lo + 4096] = v.max(axis=1) if combine == "max" else v.sum(axis=1)
    return out


class Behaviour:
    """A subject's non-speech behaviour over ``[0, duration_s]``, drawn from ``seed``.

    ``emphasis_times_s`` (e.g. the stressed vowels of the speech) make some brow raises
    coincide with speech, as speakers do. Outside ``[0, duration_s]`` the face is still
    defined (blinks and brows stop; gaze and head keep their smooth motion).
    """

    def __init__(
        self,
        seed: int,
        duration_s: float,
        config: BehaviourConfig | None = None,
        emphasis_times_s: np.ndarray | None = None,
    ) -> None:
        if duration_s <= 0:
            raise ConfigError(f"duration_s={duration_s} must be positive.", hint="Use e.g. 60.")
        self.seed = seed
        self.duration_s = float(duration_s)
        self.config = cfg = config or BehaviourConfig()
        rng = np.random.default_rng([seed, 0xB1E4])
        # Blinks: Poisson with a refractory gap (intervals = refractory + exponential).
        self.blink_interval_s = float(rng.uniform(*cfg.blink_interval_s))
        scale = self.blink_interval_s - cfg.blink_refractory_s
        n_max = int(self.duration_s / cfg.blink_refractory_s) + 2
        gaps = cfg.blink_refractory_s + rng.exponential(scale, n_max)
        times = rng.uniform(0.0, self.blink_interval_s) + np.cumsum(gaps) - gaps[0]
        self.blink_t0_s = times[times < self.duration_s]
        self.blink_dur_s = rng.uniform(*cfg.blink_duration_s, len(self.blink_t0_s))
        # Brows: spontaneous events plus some at the speech's emphasis times.
        n_sp = rng.poisson(self.duration_s / cfg.brow_interval_s)
        spont = np.sort(rng.uniform(0.0, self.duration_s, n_sp))
        emph = np.asarray(emphasis_times_s if emphasis_times_s is not None else [], float)
        emph = emph[(emph >= 0) & (emph < self.duration_s)]
        emph = emph[rng.random(len(emph)) < cfg.brow_emphasis_p] - 0.1  # brows lead a little
        self.brow_t0_s = np.concatenate([spont, emph])
        n_b = len(self.brow_t0_s)
        self.brow_raise = np.concatenate([rng.random(n_sp) < 0.7, np.ones(len(emph), bool)])
        self.brow_amp = rng.uniform(0.25, 0.8, n_b)
        self.brow_rise_s = rng.uniform(0.12, 0.3, n_b)
        self.brow_hold_s = rng.uniform(0.2, 1.2, n_b)
        self.brow_fall_s = rng.uniform(0.25, 0.6, n_b)
        # Gaze: fixations near the camera (0, 0), each with a saccade into it.
        n_fix = int(self.duration_s / (0.4 * cfg.fixation_s)) + 2
        fix = np.maximum(rng.exponential(cfg.fixation_s, n_fix), 0.25)
        self.fixation_t0_s = np.concatenate([[-1e9], np.cumsum(fix)[:-1]])
        at_camera = rng.random(n_fix) < 0.5
        yaw = rng.normal(0.0, cfg.gaze_range_deg[0] / 2, n_fix) * ~at_camera
        pitch = rng.normal(0.0, cfg.gaze_range_deg[1] / 2, n_fix) * ~at_camera
        self.fixation_deg = np.stack(
            [np.clip(yaw, -cfg.gaze_range_deg[0], cfg.gaze_range_deg[0]),
             np.clip(pitch, -cfg.gaze_range_deg[1], cfg.gaze_range_deg[1])], axis=1,
        )  # fmt: skip
        # Head: per axis, 4 sinusoids with log-uniform frequencies in the band, amplitudes
        # summing to the axis's peak (so the bound is a bound, not a typical value).
        lo_hz, hi_hz = cfg.head_band_hz
        self.head_freq_hz = np.exp(rng.uniform(np.log(lo_hz), np.log(hi_hz), (6, 4)))
        self.head_phase = rng.uniform(0.0, 2 * np.pi, (6, 4))
        w = rng.dirichlet(np.ones(4), 6) * rng.uniform(0.6, 1.0, (6, 1))
        peaks = np.array([*cfg.rotation_amplitude_deg, *cfg.translation_amplitude_mm])
        self.head_amp = w * peaks[:, None]
        direction = rng.normal(size=3)
        direction /= np.abs(direction).sum()
        self.mean_rotation_deg = direction * rng.uniform(0.0, cfg.mean_rotation_deg)
        offset = rng.normal(0.0, cfg.mean_offset_mm / 2, 3).clip(
            -cfg.mean_offset_mm, cfg.mean_offset_mm
        )
        self.mean_translation_mm = np.array([0.0, 0.0, cfg.mean_distance_mm]) + offset

    # --- blendshapes -------------------------------------------------------------------
    def blink(self, t_s: np.ndarray) -> np.ndarray:
        """Eye closure in [0, 1]: fast close (35%), slower open (65%), both eyes together."""
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        d = self.blink_dur_s
        return _sum_envelopes(t, self.blink_t0_s, 0.35 * d, 0.0 * d, 0.65 * d, np.ones_like(d))

    def gaze_deg(self, t_s: np.ndarray) -> np.ndarray:
        """Eye-in-head direction ``(N, 2)``: yaw (+ = subject's left), pitch (+ = up)."""
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        k = np.clip(np.searchsorted(self.fixation_t0_s, t, side="right") - 1, 0, None)
        prev = np.maximum(k - 1, 0)
        u = np.clip((t - self.fixation_t0_s[k]) / _SACCADE_S, 0.0, 1.0)
        s = u * u * (3 - 2 * u)  # smoothstep: a short, smooth saccade
        fix = self.fixation_deg
        return fix[prev] + s[:, None] * (fix[k] - fix[prev])

    def blendshapes(self, t_s: np.ndarray) -> np.ndarray:
        """``(N, 52)`` float32: eyes and brows (nose 0; speech controls 0)."""
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        out = np.zeros((len(t), N_BLENDSHAPES))
        blink = self.blink(t)
        gaze = self.gaze_deg(t)
        h = np.clip(gaze[:, 0] / 30.0, -1.0, 1.0)  # full eyeLook at 30 deg sideways
        v = np.clip(gaze[:, 1] / 25.0, -1.0, 1.0)
        left, right = np.maximum(h, 0.0), np.maximum(-h, 0.0)
        out[:, INDEX["eyeLookOutLeft"]] = left
        out[:, INDEX["eyeLookInRight"]] = left
        out[:, INDEX["eyeLookInLeft"]] = right
        out[:, INDEX["eyeLookOutRight"]] = right
        for side in ("Left", "Right"):
            out[:, INDEX["eyeBlink" + side]] = blink
            out[:, INDEX["eyeLookUp" + side]] = np.maximum(v, 0.0) * (1 - blink)
            # Lids follow a downward gaze, and eyes roll down a little in a blink.
            out[:, INDEX["eyeLookDown" + side]] = np.maximum(-v, 0.0) + 0.15 * blink
        up, down = self._brow_envelope(t, self.brow_raise), self._brow_envelope(t, ~self.brow_raise)
        out[:, INDEX["browInnerUp"]] = up
        for side in ("Left", "Right"):
            out[:, INDEX["browOuterUp" + side]] = 0.8 * up
            out[:, INDEX["eyeWide" + side]] = 0.3 * up * (1 - blink)
            out[:, INDEX["browDown" + side]] = down
            out[:, INDEX["eyeSquint" + side]] = 0.3 * down
        return np.clip(out, 0.0, 1.0).astype(np.float32)

    def _brow_envelope(self, t: np.ndarray, mask: np.ndarray) -> np.ndarray:
        return _sum_envelopes(
            t, self.brow_t0_s[mask], self.brow_rise_s[mask], self.brow_hold_s[mask],
            self.brow_fall_s[mask], self.brow_amp[mask],
        )  # fmt: skip

    # --- head --------------------------------------------------------------------------
    def head_euler_deg(self, t_s: np.ndarray) -> np.ndarray:
        """``(N, 3)`` yaw (about camera y), pitch (about x), roll (about z), degrees, before
        the limiter of :meth:`head_pose`."""
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        phase = 2 * np.pi * t[:, None, None] * self.head_freq_hz[None, :3] + self.head_phase[:3]
        return (self.head_amp[None, :3] * np.sin(phase)).sum(axis=2) + self.mean_rotation_deg

    def head_pose(self, t_s: np.ndarray) -> np.ndarray:
        """``(N, 6)`` float64: ``rx ry rz`` (axis-angle, rad) and ``tx ty tz`` (mm)."""
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        phase = 2 * np.pi * t[:, None, None] * self.head_freq_hz[None, 3:] + self.head_phase[3:]
        trans = (self.head_amp[None, 3:] * np.sin(phase)).sum(axis=2) + self.mean_translation_mm
        rotvec = euler_to_rotvec(self.head_euler_deg(t))
        limit = self.config.max_rotation_deg * _DEG
        angle = np.linalg.norm(rotvec, axis=1, keepdims=True)
        scale = np.where(angle > 0, limit * np.tanh(angle / limit) / np.maximum(angle, 1e-12), 1.0)
        return np.concatenate([rotvec * scale, trans], axis=1)


def euler_to_rotvec(yaw_pitch_roll_deg: np.ndarray) -> np.ndarray:
    """Head rotation R = Ry(yaw) Rx(pitch) Rz(roll) in camera axes, as axis-angle (rad)."""
    from scipy.spatial.transform import Rotation

    ypr = np.asarray(yaw_pitch_roll_deg, dtype=np.float64).reshape(-1, 3)
    return Rotation.from_euler("YXZ", ypr, degrees=True).as_rotvec()


# --- enrollment ----------------------------------------------------------------------------


def _pair(stem: str, value: float) -> dict[str, float]:
    return {f"{stem}Left": value, f"{stem}Right": value}


@dataclass(frozen=True)
class EnrollmentBehaviour:
    """How the synthetic subject performs a prompted hold, as a person does.

    ``reaction_s``: the late start after the prompt (drawn per hold); ``gain_sd``: under- and
    overshoot, the std of the log of the hold's overall intensity (each control also
    varies by ``gain_sd / 2``); ``coactivation`` scales the muscles that come along
    (:data:`COACTIVATION`: a wide smile lifts the cheeks); ``drift`` is the std of the
    intensity's change over a hold (relative); ``tremor`` the amplitude (weight units) of a
    4-9 Hz tremor on the held controls.
    """

    reaction_s: tuple[float, float] = (0.25, 0.7)
    gain_sd: float = 0.15
    coactivation: float = 1.0
    drift: float = 0.1
    tremor: float = 0.02

    def __post_init__(self) -> None:
        lo, hi = self.reaction_s
        ok = (0.0 <= lo <= hi <= 2.0 and 0 <= self.gain_sd <= 0.5 and 0 <= self.coactivation <= 2
              and 0 <= self.drift <= 0.5 and 0 <= self.tremor <= 0.1)  # fmt: skip
        if not ok:
            raise ConfigError(
                f"EnrollmentBehaviour {self}.",
                hint="Use reaction 0..2 s, gain_sd 0..0.5, coactivation 0..2, drift 0..0.5, "
                "tremor 0..0.1.",
            )


# A prompted control brings others with it (fraction of the prompted weight).
COACTIVATION: dict[str, dict[str, float]] = {
    "mouthSmile": {"cheekSquint": 0.4, "eyeSquint": 0.2, "mouthDimple": 0.2},
    "jawOpen": {"mouthLowerDown": 0.2, "browInnerUp": 0.08},
    "mouthPucker": {"mouthFunnel": 0.25, "jawForward": 0.1},
    "mouthFunnel": {"mouthPucker": 0.2},
    "browInnerUp": {"eyeWide": 0.3},
    "browOuterUp": {"eyeWide": 0.2},
    "browDown": {"eyeSquint": 0.3, "noseSneer": 0.15},
    "mouthStretch": {"mouthSmile": 0.15, "mouthLowerDown": 0.1},
    "eyeBlink": {"cheekSquint": 0.1},
    "cheekPuff": {"mouthPress": 0.2},
    "mouthPress": {"mouthRollLower": 0.15, "mouthRollUpper": 0.15},
    "mouthFrown": {"mouthShrugLower": 0.3, "browInnerUp": 0.1},
    "noseSneer": {"mouthUpperUp": 0.3, "browDown": 0.2, "cheekSquint": 0.2},
    "jawLeft": {"mouthLeft": 0.3},
    "jawRight": {"mouthRight": 0.3},
    "tongueOut": {"jawOpen": 0.1},
}


def _stem(name: str) -> tuple[str, str]:
    for side in ("Left", "Right"):
        if name.endswith(side):
            return name[: -len(side)], side
    return name, ""


def _with_coactivation(weights: dict[str, float], scale: float) -> dict[str, float]:
    out = dict(weights)
    for name, value in weights.items():
        stem, side = _stem(name)
        for other, frac in COACTIVATION.get(stem, {}).items():
            names = [other + side] if other + side in INDEX else (
                [other] if other in INDEX else [other + "Left", other + "Right"])  # fmt: skip
            for o in names:
                if o not in weights:  # what was prompted stays the subject's own effort
                    out[o] = max(out.get(o, 0.0), scale * frac * value)
    return out


@dataclass(frozen=True)
class PerformedHold:
    """One prompted hold as performed: the face's actual weights and timing (performance s).

    It ramps in from ``start_s`` over ``ramp_in_s``, holds until ``release_s`` (its intensity
    drifting linearly by ``drift`` over the hold, with a tremor), ramps out over
    ``ramp_out_s``. ``weights`` include under/overshoot and co-activation.
    """

    name: str
    prompted: dict[str, float]
    weights: dict[str, float]
    start_s: float
    ramp_in_s: float
    release_s: float
    ramp_out_s: float
    drift: float
    tremor_hz: tuple[float, float]
    tremor_phase: tuple[float, float]
    tremor: float

    @property
    def end_s(self) -> float:
        return self.release_s + self.ramp_out_s


def perform_enrollment(
    steps: Sequence[ScriptStep], seed: int, how: EnrollmentBehaviour | None = None
) -> tuple[PerformedHold, ...]:
    """The holds of an enrollment script as the subject performs them (``say`` steps, spoken
    prompts, are the speech's; they are left out here)."""
    how = how or EnrollmentBehaviour()
    rng = np.random.default_rng([seed, 0xE2012])
    holds = []
    for st in steps:
        if st.say:
            continue
        prompted = dict(st.weights)
        gain = float(np.exp(how.gain_sd * rng.standard_normal()))
        w = _with_coactivation(prompted, how.coactivation)
        w = {k: float(np.clip(v * gain * np.exp(0.5 * how.gain_sd * rng.standard_normal()), 0, 1))
             for k, v in w.items()}  # fmt: skip
        start = st.start_s + float(rng.uniform(*how.reaction_s))
        ramp_in = st.ramp_s * float(rng.uniform(0.7, 1.6))
        release = max(st.end_s - st.ramp_s + float(rng.uniform(0.0, 0.3)), start + ramp_in)
        holds.append(PerformedHold(
            st.name, prompted, w, start, ramp_in, release, st.ramp_s * float(rng.uniform(0.7, 1.3)),
            float(how.drift * rng.standard_normal()),
            (float(rng.uniform(4, 9)), float(rng.uniform(4, 9))),
            (float(rng.uniform(0, 2 * np.pi)), float(rng.uniform(0, 2 * np.pi))), how.tremor,
        ))  # fmt: skip
    return tuple(holds)


def enrollment_blendshapes(holds: Sequence[PerformedHold], t_s: np.ndarray) -> np.ndarray:
    """``(N, 52)`` float32: the performed holds with raised-cosine ramps, drift and tremor."""
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    out = np.zeros((len(t), N_BLENDSHAPES))
    for h in holds:
        if not h.weights:
            continue
        hold_s = h.release_s - h.start_s - h.ramp_in_s
        env = _bump(t, np.array([h.start_s]), np.array([h.ramp_in_s]), np.array([hold_s]),
                    np.array([h.ramp_out_s]))[:, 0]  # fmt: skip
        u = np.clip((t - h.start_s - h.ramp_in_s) / max(hold_s, 1e-6), 0.0, 1.0)
        level = env * (1.0 + h.drift * (u - 0.5))
        shake = h.tremor * env * sum(
            np.sin(2 * np.pi * f * t + ph) for f, ph in zip(h.tremor_hz, h.tremor_phase, strict=True)
        ) / 2.0  # fmt: skip
        for name, value in h.weights.items():
            i = INDEX[name]
            out[:, i] = np.maximum(out[:, i], value * level + shake * (value > 0.05))
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def enrollment_truth(holds: Sequence[PerformedHold]) -> np.ndarray:
    """What was really performed, per hold: name, start_s, hold_start_s, release_s, end_s,
    and the weights (52) at the hold's middle, before tremor."""
    rows = []
    for h in holds:
        w = np.zeros(N_BLENDSHAPES)
        for name, value in h.weights.items():
            w[INDEX[name]] = value
        rows.append((h.name, h.start_s, h.start_s + h.ramp_in_s, h.release_s, h.end_s, w))
    return np.array(rows, dtype=[("name", "U16"), ("start_s", "f8"), ("hold_start_s", "f8"),
                                 ("release_s", "f8"), ("end_s", "f8"), ("weights", "f4", (N_BLENDSHAPES,))])  # fmt: skip


def enrollment_head_pose(
    seed: int,
    t_s: np.ndarray,
    yaw_deg: float = 20.0,
    pitch_deg: float = 10.0,
    distance_mm: float = 600.0,
) -> np.ndarray:
    """``(N, 6)`` head pose of the enrollment take: slow yaw +-20 deg and pitch +-10 deg.

    Yaw sweeps with a 9-11 s period and pitch with a 6-8 s one (drawn from ``seed``), so
    every 2-3 s hold sees the face turned by at least about 10 degrees.
    """
    rng = np.random.default_rng([seed, 0x4EAD])
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    yaw_period, pitch_period = rng.uniform(9.0, 11.0), rng.uniform(6.0, 8.0)
    phase = rng.uniform(0, 2 * np.pi, 2)
    ypr = np.stack(
        [yaw_deg * np.sin(2 * np.pi * t / yaw_period + phase[0]),
         pitch_deg * np.sin(2 * np.pi * t / pitch_period + phase[1]),
         np.zeros_like(t)], axis=1,
    )  # fmt: skip
    trans = np.zeros((len(t), 3))
    trans[:, 2] = distance_mm
    return np.concatenate([euler_to_rotvec(ypr), trans], axis=1)


# --- expressions over speech, and silent mouth actions ----------------------------------------

# Expressions a speaker wears while talking; the sound does not reveal them (the mouth's
# speech shapes are added on top). Weights at full intensity.
EMOTIONS: dict[str, dict[str, float]] = {
    "happy": {**_pair("mouthSmile", 0.55), **_pair("cheekSquint", 0.35), **_pair("eyeSquint", 0.15),
              **_pair("mouthDimple", 0.2)},
    "sad": {**_pair("mouthFrown", 0.45), "browInnerUp": 0.45, "mouthShrugLower": 0.2},
    "angry": {**_pair("browDown", 0.55), **_pair("noseSneer", 0.15), **_pair("mouthPress", 0.2),
              **_pair("eyeSquint", 0.2)},
    "surprised": {"browInnerUp": 0.5, **_pair("browOuterUp", 0.5), **_pair("eyeWide", 0.4)},
    "disgusted": {**_pair("noseSneer", 0.45), **_pair("browDown", 0.25), "mouthShrugUpper": 0.25},
}  # fmt: skip

_MIN_ACTION_S, _MAX_ACTION_S = 0.4, 1.2
# Things mouths do without a sound, in the pauses between utterances.
MOUTH_ACTIONS: dict[str, dict[str, float]] = {
    "lip_press": {**_pair("mouthPress", 0.7), "mouthRollLower": 0.2, "mouthRollUpper": 0.2},
    "lip_bite": {"mouthRollLower": 0.7, **_pair("mouthUpperUp", 0.15), "jawOpen": 0.08},
    "pout": {"mouthPucker": 0.6, "mouthShrugLower": 0.4, "mouthShrugUpper": 0.2},
    "smile": {**_pair("mouthSmile", 0.5), **_pair("cheekSquint", 0.2)},
    "jaw_drop": {"jawOpen": 0.3, **_pair("mouthLowerDown", 0.15)},
    "swallow": {**_pair("mouthPress", 0.5), "mouthRollLower": 0.3, "mouthRollUpper": 0.3,
                "mouthShrugLower": 0.3},
}  # fmt: skip


@dataclass(frozen=True)
class LayerEvent:
    """One expression or mouth action: its kind, span (seconds, performance time), peak."""

    kind: str
    start_s: float
    end_s: float
    intensity: float
    asymmetry: float  # [-1, 1]: more on the subject's left (+) or right (-)


def _weights_vector(weights: dict[str, float], asymmetry: float) -> np.ndarray:
    v = np.zeros(N_BLENDSHAPES)
    for name, value in weights.items():
        side = (
            1.0 + asymmetry
            if name.endswith("Left")
            else 1.0 - asymmetry
            if name.endswith("Right")
            else 1.0
        )
        v[INDEX[name]] = value * side
    return v


class ExpressionLayer:
    """Expressions and silent mouth actions of a take, added to the speech controls.

    Built from the utterances' spans and the silences between them: each utterance wears an
    emotion with probability ``emotion_p`` (intensity drawn in ``emotion_intensity``, ramping
    in 0.2-0.5 s before the utterance and out 0.3-0.8 s after it); a pause with room for a
    silent mouth action (0.4-1.2 s, clear of the sound before it by 0.15 s and of the next
    onset's lead by 0.3 s) holds one with probability ``mouth_action_p``.
    """

    def __init__(
        self,
        seed: int,
        utterance_spans_s: list[tuple[float, float]],
        pauses_s: list[tuple[float, float]],
        emotion_p: float,
        emotion_intensity: tuple[float, float],
        mouth_action_p: float,
    ) -> None:
        rng = np.random.default_rng([seed, 0xE40])
        events: list[LayerEvent] = []
        kinds = sorted(EMOTIONS)
        for a, b in utterance_spans_s:
            if rng.random() >= emotion_p:
                continue
            lo, hi = emotion_intensity
            events.append(LayerEvent(
                str(rng.choice(kinds)), a - float(rng.uniform(0.2, 0.5)),
                b + float(rng.uniform(0.3, 0.8)), float(rng.uniform(lo, hi)),
                float(rng.uniform(-0.3, 0.3)),
            ))  # fmt: skip
        actions = sorted(MOUTH_ACTIONS)
        for a, b in pauses_s:
            a, b = a + 0.15, b - 0.3  # after the sound dies; before the next onset's lead
            if b - a < _MIN_ACTION_S or rng.random() >= mouth_action_p:
                continue
            dur = float(rng.uniform(_MIN_ACTION_S, min(_MAX_ACTION_S, b - a)))
            t0 = float(rng.uniform(a, b - dur))
            events.append(LayerEvent(str(rng.choice(actions)), t0, t0 + dur,
                                     float(rng.uniform(0.5, 1.0)), float(rng.uniform(-0.4, 0.4))))  # fmt: skip
        self.events = tuple(events)
        self._vectors = np.array(
            [_weights_vector({**EMOTIONS, **MOUTH_ACTIONS}[e.kind], e.asymmetry) * e.intensity
             for e in events]
        ).reshape(len(events), N_BLENDSHAPES)  # fmt: skip
        span = np.array([e.end_s - e.start_s for e in events])
        self._t0 = np.array([e.start_s for e in events])
        self._rise = (
            np.minimum(np.where(self._is_action(), 0.2, 0.4), 0.3 * span) if events else span
        )
        self._hold = span - 2 * self._rise

    def _is_action(self) -> np.ndarray:
        return np.array([e.kind in MOUTH_ACTIONS for e in self.events], dtype=bool)

    def blendshapes(self, t_s: np.ndarray) -> np.ndarray:
        """``(N, 52)`` float64: the sum of the events' weights, each under its envelope."""
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        out = np.zeros((len(t), N_BLENDSHAPES))
        if not self.events:
            return out
        for lo in range(0, len(t), 4096):
            tc = t[lo : lo + 4096]
            near = np.nonzero(
                (self._t0 < tc.max()) & (self._t0 + self._hold + 2 * self._rise > tc.min())
            )[0]
            if len(near) == 0:
                continue
            env = _bump(tc, self._t0[near], self._rise[near], self._hold[near], self._rise[near])
            out[lo : lo + 4096] = env @ self._vectors[near]
        return out

    def truth(self) -> np.ndarray:
        """The events as a structured array (kind, start_s, end_s, intensity, asymmetry)."""
        return np.array(
            [(e.kind, e.start_s, e.end_s, e.intensity, e.asymmetry) for e in self.events],
            dtype=[("kind", "U12"), ("start_s", "f8"), ("end_s", "f8"), ("intensity", "f8"),
                   ("asymmetry", "f8")],
        )  # fmt: skip
