"""Phones to visemes to the speech-related ARKit controls (jaw, mouth, cheek, tongue).

Pipeline, per evaluation time ``t`` (seconds from the phones' sample 0):

1. **Lead.** Lips move before the sound they shape: the mouth shape of a phone appears
   ``lead_ms`` before the phone in the audio. So the model is evaluated at ``t + lead``.
2. **Visemes.** Each Festival phone maps to one viseme class (:data:`PHONE_TO_VISEME`); each
   class has a target on every speech control and a dominance per control.
3. **Coarticulation** (Cohen & Massaro 1993, generalised): phone ``i`` exerts on control
   ``c`` a dominance ``D_ic(t) = alpha_ic * exp(-(d_i(t) / w_i)^2)``, where ``d_i`` is the
   distance from ``t`` to the phone's core (its middle ``plateau`` fraction; zero inside) and
   ``w_i`` its spread. A control is the dominance-weighted mean of the targets, with a weak
   neutral rest so that far from speech everything relaxes to 0. Phones that "don't care"
   about a control (a /k/ about lip rounding) have low dominance on it, so rounding spreads
   from /uw/ across the consonants around it, as in real speech.
4. **Closure.** Bilabials /p b m/ must close the lips however fast the speech: a closure
   signal is 1 over each bilabial's core and ramps over ``closure_ramp_ms`` outside it
   (raised cosine); it sets ``mouthClose = closure * jawOpen`` and scales the lip-parting
   controls (lower lip down, upper lip up, funnel, tongue) by ``1 - closure``.

The closure rule (the rig author's convention: ``mouthClose`` closes the lips over an open
jaw, and ``mouthClose == jawOpen`` means the lips touch): **lips are closed when
``jawOpen - mouthClose <= LIPS_CLOSED_GAP`` (0.02)**; see :func:`lips_closed`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from capture.errors import ConfigError
from fitting.arkit import BLENDSHAPE_NAMES, INDEX, N_BLENDSHAPES, SPEECH_MASK

LIPS_CLOSED_GAP = 0.02
_REST_DOMINANCE = 1e-3  # the neutral pull that wins only far from any phone
_NEIGHBOURS = 6  # phones either side that can influence a time (30 differ by < 1e-18)
_CHUNK = 4096  # evaluation times per block, to bound the (N, phones, 52) scratch array


@dataclass(frozen=True)
class Viseme:
    """A viseme class: phones, targets on speech controls, and how strongly it holds them.

    ``dominance`` is the default alpha on every control; ``dominance_on`` overrides it for
    named controls. ``spread_s`` is the dominance's width outside the core; ``plateau`` is
    the fraction of the phone's duration (centred) over which it is at full strength.
    """

    name: str
    phones: tuple[str, ...]
    targets: dict[str, float]
    dominance: float = 1.0
    dominance_on: dict[str, float] | None = None
    spread_s: float = 0.045
    plateau: float = 0.4
    closes_lips: bool = False


_LIPS = ("mouthClose", "mouthPressLeft", "mouthPressRight", "mouthRollLower", "mouthRollUpper")
_ROUND = ("mouthFunnel", "mouthPucker")
_LIP_PARTING = (
    "mouthLowerDownLeft",
    "mouthLowerDownRight",
    "mouthUpperUpLeft",
    "mouthUpperUpRight",
    "mouthFunnel",
    "tongueOut",
)


def _both(stem: str, value: float) -> dict[str, float]:
    return {f"{stem}Left": value, f"{stem}Right": value}


def _low(names: Sequence[str], value: float) -> dict[str, float]:
    return dict.fromkeys(names, value)


VISEMES: tuple[Viseme, ...] = (
    Viseme(
        "SIL",
        ("pau", "h#", "sil", "ssil", "brth", "#"),
        {},
        dominance=0.8,
        spread_s=0.06,
        plateau=0.7,
    ),
    Viseme(
        "PBM",
        ("p", "b", "m", "em"),
        {"jawOpen": 0.06, **_both("mouthPress", 0.3), "mouthRollLower": 0.1,
         "mouthRollUpper": 0.08, "cheekPuff": 0.05},
        dominance=1.0,
        dominance_on={"jawOpen": 0.3, **_low(_LIPS, 6.0), **_low(_ROUND, 0.3)},
        spread_s=0.035,
        closes_lips=True,
    ),
    Viseme(
        "FV",
        ("f", "v"),
        {"jawOpen": 0.08, "mouthRollLower": 0.55, **_both("mouthUpperUp", 0.3),
         "mouthShrugUpper": 0.1},
        dominance_on={"jawOpen": 0.5, "mouthRollLower": 6.0, "mouthUpperUpLeft": 4.0,
                      "mouthUpperUpRight": 4.0, **_low(_ROUND, 0.3)},
        spread_s=0.035,
    ),
    Viseme(
        "TH",
        ("th", "dh"),
        {"jawOpen": 0.12, "tongueOut": 0.35, **_both("mouthLowerDown", 0.15)},
        dominance_on={"tongueOut": 4.0, **_low(_ROUND, 0.2)},
        spread_s=0.03,
    ),
    Viseme(
        "TDN",
        ("t", "d", "n", "dx", "nx", "en"),
        {"jawOpen": 0.1, **_both("mouthLowerDown", 0.1), **_both("mouthUpperUp", 0.05)},
        dominance=0.5,
        dominance_on={"jawOpen": 0.8, **_low(_ROUND, 0.15)},
        spread_s=0.03,
    ),
    Viseme(
        "SZ",
        ("s", "z"),
        {"jawOpen": 0.05, **_both("mouthStretch", 0.2), **_both("mouthSmile", 0.1),
         **_both("mouthUpperUp", 0.1)},
        dominance=0.8,
        dominance_on={"jawOpen": 1.5, **_low(_ROUND, 0.2)},
        spread_s=0.03,
    ),
    Viseme(
        "L",
        ("l", "el"),
        {"jawOpen": 0.22, **_both("mouthLowerDown", 0.15), "tongueOut": 0.05},
        dominance=0.6,
        dominance_on=_low(_ROUND, 0.2),
    ),
    Viseme(
        "SH",
        ("sh", "zh", "ch", "jh"),
        {"jawOpen": 0.1, "mouthFunnel": 0.45, "mouthPucker": 0.2, "mouthShrugUpper": 0.2,
         **_both("mouthUpperUp", 0.15), "jawForward": 0.1},
        dominance=1.5,
        spread_s=0.04,
    ),
    Viseme(
        "KG",
        ("k", "g", "ng", "hh", "hv"),
        {"jawOpen": 0.18},
        dominance=0.3,
        dominance_on={"jawOpen": 0.6, **_low(_ROUND, 0.1)},
        spread_s=0.03,
    ),
    Viseme(
        "Y",
        ("y",),
        {"jawOpen": 0.1, **_both("mouthStretch", 0.25), **_both("mouthSmile", 0.15)},
        dominance=0.6,
    ),
    Viseme(
        "R",
        ("r", "er", "axr"),
        {"jawOpen": 0.18, "mouthPucker": 0.3, "mouthFunnel": 0.25, "mouthShrugUpper": 0.1},
        dominance=0.9,
    ),
    Viseme(
        "W",
        ("w",),
        {"jawOpen": 0.08, "mouthPucker": 0.7, "mouthFunnel": 0.3},
        dominance_on={"mouthPucker": 4.0, "mouthFunnel": 2.0},
        spread_s=0.05,
    ),
    Viseme(
        "AA",
        ("aa", "ah", "ay"),
        {"jawOpen": 0.6, **_both("mouthLowerDown", 0.3), **_both("mouthUpperUp", 0.1),
         **_both("mouthStretch", 0.08)},
        dominance=1.2,
        dominance_on={"jawOpen": 2.5},
        spread_s=0.05,
    ),
    Viseme(
        "AO",
        ("ao", "aw"),
        {"jawOpen": 0.5, "mouthFunnel": 0.35, "mouthPucker": 0.1,
         **_both("mouthLowerDown", 0.2)},
        dominance=1.2,
        dominance_on={"jawOpen": 2.5},
        spread_s=0.05,
    ),
    Viseme(
        "AE",
        ("ae", "eh", "ey"),
        {"jawOpen": 0.42, **_both("mouthStretch", 0.3), **_both("mouthSmile", 0.15),
         **_both("mouthLowerDown", 0.25)},
        dominance=1.2,
        dominance_on={"jawOpen": 2.0},
        spread_s=0.05,
    ),
    Viseme(
        "IY",
        ("iy", "ih", "ix"),
        {"jawOpen": 0.15, **_both("mouthStretch", 0.35), **_both("mouthSmile", 0.3),
         **_both("cheekSquint", 0.1), **_both("mouthUpperUp", 0.1)},
        dominance=1.2,
        spread_s=0.05,
    ),
    Viseme(
        "AX",
        ("ax",),
        {"jawOpen": 0.3, **_both("mouthLowerDown", 0.1)},
        dominance=0.6,
        dominance_on=_low(_ROUND, 0.2),
        spread_s=0.04,
    ),
    Viseme(
        "UW",
        ("uw", "uh"),
        {"jawOpen": 0.15, "mouthPucker": 0.75, "mouthFunnel": 0.4, "jawForward": 0.08},
        dominance=1.2,
        dominance_on={"mouthPucker": 3.0, "mouthFunnel": 2.0},
        spread_s=0.06,
    ),
    Viseme(
        "OW",
        ("ow", "oy"),
        {"jawOpen": 0.35, "mouthFunnel": 0.6, "mouthPucker": 0.3,
         **_both("mouthLowerDown", 0.1)},
        dominance=1.2,
        dominance_on={"mouthFunnel": 2.5, "mouthPucker": 2.0},
        spread_s=0.06,
    ),
)  # fmt: skip

# Unknown labels (another voice's phone set) fall back to the schwa: a mid, unrounded mouth.
FALLBACK_VISEME = "AX"
PHONE_TO_VISEME: dict[str, str] = {p: v.name for v in VISEMES for p in v.phones}


def viseme_of(label: str) -> str:
    """The viseme class of a Festival phone label (the schwa's for unknown labels)."""
    return PHONE_TO_VISEME.get(label, FALLBACK_VISEME)


@dataclass(frozen=True)
class SpeechStyle:
    """How one speaker articulates: scales and biases on the viseme targets.

    ``gain`` scales every target (mumbler < 1 < over-articulator), ``jaw_gain`` the jaw
    alone; ``smile_bias`` adds a constant smile while speaking; ``asymmetry`` in [-1, 1]
    moves weight to the left (+) or right (-) half of paired controls; ``spread_scale``
    widens (> 1) or narrows coarticulation; ``closure_ramp_ms`` is how long lips take to
    close into and open out of a bilabial.
    """

    gain: float = 1.0
    jaw_gain: float = 1.0
    smile_bias: float = 0.0
    asymmetry: float = 0.0
    spread_scale: float = 1.0
    closure_ramp_ms: float = 35.0

    def __post_init__(self) -> None:
        checks = (
            ("gain", 0.2 <= self.gain <= 2.0, "[0.2, 2]"),
            ("jaw_gain", 0.2 <= self.jaw_gain <= 2.0, "[0.2, 2]"),
            ("smile_bias", 0.0 <= self.smile_bias <= 0.5, "[0, 0.5]"),
            ("asymmetry", -1.0 <= self.asymmetry <= 1.0, "[-1, 1]"),
            ("spread_scale", 0.3 <= self.spread_scale <= 3.0, "[0.3, 3]"),
            ("closure_ramp_ms", 5.0 <= self.closure_ramp_ms <= 150.0, "[5, 150]"),
        )
        for name, ok, allowed in checks:
            if not ok:
                raise ConfigError(
                    f"SpeechStyle.{name}={getattr(self, name)} is out of range.",
                    hint=f"Use a value in {allowed}.",
                )


@lru_cache(maxsize=1)
def _tables() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, int]]:
    """Targets (V, 52), dominance (V, 52), spread (V,), plateau (V,), closes (V,), ids."""
    n = len(VISEMES)
    targets = np.zeros((n, N_BLENDSHAPES))
    dominance = np.zeros((n, N_BLENDSHAPES))
    for k, v in enumerate(VISEMES):
        dominance[k, :] = v.dominance
        for name, value in v.targets.items():
            targets[k, INDEX[name]] = value
        for name, value in (v.dominance_on or {}).items():
            dominance[k, INDEX[name]] = value
    spread = np.array([v.spread_s for v in VISEMES])
    plateau = np.array([v.plateau for v in VISEMES])
    closes = np.array([v.closes_lips for v in VISEMES])
    ids = {v.name: k for k, v in enumerate(VISEMES)}
    for tbl in (targets, dominance, spread, plateau, closes):
        tbl.flags.writeable = False
    return targets, dominance, spread, plateau, closes, ids


def _phone_arrays(phones: Sequence[tuple[float, float, str]]) -> tuple[np.ndarray, ...]:
    _, _, _, _, _, ids = _tables()
    starts = np.array([float(p[0]) for p in phones], dtype=np.float64)
    ends = np.array([float(p[1]) for p in phones], dtype=np.float64)
    vis = np.array([ids[viseme_of(str(p[2]))] for p in phones], dtype=np.int64)
    if len(starts) and (np.any(ends < starts) or np.any(np.diff(starts) < 0)):
        raise ConfigError(
            "phones must be in time order with end_s >= start_s.",
            hint="Pass Festival's phones as read, or sort them by start_s.",
        )
    return starts, ends, vis


def _raised_cosine_ramp(x: np.ndarray) -> np.ndarray:
    """0 at x <= 0, 1 at x >= 1, smooth in between."""
    return 0.5 - 0.5 * np.cos(np.pi * np.clip(x, 0.0, 1.0))


def closure_signal(
    phones: Sequence[tuple[float, float, str]],
    t_s: np.ndarray,
    lead_ms: float = 80.0,
    style: SpeechStyle | None = None,
) -> np.ndarray:
    """Lip closure in [0, 1] at ``t_s``: 1 over every bilabial's core (shifted by the lead)."""
    style = style or SpeechStyle()
    _, _, _, plateau, closes, _ = _tables()
    starts, ends, vis = _phone_arrays(phones)
    t = np.asarray(t_s, dtype=np.float64) + lead_ms / 1000.0
    out = np.zeros(t.shape)
    ramp_s = style.closure_ramp_ms / 1000.0
    for s, e, v in zip(starts[closes[vis]], ends[closes[vis]], vis[closes[vis]], strict=True):
        centre, half = 0.5 * (s + e), 0.5 * (e - s) * plateau[v]
        near = np.abs(t - centre) < half + ramp_s
        if np.any(near):
            d = np.abs(t[near] - centre) - half
            out[near] = np.maximum(out[near], 1.0 - _raised_cosine_ramp(d / ramp_s))
    return out


def speech_controls(
    phones: Sequence[tuple[float, float, str]],
    t_s: np.ndarray,
    lead_ms: float = 80.0,
    style: SpeechStyle | None = None,
) -> np.ndarray:
    """Speech-related ARKit controls at times ``t_s`` (seconds, the phones' clock).

    Args:
        phones: ``(start_s, end_s, label)`` in time order (e.g. :class:`sim.speech.Phone`).
        t_s: evaluation times, any shape ``(N,)``; need not be sorted or uniform.
        lead_ms: how long the mouth shape precedes its sound.
        style: the speaker's articulation (default neutral).

    Returns:
        ``(N, 52)`` float32 in [0, 1]; zero outside ``fitting.arkit.SPEECH_INDICES``.

    Raises:
        ConfigError: phones out of order.
    """
    style = style or SpeechStyle()
    targets, dominance, spread, plateau, _, _ = _tables()
    starts, ends, vis = _phone_arrays(phones)
    t_flat = np.asarray(t_s, dtype=np.float64).reshape(-1)
    out = np.zeros((len(t_flat), N_BLENDSHAPES), dtype=np.float64)
    if len(starts) == 0:
        return out.astype(np.float32)
    t_model = t_flat + lead_ms / 1000.0
    centres = 0.5 * (starts + ends)
    cores = 0.5 * (ends - starts) * plateau[vis]
    widths = spread[vis] * style.spread_scale
    offsets = np.arange(-_NEIGHBOURS, _NEIGHBOURS + 1)
    for lo in range(0, len(t_flat), _CHUNK):
        t = t_model[lo : lo + _CHUNK]
        here = np.searchsorted(starts, t, side="right") - 1
        j = here[:, None] + offsets[None, :]
        valid = (j >= 0) & (j < len(starts))
        j = np.clip(j, 0, len(starts) - 1)
        d = np.maximum(np.abs(t[:, None] - centres[j]) - cores[j], 0.0)
        fall = np.exp(-((d / widths[j]) ** 2)) * valid  # (n, K)
        dom = fall[:, :, None] * dominance[vis[j]]  # (n, K, 52)
        num = np.einsum("nkc,nkc->nc", dom, targets[vis[j]])
        out[lo : lo + _CHUNK] = num / (dom.sum(axis=1) + _REST_DOMINANCE)
    out = _apply_style(out, style)
    closure = closure_signal(phones, t_flat, lead_ms, style)
    for name in _LIP_PARTING:
        out[:, INDEX[name]] *= 1.0 - closure
    jaw = INDEX["jawOpen"]
    out[:, INDEX["mouthClose"]] = np.clip(out[:, jaw], 0.0, 1.0) * closure
    out[:, ~SPEECH_MASK] = 0.0
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def _apply_style(w: np.ndarray, style: SpeechStyle) -> np.ndarray:
    w = w * style.gain
    w[:, INDEX["jawOpen"]] *= style.jaw_gain
    if style.smile_bias:
        # The bias follows speech activity, so silence still relaxes to neutral.
        active = np.clip(w.max(axis=1) / 0.1, 0.0, 1.0)
        for name in ("mouthSmileLeft", "mouthSmileRight"):
            w[:, INDEX[name]] += style.smile_bias * active
    if style.asymmetry:
        for i, name in enumerate(BLENDSHAPE_NAMES):
            if name.endswith("Left") and SPEECH_MASK[i]:
                right = INDEX[name[: -len("Left")] + "Right"]
                w[:, i] *= 1.0 + 0.5 * style.asymmetry
                w[:, right] *= 1.0 - 0.5 * style.asymmetry
    return w


def lips_closed(weights: np.ndarray, gap: float = LIPS_CLOSED_GAP) -> np.ndarray:
    """Whether the lips touch, per row of ``(..., 52)`` weights: ``jawOpen - mouthClose <= gap``.

    The rig's convention: ``mouthClose`` closes the lips over an open jaw, so lips touch
    when it equals ``jawOpen`` (a closed jaw with no mouthClose also counts).
    """
    w = np.asarray(weights)
    return (w[..., INDEX["jawOpen"]] - w[..., INDEX["mouthClose"]]) <= gap


def lip_aperture(weights: np.ndarray) -> np.ndarray:
    """How far the lips are apart (arbitrary units, 0 = closed): jaw minus closure plus the
    lip-parting controls. A mouth-opening signal to compare with the audio envelope."""
    w = np.asarray(weights, dtype=np.float64)
    parting = (
        w[..., INDEX["mouthLowerDownLeft"]]
        + w[..., INDEX["mouthLowerDownRight"]]
        + w[..., INDEX["mouthUpperUpLeft"]]
        + w[..., INDEX["mouthUpperUpRight"]]
    ) / 4.0
    return np.maximum(w[..., INDEX["jawOpen"]] - w[..., INDEX["mouthClose"]], 0.0) + parting
