"""Phones to visemes to the speech-related ARKit controls (jaw, mouth, cheek, tongue).

Pipeline, per evaluation time ``t`` (seconds from the phones' sample 0):

1. **Lead.** Lips move before the sound they shape. Without a :class:`Delivery` every phone's
   mouth shape appears ``lead_ms`` before the phone in the audio (one constant shift). With
   one (what a performance uses), each phone has its own lead (:func:`phone_leads_s`):
   anticipatory onsets after a pause and consonants lead most (the mouth starts moving about
   150-200 ms before the sound), steady vowels hardly at all, with seeded per-phone jitter; the mean
   over the take's speech phones is ``lead_ms``. A phone's visual span is its audio span
   moved earlier by its lead.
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
5. **Release** (the physics, not a fitted lead). A /p b/ whose burst was found in the audio
   (:func:`sim.speech.bilabial_bursts_s`) has its closure pinned: the lips close early (its
   lead) and part exactly at the burst. The opening ramp is placed so that the lip gap
   ``jawOpen - mouthClose`` crosses :data:`LIPS_CLOSED_GAP` at the burst instant: that
   crossing is the **release** (:attr:`Delivery.release_s`, the truth's
   ``bilabial_release_s``).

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


@dataclass(frozen=True, eq=False)
class Delivery:
    """How a take's phones are articulated beyond their labels, one entry per phone.

    ``lead_s``: how long the phone's mouth shape precedes its sound; ``gain`` and
    ``jaw_gain`` scale its targets (per-utterance variation of the articulation);
    ``release_s``: for a /p b/ with a burst in the audio, the instant its lips part (the gap
    crosses :data:`LIPS_CLOSED_GAP`), else NaN.
    """

    lead_s: np.ndarray
    gain: np.ndarray
    jaw_gain: np.ndarray
    release_s: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.lead_s)
        if any(len(a) != n for a in (self.gain, self.jaw_gain, self.release_s)):
            raise ConfigError(
                "Delivery arrays differ in length.", hint="Give one entry per phone in each."
            )
        if n and (np.min(self.gain) <= 0 or np.min(self.jaw_gain) <= 0):
            raise ConfigError("Delivery gains must be positive.", hint="Use gains near 1.")

    @classmethod
    def constant(cls, n_phones: int, lead_ms: float) -> Delivery:
        """Every phone led by ``lead_ms``, unit gains, no pinned release (the plain model)."""
        return cls(
            np.full(n_phones, lead_ms / 1000.0), np.ones(n_phones), np.ones(n_phones),
            np.full(n_phones, np.nan),
        )  # fmt: skip


# Lead of a phone relative to the take's mean lead, by its role (see phone_leads_s).
_LEAD_ONSET = 1.0  # first phone after a pause: the mouth sets up before the voice starts
_LEAD_ROUNDING = 1.4  # a consonant before a rounded vowel: rounding starts early
_LEAD_CONSONANT = 1.2
_LEAD_SHORT_VOWEL = 0.35  # a vowel under 70 ms is mostly transition
_LEAD_STEADY_VOWEL = 0.08  # a long vowel's steady part is in step with its sound
_MAX_LEAD_S = 0.15
_VOWEL_SHARE = 0.1
_ONSET_PAUSE_S = 0.15
_ROUNDED = frozenset({"uw", "uh", "ow", "oy", "w", "r", "er", "axr", "ao", "aw"})
_VOWELS = frozenset("aa ae ah ao aw ax axr ay eh el em en er ey ih ix iy ow oy uh uw".split())


def phone_leads_s(
    phones: Sequence[tuple[float, float, str]], lead_ms: float, seed: int, jitter: float = 0.25
) -> np.ndarray:
    """Per-phone lip lead (seconds): phone- and context-dependent, mean ``lead_ms``.

    Each speech phone gets a factor by its role (onset after a pause 1.0, consonant before a
    rounded vowel 1.4, other consonants 1.2, short vowels 0.35, steady vowels 0.08) times a
    log-normal jitter of standard deviation ``jitter`` (seeded), and the factors are scaled
    so their mean over the speech phones is ``lead_ms`` with each lead capped at 150 ms (the
    gesture then starts moving about 150-200 ms before the sound, with the dominance's tail),
    and a phone after a vowel capped at 10% of that vowel's duration (a steady vowel holds its shape;
    where the caps leave the mean short of ``lead_ms``, the mean is what the caps allow).
    Silences get 0: the face relaxes when the sound stops.
    """
    labels = [str(p[2]) for p in phones]
    dur = np.array([float(p[1]) - float(p[0]) for p in phones])
    silent = np.array([viseme_of(lab) == "SIL" for lab in labels], dtype=bool)
    factor = np.zeros(len(labels))
    for i, lab in enumerate(labels):
        if silent[i]:
            continue
        after_pause = i == 0 or (silent[i - 1] and dur[i - 1] >= _ONSET_PAUSE_S)
        if after_pause:
            factor[i] = _LEAD_ONSET
        elif lab in _VOWELS:
            factor[i] = _LEAD_STEADY_VOWEL if dur[i] >= 0.07 else _LEAD_SHORT_VOWEL
        elif any(lab2 in _ROUNDED for lab2 in labels[i + 1 : i + 3]):
            factor[i] = _LEAD_ROUNDING
        else:
            factor[i] = _LEAD_CONSONANT
    rng = np.random.default_rng([seed, 0x1EAD])
    factor *= np.exp(jitter * rng.standard_normal(len(labels)))
    speaking = ~silent
    if not np.any(speaking) or lead_ms <= 0:
        return np.zeros(len(labels))
    # A steady vowel holds its shape against the next phone's anticipation: a phone after a
    # vowel leads by at most 40% of that vowel (the rest is the vowel's own time).
    cap = np.full(len(labels), _MAX_LEAD_S)
    after_vowel = np.array([i > 0 and labels[i - 1] in _VOWELS for i in range(len(labels))])
    cap[after_vowel] = np.minimum(_MAX_LEAD_S, _VOWEL_SHARE * dur[np.nonzero(after_vowel)[0] - 1])
    target_s = lead_ms / 1000.0

    def leads(scale: float) -> np.ndarray:
        return np.minimum(factor * scale, cap) * speaking

    lo, hi = 0.0, 10.0 * target_s / max(float(np.mean(factor[speaking])), 1e-6)
    for _ in range(40):  # the mean is monotone in the scale: bisect for the target mean
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if np.mean(leads(mid)[speaking]) < target_s else (lo, mid)
    return leads(0.5 * (lo + hi))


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


_ARRAYS_CACHE: dict[int, tuple[object, tuple[np.ndarray, ...]]] = {}


def _phone_arrays(phones: Sequence[tuple[float, float, str]]) -> tuple[np.ndarray, ...]:
    """Start, end and viseme arrays of ``phones`` (kept for the last few phone tuples: a take
    evaluates the same phones for every block of frames)."""
    hit = _ARRAYS_CACHE.get(id(phones))
    if hit is not None and hit[0] is phones:
        return hit[1]
    arrays = _phone_arrays_of(phones)
    if isinstance(phones, tuple):
        if len(_ARRAYS_CACHE) >= 8:
            _ARRAYS_CACHE.pop(next(iter(_ARRAYS_CACHE)))
        _ARRAYS_CACHE[id(phones)] = (phones, arrays)
    return arrays


def _phone_arrays_of(phones: Sequence[tuple[float, float, str]]) -> tuple[np.ndarray, ...]:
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


def _visual_spans(
    starts: np.ndarray, ends: np.ndarray, d: Delivery
) -> tuple[np.ndarray, np.ndarray]:
    """Where each phone's mouth shape sits: its audio span moved earlier by its lead; a
    pinned /p b/ keeps its early closure but ends at its release."""
    vstart = starts - d.lead_s
    pinned = ~np.isnan(d.release_s)
    vend = np.where(pinned, np.maximum(np.nan_to_num(d.release_s), vstart), ends - d.lead_s)
    return vstart, vend


def _after_releases(
    vstart: np.ndarray, vend: np.ndarray, vis: np.ndarray, d: Delivery, ramp_s: float
) -> None:
    """A release is physical: the next bilabial (a close /m/ in "bam") starts to close only
    once the lips have parted, however far its lead would take it (in place)."""
    closes = _tables()[4]
    for k in np.nonzero(~np.isnan(d.release_s))[0]:
        for j in range(k + 1, min(k + 4, len(vstart))):
            if closes[vis[j]]:
                vstart[j] = max(vstart[j], d.release_s[k] + ramp_s)
                vend[j] = max(vend[j], vstart[j])


def _closure(
    t: np.ndarray, vstart: np.ndarray, vend: np.ndarray, vis: np.ndarray, d: Delivery,
    ramp_s: float, jaw_at_release: np.ndarray,
) -> np.ndarray:  # fmt: skip
    _, _, _, plateau, closes, _ = _tables()
    out = np.zeros(t.shape)
    ks = np.nonzero(closes[vis])[0]
    if len(ks) == 0 or len(t) == 0:
        return out
    span = vend[ks] - vstart[ks]
    centre, half = vstart[ks] + 0.5 * span, 0.5 * span * plateau[vis[ks]]
    lo, hi = centre - half, centre + half
    r = d.release_s[ks]
    pinned = ~np.isnan(r)
    # Open so that the gap jaw * (1 - closure) reaches LIPS_CLOSED_GAP exactly at r:
    # 1 - closure(r) = q with the raised-cosine ramp started eps before r.
    q = np.minimum(LIPS_CLOSED_GAP / np.maximum(jaw_at_release[ks], 1e-9), 1.0)
    hi = np.where(pinned, np.nan_to_num(r) - ramp_s * np.arccos(1.0 - 2.0 * q) / np.pi, hi)
    lo = np.where(pinned, np.minimum(vstart[ks] + (1.0 - plateau[vis[ks]]) * 0.5 * span, hi), lo)
    for a, b in zip(lo, hi, strict=True):
        if a - ramp_s >= t.max() or b + ramp_s <= t.min():
            continue
        near = (t > a - ramp_s) & (t < b + ramp_s)
        tn = t[near]
        dist = np.where(tn < a, a - tn, np.where(tn > b, tn - b, 0.0))
        out[near] = np.maximum(out[near], 1.0 - _raised_cosine_ramp(dist / ramp_s))
    return out


def _coarticulated(
    t: np.ndarray, vstart: np.ndarray, vend: np.ndarray, vis: np.ndarray, d: Delivery,
    style: SpeechStyle,
) -> np.ndarray:  # fmt: skip
    """Dominance-weighted targets (before closure) at times ``t``, with the speaker's style."""
    targets, dominance, spread, plateau, _, _ = _tables()
    order = np.argsort(0.5 * (vstart + vend), kind="stable")
    vs, ve, vv = vstart[order], vend[order], vis[order]
    tgt = targets[vv] * d.gain[order][:, None]
    tgt[:, INDEX["jawOpen"]] *= d.jaw_gain[order]
    centres = 0.5 * (vs + ve)
    cores = 0.5 * (ve - vs) * plateau[vv]
    widths = spread[vv] * style.spread_scale
    offsets = np.arange(-_NEIGHBOURS, _NEIGHBOURS + 1)
    out = np.zeros((len(t), N_BLENDSHAPES), dtype=np.float64)
    for lo in range(0, len(t), _CHUNK):
        tc = t[lo : lo + _CHUNK]
        here = np.searchsorted(centres, tc, side="right") - 1
        j = here[:, None] + offsets[None, :]
        valid = (j >= 0) & (j < len(centres))
        j = np.clip(j, 0, len(centres) - 1)
        dist = np.maximum(np.abs(tc[:, None] - centres[j]) - cores[j], 0.0)
        fall = np.exp(-((dist / widths[j]) ** 2)) * valid  # (n, K)
        dom = fall[:, :, None] * dominance[vv[j]]  # (n, K, 52)
        num = np.einsum("nkc,nkc->nc", dom, tgt[j])
        out[lo : lo + _CHUNK] = num / (dom.sum(axis=1) + _REST_DOMINANCE)
    return _apply_style(out, style)


def closure_signal(
    phones: Sequence[tuple[float, float, str]],
    t_s: np.ndarray,
    lead_ms: float = 80.0,
    style: SpeechStyle | None = None,
    delivery: Delivery | None = None,
) -> np.ndarray:
    """Lip closure in [0, 1] at ``t_s``: 1 over every bilabial's core (at its visual span)."""
    style = style or SpeechStyle()
    starts, ends, vis = _phone_arrays(phones)
    d = delivery or Delivery.constant(len(starts), lead_ms)
    _check_delivery(d, len(starts))
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    if len(starts) == 0:
        return np.zeros(t.shape)
    vstart, vend = _visual_spans(starts, ends, d)
    _after_releases(vstart, vend, vis, d, style.closure_ramp_ms / 1000.0)
    jaw_r = _jaw_at_release(vstart, vend, vis, d, style)
    return _closure(t, vstart, vend, vis, d, style.closure_ramp_ms / 1000.0, jaw_r)


def _jaw_at_release(
    vstart: np.ndarray, vend: np.ndarray, vis: np.ndarray, d: Delivery, style: SpeechStyle
) -> np.ndarray:
    """The jaw at each pinned release (0 elsewhere); kept on the delivery per style."""
    cache: dict[SpeechStyle, np.ndarray] = d.__dict__.setdefault("_jaw_cache", {})
    if style in cache and len(cache[style]) == len(vstart):
        return cache[style]
    cache[style] = jaw = _jaw_at_release_of(vstart, vend, vis, d, style)
    return jaw


def _jaw_at_release_of(
    vstart: np.ndarray, vend: np.ndarray, vis: np.ndarray, d: Delivery, style: SpeechStyle
) -> np.ndarray:
    jaw = np.zeros(len(vstart))
    pinned = np.nonzero(~np.isnan(d.release_s))[0]
    if len(pinned):
        w = _coarticulated(d.release_s[pinned], vstart, vend, vis, d, style)
        jaw[pinned] = np.clip(w[:, INDEX["jawOpen"]], 0.0, 1.0)
    return jaw


def _check_delivery(d: Delivery, n_phones: int) -> None:
    if len(d.lead_s) != n_phones:
        raise ConfigError(
            f"Delivery has {len(d.lead_s)} entries for {n_phones} phones.",
            hint="Build the Delivery from the same phones.",
        )


def speech_controls(
    phones: Sequence[tuple[float, float, str]],
    t_s: np.ndarray,
    lead_ms: float = 80.0,
    style: SpeechStyle | None = None,
    delivery: Delivery | None = None,
) -> np.ndarray:
    """Speech-related ARKit controls at times ``t_s`` (seconds, the phones' clock).

    Args:
        phones: ``(start_s, end_s, label)`` in time order (e.g. :class:`sim.speech.Phone`).
        t_s: evaluation times, any shape ``(N,)``; need not be sorted or uniform.
        lead_ms: how long the mouth shape precedes its sound (used without ``delivery``).
        style: the speaker's articulation (default neutral).
        delivery: per-phone leads, gains and pinned releases (default: every phone led by
            ``lead_ms``, unit gains, nothing pinned).

    Returns:
        ``(N, 52)`` float32 in [0, 1]; zero outside ``fitting.arkit.SPEECH_INDICES``.

    Raises:
        ConfigError: phones out of order, or a delivery of another length.
    """
    style = style or SpeechStyle()
    starts, ends, vis = _phone_arrays(phones)
    t_flat = np.asarray(t_s, dtype=np.float64).reshape(-1)
    if len(starts) == 0:
        return np.zeros((len(t_flat), N_BLENDSHAPES), dtype=np.float32)
    d = delivery or Delivery.constant(len(starts), lead_ms)
    _check_delivery(d, len(starts))
    vstart, vend = _visual_spans(starts, ends, d)
    _after_releases(vstart, vend, vis, d, style.closure_ramp_ms / 1000.0)
    out = _coarticulated(t_flat, vstart, vend, vis, d, style)
    jaw_r = _jaw_at_release(vstart, vend, vis, d, style)
    closure = _closure(t_flat, vstart, vend, vis, d, style.closure_ramp_ms / 1000.0, jaw_r)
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
